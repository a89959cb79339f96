"""`pbbench export-targets`, `pbbench score`, `pbbench export-predictions`: a benchmark row for a model
that lives outside this repository.

``score`` reads prediction files (``pbbench.predictions``; one file per training seed), checks their
keys against the table's targets, and computes the table's metrics with the protocols' own code
(``onestep.scores`` and ``within_group_scores``, the rollout's per-step J of ``metrics``, ``metrics.
decision_scores``) and the leaderboards' interval (``leaderboard.Row``: Student t over the files).
It prints that row beside the committed rows of the same table and scale. ``export_predictions``
writes an in-repo model's predictions over exported targets (from its cached checkpoint), so the
path an outside model takes can be checked against ``pbbench run``.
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
from pbbench.models import obs_from_batch, rollout
from pbbench.models.decision_head import DecisionConfig, features_from_batch
from pbbench.protocols import decision, metrics, onestep
from pbbench.tables import minislope
from pbbench.train import calibrate, train_decision_head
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
}
WITHIN_GROUP_SETS = ("onestep",)
"""Sets on a matched panel whose tables report the within-group scores."""
assert set(TABLE_METRICS) == set(pr.TABLE_SETS)


# ------------------------------------------------------------------ labels
def _labels(ctx: RunContext, ts: pr.TargetSet) -> dict[str, np.ndarray]:
    """The set's keys and labels, read from its store the way the protocol reads them."""
    store = ctx.store(ts.panel)
    if ts.protocol == "rollout":
        rows, _ = pr.rollout_records(ctx)
        view = TransitionView(store, rows.ravel(), window="none")
        b = view.batch(np.arange(len(view)))
        e, s = rows.shape
        return {"record": rows[:, 0], "hash": store.content_hash,
                **{k: b[k].reshape(e, s, *b[k].shape[1:]) for k in ("target_delta_m", "target_valid", "target_outcome",
                                                                     "target_outcome_measured")}}
    view = TransitionView(store, ts.records(ctx), window="none")
    b = view.batch(np.arange(len(view)))
    keys = ("candidate_action", "candidate_outcome") if ts.protocol == "decision" else (
        "target_delta_m", "target_valid", "target_outcome", "target_outcome_measured", "matched_group")
    return {"record": b["record"], "hash": store.content_hash, **{k: b[k] for k in keys}}


def _set_scores(ts: pr.TargetSet, lab: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray]) -> dict[str, float]:
    if ts.protocol == "onestep":
        p = {"delta": pred["delta_m"], "outcome": pred["outcome"], "target_delta": lab["target_delta_m"],
             "target_valid": lab["target_valid"], "target_outcome": lab["target_outcome"],
             "target_measured": lab["target_outcome_measured"], "group": lab["matched_group"]}
        return onestep.scores(p) | (onestep.within_group_scores(p) if ts.name in WITHIN_GROUP_SETS else {})
    if ts.protocol == "rollout":  # as rollout.joint_rollout: J per step, J_1:h the mean of the first h
        J = [metrics.joint_error(metrics.height_mae_m(pred["delta_m"][:, s], lab["target_delta_m"][:, s],
                                                      lab["target_valid"][:, s]),
                                 metrics.outcome_mae(pred["outcome"][:, s], lab["target_outcome"][:, s],
                                                     lab["target_outcome_measured"][:, s]))
             for s in range(pr.ROLLOUT_STEPS)]
        return {f"J_1:{h}": float(np.mean(J[:h])) for h in range(1, pr.ROLLOUT_STEPS + 1)}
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
        per_file.append({metric: values[f"{s}|{k}"] for metric, s, k in TABLE_METRICS[table] if s in present})
    missing = [s.name for s in sets if s.name not in answered]
    return model, per_file, missing


def rows(table: str, label: str, per_file: Sequence[Mapping[str, float]]) -> list[lb.Row]:
    """Leaderboard rows of one model: one value per file (seed), the leaderboard's interval."""
    return [lb.Row(label, metric, [f[metric] for f in per_file]) for metric, _, _ in TABLE_METRICS[table]
            if metric in per_file[0]]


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


def report(table: str, ours: Sequence[lb.Row], missing: Sequence[str], ctx: RunContext) -> str:
    """Markdown: each metric's row of ours above the committed rows of that metric."""
    path, theirs, prov = committed(table, ctx)
    lines = [f"# {table} ({ctx.scale} scale): {ours[0].group}, {len(ours[0].values)} prediction file(s)", ""]
    if missing:
        lines += [f"Not predicted (their metrics are left out): {', '.join(missing)}.", ""]
    if not theirs:
        lines += [f"No committed {path} to compare with (`pbbench run {table} --scale {ctx.scale}` writes it).", ""]
    else:
        hashes = {s.panel: ctx.store(s.panel).content_hash for s in pr.table_sets(table)}
        other = sorted(p for p, h in prov.get("datasets", {}).items() if p in hashes and hashes[p] != h)
        lines += [f"Committed rows: {path}" + (f" (made on other {', '.join(other)} data: not comparable)" if other
                                               else ""), ""]
    lines += [lb.INTERVAL_NOTE.format(methods=ours[0].summary()["interval"]), "",
              "| row | metric | ours | 95% CI | n |", "|---|---|---|---|---|"]
    for r in ours:
        s = r.summary()
        ci = "-" if not np.isfinite(s["ci95_low"]) else f"[{s['ci95_low']:.4g}, {s['ci95_high']:.4g}]"
        lines.append(f"| **{r.group}** | {r.metric} | {_fmt(s['ours'])} | {ci} | {s['n']} |")
        for t in (t for t in theirs if t["metric"] == r.metric):
            low, high = float(t["ci95_low"]), float(t["ci95_high"])
            ci = "-" if not np.isfinite(low) else f"[{low:.4g}, {high:.4g}]"
            lines.append(f"| {t['group']} | {t['metric']} | {_fmt(float(t['ours']))} | {ci} | {t['n']} |")
    return "\n".join(lines) + "\n"


def score(table: str, files: Sequence[Path], ctx: RunContext, label: str | None = None) -> tuple[list[lb.Row], str]:
    """(rows, printed report) of prediction ``files`` (one per seed) on ``table``."""
    model, per_file, missing = score_files(table, files, ctx)
    ours = rows(table, label or model, per_file)
    return ours, report(table, ours, missing, ctx)


# ------------------------------------------------------ in-repo predictions
def _numeric(arrays: Mapping[str, np.ndarray], rows_: slice | np.ndarray = slice(None)) -> dict[str, np.ndarray]:
    return {k: v[rows_] for k, v in arrays.items() if v.ndim and v.dtype.kind in "fbiu"}


@torch.no_grad()
def _predict_onestep(model, arrays: Mapping[str, np.ndarray], device: str) -> dict[str, np.ndarray]:
    delta, outcome = [], []
    for i in range(0, len(arrays["record"]), BATCH_SIZE):
        pred = model.predict_batch(to_torch(_numeric(arrays, slice(i, i + BATCH_SIZE)), device))
        delta.append(pred.delta_m.cpu().numpy())
        outcome.append(pred.outcome.cpu().numpy())
    return {"delta_m": np.concatenate(delta), "outcome": np.concatenate(outcome)}


@torch.no_grad()
def _predict_rollout(model, arrays: Mapping[str, np.ndarray], device: str) -> dict[str, np.ndarray]:
    """As ``rollout.joint_rollout``: the measured evidence written first, then S imagined steps."""
    b = to_torch(_numeric(arrays), device)
    measured = int(arrays["measured"])
    obs = obs_from_batch({"height_m": b["height_m"], "valid": b["valid"], "transform": b["transform"][:, 0]})
    n = b["height_m"].shape[0]
    belief = model.belief_from_batch(b, track_height=True) if measured else model.init_belief(n, device)
    steps = range(b["action"].shape[1])
    preds, _ = rollout(model, belief, obs, [b["action"][:, s] for s in steps],
                       [b["transform"][:, s].float() for s in steps], local_first=not measured)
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


def export_predictions(table: str, targets: Path, model_name: str, seed: int, out: Path, ctx: RunContext) -> Path:
    """Write the predictions of in-repo ``model_name`` (trained on the tiles panel with ``seed``, from
    its checkpoint, trained here if missing) over the exported ``targets`` of ``table``."""
    if model_name not in minislope.MODELS:
        raise RunError(f"--model {model_name}: not an in-repo model; one of {', '.join(minislope.MODELS)}")
    manifest, arrays = pr.read_targets(targets)
    if manifest["table"] != table:
        raise RunError(f"{targets}: targets of {manifest['table']}, not {table}; export {table}'s targets")
    tiles_sets = {"onestep", "rollout", "decision"}
    if not set(arrays) <= tiles_sets:
        raise RunError(f"{table}: export-predictions covers the tiles-trained models' tables "
                       f"({', '.join(t for t, s in pr.TABLE_SETS.items() if set(s) <= tiles_sets)})")
    if Path(out).exists():
        raise RunError(f"--out {out}: already exists; pass a new file name")
    model = ctx.trained("tiles", "train", seed, window="recent")[model_name]
    model.eval()
    sets = {}
    for name, a in arrays.items():
        if a["store_hash"][0] != ctx.store(pr.TARGET_SETS[name].panel).content_hash:
            raise RunError(f"{targets}: targets of another {pr.TARGET_SETS[name].panel} store than this run's; "
                           "export them with the same --scale and --data-seed")
        protocol = pr.TARGET_SETS[name].protocol
        p = (_predict_onestep(model, a, ctx.device) if protocol == "onestep" else
             _predict_rollout(model, a, ctx.device) if protocol == "rollout" else
             _predict_decision(model, a, ctx, seed))
        sets[name] = {"record": a["record"], "store_hash": a["store_hash"], **p}
    return pr.write_predictions(out, sets, model=f"{minislope.MODEL_LABELS[model_name]} (exported, seed {seed})")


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
    p.add_argument("--model", default="local", help=f"one of {', '.join(minislope.MODELS)}")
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
