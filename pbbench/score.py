"""`pbbench export-targets`, `pbbench score`, `pbbench export-predictions`: a benchmark row for a model
that lives outside this repository.

``score`` reads prediction files (``pbbench.predictions``; one file per training seed), checks their
keys against the table's targets, and computes the table's metrics with the protocols' own code
(``onestep.scores`` and ``within_group_scores``, ``rollout.step_scores``, ``decision.decision_metrics``,
``mpm.prediction_errors`` with ``mpm.aggregate``, ``real.prediction_errors`` with ``real.scores``) and the
leaderboards' interval (``leaderboard.Row``: Student t over the files).
It prints that row beside the committed rows of the same table and scale. ``export_predictions``
writes an in-repo model's predictions over exported targets (from its cached checkpoint, or trained
as its table trains it), so the path an outside model takes can be checked against ``pbbench run``.
"""

from __future__ import annotations

import argparse
import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from pbbench import leaderboard as lb
from pbbench import predictions as pr
from pbbench.context import RunContext, check_device
from pbbench.data import to_torch
from pbbench.errors import DataError, RunError
from pbbench.models.ablation import ARM_LABELS, ARMS
from pbbench.models.decision_head import DecisionConfig, features_from_batch
from pbbench.protocols import ablation, decision, mpm, onestep, real, rollout
from pbbench.tables import minislope
from pbbench.tables import mpm as mpm_tables
from pbbench.tables import real as real_tables
from pbbench.train import (
    TensorData,
    ablation_inputs,
    calibrate,
    configure_torch,
    load_checkpoint,
    outcome_normalisation,
    train_arm,
    train_decision_head,
)
from pbbench.train.mpm import train_fold
from pbdata.dataset import TransitionView
from pbdata.scale import Scale
from pbdata.utility import utility

BATCH_SIZE = 128
"""One-step rows per model call, as ``onestep.predictions`` batches them (the same float sums)."""
ONESTEP_MAES = ("height_mm", "V_m3", "F_kn", "q_m3", "R_m3")
TABLE_METRICS: dict[str, tuple[tuple[str, str, str], ...]] = {  # table -> (row metric, target set, set metric)
    "table1": (("J1", "onestep", "J"), ("J1:5", "rollout", "J_1:5"), ("regret", "decision", "regret"),
               ("top1", "decision", "top1"), ("pairwise", "decision", "pairwise"),
               *((m, "onestep", m) for m in onestep.WITHIN_GROUP_METRICS),
               *((m, "onestep", m) for m in ONESTEP_MAES)),
    "table2": tuple((m, "onestep", m) for m in (*minislope.TABLE2_METRICS, *onestep.WITHIN_GROUP_METRICS)),
    "table3": (("height_mm_gap1", "onestep-revisit-gap1", "height_mm"),
               ("height_mm_gap20", "onestep-revisit-gap20", "height_mm")),
    "table6": tuple((m, "onestep-ablation", m) for m in minislope.TABLE6_METRICS),
    "fig-rollout": tuple((f"J_1:{h}", "rollout", f"J_1:{h}") for h in range(1, pr.ROLLOUT_STEPS + 1)),
    "fig-decision": tuple((m, "decision", m) for m in ("regret", "top1", "pairwise")),
    "table4": tuple((m, "mpm", f"all|{m}") for m in mpm_tables.METRICS),
    "table5": tuple((m, "real", m) for m in real_tables.METRICS),
    "table7": (),  # per held-out material group: MATERIAL_TABLES
    "table8": tuple((m, "mpm", f"added|{m}") for m in mpm_tables.METRICS),
    "table9": tuple((m, "mpm", f"{mpm_tables.SOURCE_15M}|{m}") for m in mpm_tables.METRICS),
}
MATERIAL_TABLES = ("table7",)
"""Tables whose rows are per material group: row keys "<group>|<metric>" from the ``mpm`` set."""
WITHIN_GROUP_SETS = ("onestep",)
"""Sets on a matched panel whose tables report the within-group scores."""
assert set(TABLE_METRICS) == set(pr.TABLE_SETS)


# ------------------------------------------------------------------ labels
def _labels(ctx: RunContext, ts: pr.TargetSet) -> dict[str, np.ndarray]:
    """The set's keys and labels, read from its store the way the protocol reads them."""
    store = ts.store(ctx)
    if ts.protocol == "rollout":
        rows, _ = pr.rollout_records(ctx)
        view = TransitionView(store, rows.ravel(), window="none")
        b = view.batch(np.arange(len(view)))
        e, s = rows.shape
        return {"record": rows[:, 0], "hash": store.content_hash,
                **{k: b[k].reshape(e, s, *b[k].shape[1:]) for k in ("target_delta_m", "target_valid", "target_outcome",
                                                                     "target_outcome_measured")}}
    view = ts.view(ctx) if ts.protocol == "real" else TransitionView(store, ts.records(ctx), window="none")
    b = view.batch(np.arange(len(view)))
    keys = ("candidate_action", "candidate_outcome") if ts.protocol == "decision" else (
        "target_delta_m", "target_valid", "target_outcome", "target_outcome_measured", "matched_group", "episode_id")
    out = {"record": b["record"], "hash": store.content_hash, **{k: b[k] for k in keys}}
    return out | ({"index": store.index()} if ts.protocol == "mpm" else {})


def _mpm_scores(errors) -> dict[str, float]:
    """"<subset>|<metric>" of per-target MPM errors: all targets, the table8 and table9 subsets, each material."""
    subsets = {"all": errors, "added": errors[errors["collection"] == "added"],
               mpm_tables.SOURCE_15M: errors[errors["source"] == mpm_tables.SOURCE_15M]}
    subsets |= {str(int(g)): errors[errors["material_group"] == g] for g in sorted(errors["material_group"].unique())}
    return {f"{name}|{m}": mpm.aggregate(e, m) for name, e in subsets.items() for m in mpm_tables.METRICS}


def _set_scores(ts: pr.TargetSet, lab: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray]) -> dict[str, float]:
    if ts.protocol == "onestep":
        p = {"delta": pred["delta_m"], "outcome": pred["outcome"], "target_delta": lab["target_delta_m"],
             "target_valid": lab["target_valid"], "target_outcome": lab["target_outcome"],
             "target_measured": lab["target_outcome_measured"], "group": lab["matched_group"]}
        return onestep.scores(p) | (onestep.within_group_scores(p) if ts.name in WITHIN_GROUP_SETS else {})
    if ts.protocol == "rollout":  # rollout.joint_rollout's scores: J per step, J_1:h the mean of the first h
        steps = range(pr.ROLLOUT_STEPS)
        r = rollout.step_scores(*([a[:, s] for s in steps] for a in (
            pred["delta_m"], pred["outcome"], lab["target_delta_m"], lab["target_valid"], lab["target_outcome"],
            lab["target_outcome_measured"])))
        return {f"J_1:{h}": j for h, j in enumerate(r["J_1:h"], 1)}
    if ts.protocol == "mpm":
        return _mpm_scores(mpm.with_groups(mpm.prediction_errors(lab, pred["delta_m"], pred["outcome"]), lab["index"]))
    if ts.protocol == "real":
        return real.scores(real.prediction_errors(lab, pred["delta_m"], pred["outcome"]))
    util = utility(torch.from_numpy(lab["candidate_outcome"]).float(), torch.from_numpy(lab["candidate_action"]).float())
    return decision.decision_metrics(torch.from_numpy(np.asarray(pred["score"], np.float32)), util)


def score_files(table: str, files: Sequence[Path], ctx: RunContext) -> tuple[str, list[dict[str, float]], list[str]]:
    """(model label, per-file {row metric: value}, target sets not predicted) of ``table``.

    Every file must answer the same sets; a set it answers must hold every target's key, once, in
    the exported order (``predictions.check_keys``)."""
    sets = pr.table_sets(table)
    if not files:
        raise RunError("pbbench score: name one prediction file per seed (docs/predictions.md)")
    labels, answered, per_file, model = {}, None, [], ""
    for path in files:
        name, pred_sets = pr.read_predictions(path)
        model = model or name
        unknown = sorted(set(pred_sets) - set(pr.TARGET_SETS))
        if unknown:
            raise DataError(f"{path}: no target set {unknown[0]!r}; sets: {', '.join(pr.TARGET_SETS)}")
        present = pr.sets_in(table, pred_sets)
        if not present:
            raise DataError(f"{path}: answers none of {table}'s target sets ({', '.join(s.name for s in sets)}); "
                            f"predict the targets of `pbbench export-targets {table}`")
        if answered is not None and present != answered:
            raise DataError(f"{path}: answers sets {', '.join(present)}, the first file {', '.join(answered)}; "
                            "every seed's file answers the same sets")
        answered = present
        values: dict[str, float] = {}
        for ts in sets:
            if ts.name not in present:
                continue
            if ts.name not in labels:
                labels[ts.name] = _labels(ctx, ts)
            lab = labels[ts.name]
            pr.check_keys(Path(path), ts, pred_sets[ts.name], lab["hash"], lab["record"])
            values |= {f"{ts.name}|{k}": v for k, v in _set_scores(ts, lab, pred_sets[ts.name]).items()}
        if table in MATERIAL_TABLES:  # "mpm|1400|height_mm" -> "1400|height_mm"
            per_file.append({k.partition("|")[2]: v for k, v in values.items() if k.split("|")[1].isdigit()})
        else:
            per_file.append({metric: values[f"{s}|{k}"] for metric, s, k in TABLE_METRICS[table] if s in present})
    missing = [s.name for s in sets if s.name not in answered]
    return model, per_file, missing


def rows(table: str, label: str, per_file: Sequence[Mapping[str, float]]) -> list[lb.Row]:
    """Leaderboard rows of one model: one value per file (seed), the leaderboard's interval; a key
    "<group>|<metric>" (``MATERIAL_TABLES``) is the row "<group> <label>" of that metric."""
    out = []
    for key in per_file[0]:
        prefix, _, metric = key.rpartition("|")
        out.append(lb.Row(f"{prefix} {label}" if prefix else label, metric, [f[key] for f in per_file]))
    return out


def committed(table: str, ctx: RunContext) -> tuple[Path, list[dict[str, str]], dict]:
    """(csv path, its rows, its provenance) of the table's committed leaderboard at this scale and data."""
    path = ctx.output_dir() / f"{table}.csv"
    if not path.is_file() and ctx.output_dir() == lb.LEADERBOARDS:  # installed: the boards the wheel ships
        path = lb.committed_leaderboards() / f"{table}.csv"
    if not path.is_file():
        return path, [], {}
    with open(path, newline="") as f:
        return path, list(csv.DictReader(f)), lb.read_provenance(path.with_suffix(".md"))


def _fmt(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{v:.4g}"


def _same_cell(table: str, ours: lb.Row, theirs: Mapping[str, str]) -> bool:
    """Whether a committed row reports ``ours``'s metric (per table7 material: of the same material group);
    never an ``X - Y`` row (a difference of two in-repo conditions, not a value of one)."""
    if theirs["metric"] != ours.metric or " - " in theirs["group"]:
        return False
    return table not in MATERIAL_TABLES or theirs["group"].split(" ")[0] == ours.group.split(" ")[0]


def report(table: str, ours: Sequence[lb.Row], missing: Sequence[str], ctx: RunContext, label: str | None = None) -> str:
    """Markdown: each metric's row of ours above the committed rows of that metric."""
    path, theirs, prov = committed(table, ctx)
    lines = [f"# {table} ({ctx.scale} scale): {label or ours[0].group}, {len(ours[0].values)} prediction file(s)", ""]
    if missing:
        lines += [f"Not predicted (their metrics are left out): {', '.join(missing)}.", ""]
    if not theirs:
        lines += [f"No committed {path} to compare with (`pbbench run {table} --scale {ctx.scale}` writes it).", ""]
    else:
        # the leaderboards name the scan store "real"
        hashes = {{"scans": "real"}.get(s.panel, s.panel): s.store(ctx).content_hash for s in pr.table_sets(table)}
        other = sorted(p for p, h in prov.get("datasets", {}).items() if p in hashes and hashes[p] != h)
        lines += [f"Committed rows: {path}" + (f" (made on other {', '.join(other)} data: not comparable)" if other
                                               else ""), ""]
    lines += [lb.INTERVAL_NOTE.format(methods=ours[0].summary()["interval"]), "",
              "| row | metric | ours | 95% CI | n |", "|---|---|---|---|---|"]
    for r in ours:
        s = r.summary()
        ci = "-" if not np.isfinite(s["ci95_low"]) else f"[{s['ci95_low']:.4g}, {s['ci95_high']:.4g}]"
        lines.append(f"| **{r.group}** | {r.metric} | {_fmt(s['ours'])} | {ci} | {s['n']} |")
        for t in (t for t in theirs if _same_cell(table, r, t)):
            low, high = float(t["ci95_low"]), float(t["ci95_high"])
            ci = "-" if not np.isfinite(low) else f"[{low:.4g}, {high:.4g}]"
            lines.append(f"| {t['group']} | {t['metric']} | {_fmt(float(t['ours']))} | {ci} | {t['n']} |")
    return "\n".join(lines) + "\n"


def score(table: str, files: Sequence[Path], ctx: RunContext, label: str | None = None) -> tuple[list[lb.Row], str]:
    """(rows, printed report) of prediction ``files`` (one per seed) on ``table``."""
    model, per_file, missing = score_files(table, files, ctx)
    ours = rows(table, label or model, per_file)
    return ours, report(table, ours, missing, ctx, label or model)


# ------------------------------------------------------ in-repo predictions
def _numeric(arrays: Mapping[str, np.ndarray], rows_: slice | np.ndarray = slice(None)) -> dict[str, np.ndarray]:
    return {k: v[rows_] for k, v in arrays.items() if v.ndim and v.dtype.kind in "fbiu"}


@torch.no_grad()
def _predict_onestep(model, arrays: Mapping[str, np.ndarray], device: str, batch_size: int = BATCH_SIZE,
                     rows_: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Predictions of ``rows_`` (default all) in the protocol's batches of ``batch_size``."""
    rows_ = np.arange(len(arrays["record"])) if rows_ is None else rows_
    delta, outcome = [], []
    for i in range(0, len(rows_), batch_size):
        pred = model.predict_batch(to_torch(_numeric(arrays, rows_[i:i + batch_size]), device))
        delta.append(pred.delta_m.cpu().numpy())
        outcome.append(pred.outcome.cpu().numpy())
    return {"delta_m": np.concatenate(delta), "outcome": np.concatenate(outcome)}


def _predict_rollout(model, arrays: Mapping[str, np.ndarray], device: str) -> dict[str, np.ndarray]:
    """``rollout.predict`` on exported rollouts: the measured evidence written first, then S steps."""
    b = to_torch(_numeric(arrays), device)
    step1 = {"height_m": b["height_m"], "valid": b["valid"], "transform": b["transform"][:, 0]}
    steps = range(b["action"].shape[1])
    preds = rollout.predict(model, step1, b if int(arrays["measured"]) else None, [b["action"][:, s] for s in steps],
                            [b["transform"][:, s] for s in steps])
    return {"delta_m": np.stack([p.delta_m.cpu().numpy() for p in preds], 1),
            "outcome": np.stack([p.outcome.cpu().numpy() for p in preds], 1)}


def _head_features(model, batch: Mapping[str, torch.Tensor]):
    with torch.no_grad():
        return features_from_batch(model, batch, batch["candidate_action"].float())


def _predict_decision(model, arrays: Mapping[str, np.ndarray], ctx: RunContext, seed: int) -> dict[str, np.ndarray]:
    """Scores of the model's decision head, trained and calibrated as ``decision.regret`` does it."""
    cfg = DecisionConfig(seed=seed, **({} if ctx.decision_epochs is None else {"epochs": ctx.decision_epochs}))
    fit = {}
    for split in ("train", "calibration"):
        view = ctx.transitions("decision", split, window="recent")
        b = to_torch(view.batch(np.arange(len(view))), ctx.device)
        fit[split] = (_head_features(model, b), b["candidate_outcome"].float())
    head, _ = train_decision_head(*fit["train"], cfg)
    head = calibrate(head, *fit["calibration"])
    with torch.no_grad():
        return {"score": head(_head_features(model, to_torch(_numeric(arrays), ctx.device))).score.cpu().numpy()}


def _predict_ablation(arm: str, ts: pr.TargetSet, arrays: Mapping[str, np.ndarray], ctx: RunContext,
                      seed: int) -> dict[str, np.ndarray]:
    """One table6 arm, trained as ``ablation.information_ablation`` trains it (its own seeded
    initialisation and batch order: the same weights alone as among the six), on the set's targets."""
    cfg = ctx.train_config(seed)
    configure_torch(cfg)
    train = ctx.transitions("ablation", "train", window="recent")
    view = ts.view(ctx)
    if not np.array_equal(view.records, arrays["record"]):
        raise RunError(f"{ts.name}: the exported records are not this run's ablation targets; export them again")
    tr, va = ablation_inputs(train, cfg.device), ablation_inputs(view, cfg.device)
    net = train_arm(arm, tr, cfg, outcome_normalisation(train.store, train.records))
    delta, outcome = ablation.predict(net, va)
    return {"delta_m": delta, "outcome": outcome}


def _mpm_fold_model(ctx: RunContext, fold, seed: int, condition: str):
    """The fold's model of ``condition`` from the checkpoint ``tables.mpm.fold_errors`` saved (same key),
    trained there by ``train_fold`` when missing."""
    store = ctx.mpm_store()
    scale = ctx.train_config(0).epoch_scale
    out_dir = mpm_tables.fold_dir(mpm_tables.fold_key(store, fold.held_out, seed, ctx), fold.held_out, ctx)
    path = out_dir / condition.replace(" ", "_") / f"seed{seed}" / "model.pt"
    if path.is_file():
        return load_checkpoint(path, ctx.device)[0]
    return train_fold(store, fold.train, seed, ctx.device, scale, out_dir)[condition]


def _predict_mpm(name: str, arrays: Mapping[str, np.ndarray], ctx: RunContext, seed: int) -> dict[str, np.ndarray]:
    """Each target predicted by its fold's model (trained without its material group), in the
    batches of 64 ``mpm.target_errors`` uses per fold."""
    condition = MPM_CONDITIONS[name]
    out = {"delta_m": np.zeros((len(arrays["record"]), *arrays["height_m"].shape[1:]), np.float32),
           "outcome": np.zeros((len(arrays["record"]), 4), np.float32)}
    for fold in pr.mpm_folds(ctx.mpm_store()):
        rows_ = np.flatnonzero(arrays["heldout_group"] == fold.held_out)
        if not len(rows_):
            continue
        p = _predict_onestep(_mpm_fold_model(ctx, fold, seed, condition), arrays, ctx.device, 64, rows_)
        out["delta_m"][rows_], out["outcome"][rows_] = p["delta_m"], p["outcome"]
    return out


def _real_models(ctx: RunContext, seed: int) -> dict:
    """table5's Local and PileBelief of ``seed``, trained and selected on the dev segments as
    ``tables.real.seed_errors`` does (table5 caches errors, not weights)."""
    store = ctx.real_store()
    views = {s: real.RealView(store, r) for s, r in real_tables.split_records(store).items()}
    local, pb, _ = real_tables.train_selected(ctx, TensorData.from_view(views["train"], ctx.device), views, seed)
    return {"local": local, "pilebelief": pb}


MPM_CONDITIONS = {"local": "Local", "pilebelief": "Recent three"}
"""--model of the MPM tables -> the fold model (and table row) it is."""
TILES_SETS = ("onestep", "rollout", "decision")


def in_repo_models(table: str) -> dict[str, str]:
    """{--model name: the row of ``table`` its exported predictions reproduce}."""
    sets = {ts.name for ts in pr.table_sets(table)}
    if sets <= set(TILES_SETS):
        return dict(minislope.MODEL_LABELS)
    if table == "table3":  # the revisit-trained recursive PileBelief; "Zero memory" edits its evidence
        return {"pilebelief": "PileBelief (correct memory)"}
    if table == "table6":
        return dict(ARM_LABELS)
    if table == "table5":  # the controls (zero, shuffled history) edit PileBelief's inputs
        return {"local": "Local", "pilebelief": "PileBelief"}
    return dict(MPM_CONDITIONS)  # table4, 7, 8, 9; Fixed first three and In-view history read other windows


def export_predictions(table: str, targets: Path, model_name: str, seed: int, out: Path, ctx: RunContext) -> Path:
    """Write the predictions of in-repo ``model_name`` (``in_repo_models``; trained as ``table`` trains it
    with ``seed``, from its checkpoint where the table keeps one) over the exported ``targets`` of ``table``."""
    models = in_repo_models(table)
    if model_name not in models:
        raise RunError(f"--model {model_name}: not an in-repo model of {table}; one of {', '.join(models)}")
    manifest, arrays = pr.read_targets(targets)
    if manifest["table"] != table:
        raise RunError(f"{targets}: targets of {manifest['table']}, not {table}; export {table}'s targets")
    if Path(out).exists():
        raise RunError(f"--out {out}: already exists; pass a new file name")
    trained: dict[str, object] = {}  # one training per model source, shared by the sets that read it

    def model_of(source: str, make):
        if source not in trained:
            trained[source] = make()
            trained[source].eval()
        return trained[source]

    sets = {}
    for name, a in arrays.items():
        ts = pr.TARGET_SETS[name]
        if a["store_hash"][0] != ts.store(ctx).content_hash:
            raise RunError(f"{targets}: targets of another {ts.panel} store than this run's; "
                           "export them with the same --scale, --data-seed and stores")
        if ts.protocol == "mpm":
            p = _predict_mpm(model_name, a, ctx, seed)
        elif ts.protocol == "real":
            p = _predict_onestep(model_of("real", lambda: _real_models(ctx, seed)[model_name]), a, ctx.device, 64)
        elif ts.panel == "ablation":
            p = _predict_ablation(model_name, ts, a, ctx, seed)
        elif ts.panel == "revisit":  # as table3 trains it
            p = _predict_onestep(model_of("revisit", lambda: ctx.trained(
                "revisit", "train", seed, window="all", k=minislope.REVISIT_K, models=("local", "pilebelief"),
                model_configs={"pilebelief": {"recursive": True, "raw_events": 1}})[model_name]), a, ctx.device)
        else:
            model = model_of("tiles", lambda: ctx.trained("tiles", "train", seed, window="recent")[model_name])
            p = (_predict_onestep(model, a, ctx.device) if ts.protocol == "onestep" else
                 _predict_rollout(model, a, ctx.device) if ts.protocol == "rollout" else
                 _predict_decision(model, a, ctx, seed))
        sets[name] = {"record": a["record"], "store_hash": a["store_hash"], **p}
    return pr.write_predictions(out, sets, model=f"{models[model_name]} (exported, seed {seed})")


# --------------------------------------------------------------------- CLI
def _context(args: argparse.Namespace) -> RunContext:
    check_device(args.device)  # before any data is generated
    return RunContext(scale=args.scale, data_seed=args.data_seed, device=args.device, progress=not args.no_progress,
                      data_dir=args.data, store_paths=dict(args.store))


def _store_flag(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH (e.g. tiles=data/tiles.zarr), got {text!r}")
    return name, Path(path)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scale", choices=Scale.choices(), default=Scale.SMOKE.value, help="smoke | paper | large")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the MiniSlope panels (as `pbbench run`)")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--data", metavar="DIR", type=Path, help="a folder of your <panel>.zarr stores (as `pbbench run`)")
    p.add_argument("--store", metavar="NAME=PATH", action="append", default=[], type=_store_flag,
                   help="one store by panel name; repeatable; before --data")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def register(sub: argparse._SubParsersAction) -> None:
    """Add `export-targets`, `score` and `export-predictions` to the `pbbench` subcommands."""
    names = ", ".join(pr.TABLE_SETS)
    p = sub.add_parser("export-targets", help="write a table's targets (inputs, history, keys) for an outside model")
    p.add_argument("table", help=f"one of {names}")
    p.add_argument("--out", type=Path, required=True, help="a new folder: manifest.json and <set>.npz")
    _common(p)
    p.set_defaults(handler=_export_targets)
    p = sub.add_parser("score", help="score prediction files (one per seed) and print the row beside the leaderboard")
    p.add_argument("table", help=f"one of {names}")
    p.add_argument("predictions", nargs="+", type=Path, help="prediction .npz files, one per seed (docs/predictions.md)")
    p.add_argument("--label", default=None, help="row label (default: the files' model entry)")
    _common(p)
    p.set_defaults(handler=_score)
    p = sub.add_parser("export-predictions", help="an in-repo model's predictions over exported targets")
    p.add_argument("table", help=f"one of {names}")
    p.add_argument("--targets", type=Path, required=True, help="the folder `pbbench export-targets` wrote")
    p.add_argument("--model", default="local", help="an in-repo model of the table: local, convgru, transformer, "
                   f"pilebelief (table3: pilebelief; table6: an arm, {', '.join(ARMS)})")
    p.add_argument("--seed", type=int, default=0, help="training seed of the checkpoint")
    p.add_argument("--out", type=Path, required=True, help="the prediction file to write (.npz)")
    _common(p)
    p.set_defaults(handler=_export_predictions)


def _export_targets(args: argparse.Namespace) -> int:
    print(pr.export_targets(args.table, args.out, _context(args)))
    return 0


def _score(args: argparse.Namespace) -> int:
    print(score(args.table, args.predictions, _context(args), args.label)[1], end="")
    return 0


def _export_predictions(args: argparse.Namespace) -> int:
    print(export_predictions(args.table, args.targets, args.model, args.seed, args.out, _context(args)))
    return 0
