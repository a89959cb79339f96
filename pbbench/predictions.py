"""Predictions as data: the targets an outside model is scored on, and the file of its predictions.

A table scores one or more *target sets*, each read through one protocol (``TARGET_SETS``):

- ``onestep``: one prediction per target record, from its current crop, action and causal history
  (one-step J, per-output MAEs, within-group scores);
- ``rollout``: five-step observation-free rollouts; step 1's crop, every step's action and
  transform, and the measured evidence scoops before step 1 (J_1:h);
- ``decision``: seven candidate actions per decision state, one score each (regret, Top-1, pairwise);
- ``mpm``: one prediction per held-out Newton/MPM target (scoop 5 on, recent three events), each by a
  model trained without the target's material group (leave-one-group-out; table4, 7, 8, 9);
- ``real``: one prediction per held-out scan target through the real-data interface (no actions,
  history laid over the current crop; table5).

``export_targets`` writes, per set, ``<set>.npz`` with the model inputs and the keys, and a
``manifest.json`` (stores, hashes, windows, the training records the in-repo models learn from).
Labels (``target_*``, ``candidate_outcome``) are never written there: ``pbbench score`` reads them
from the stores. Every row is keyed by (store content hash, record number); a prediction file
holds, per set it answers, the same keys in the same order beside the predicted values
(``PREDICTION_FIELDS``; docs/predictions.md). Shape letters: N targets, E rollout episodes,
S = 5 steps, K history events, A x L = 33 x 25 crop cells, C = 7 candidates.

Not expressible as predictions: fig-persistence (checks of the in-repo models' recursive state), the
closed-loop and drift studies (an environment in the loop, no fixed targets), the ``X - Y`` rows of
table5 and table7 (differences of two in-repo conditions) and, inside scorable tables, the control
rows that edit one trained network's evidence (table2's interventions, table3's zero memory, table5's
zero and shuffled history, MPM in-view history). ``table_sets`` names the scorable tables.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from pbbench.context import RunContext
from pbbench.errors import DataError, MissingFileError, RunError
from pbbench.protocols import mpm as mpm_protocol
from pbbench.protocols import real as real_protocol
from pbbench.protocols import rollout as rollout_protocol
from pbbench.tables import minislope
from pbbench.tables import real as real_tables
from pbdata.dataset import TransitionView
from pbdata.schema import CROP_SHAPE
from pbdata.splits import Fold, material_folds
from pbdata.store import Store

TARGETS_FORMAT = "pilebelief-targets/1"
PREDICTIONS_FORMAT = "pilebelief-predictions/1"
ROLLOUT_STEPS = minislope.ROLLOUT_STEPS
CANDIDATES = 7
LABEL_KEYS = ("target_delta_m", "target_valid", "target_outcome", "target_outcome_measured", "candidate_outcome")
"""Batch keys that are labels: never exported as inputs."""


@dataclasses.dataclass(frozen=True)
class TargetSet:
    """One set of targets a table scores, and how its records and history windows are chosen."""

    name: str
    """File stem and prediction-key prefix, e.g. "onestep"."""
    protocol: str
    """onestep | rollout | decision | mpm | real: what a prediction of this set holds, how it is scored."""
    panel: str
    """The store the targets are records of: a MiniSlope panel, ``mpm`` or ``scans`` (``store``)."""
    window: str = "recent"
    """History window of each target (``pbdata.splits``); rollout: the evidence before step 1."""
    k: int = 3
    """History budget [events]."""
    select: Callable[[RunContext], np.ndarray] | None = None
    """Target record numbers; None: the panel's validation targets (``RunContext.records``)."""
    train_splits: tuple[str, ...] = ("train",)
    """Splits of ``train_panel`` the in-repo models learn from (listed in the manifest)."""
    train_panel: str = "tiles"
    """The panel those splits are of."""

    def records(self, ctx: RunContext) -> np.ndarray:
        return self.select(ctx) if self.select is not None else ctx.records(self.panel, "val")

    def store(self, ctx: RunContext) -> Store:
        """The store of the targets, opened as `pbbench run` opens it."""
        return {"mpm": ctx.mpm_store, "scans": ctx.real_store}.get(self.panel, lambda: ctx.store(self.panel))()

    def view(self, ctx: RunContext) -> TransitionView:
        """The targets with their history windows, as the protocol reads them (labels included)."""
        if self.protocol == "real":
            return real_protocol.RealView(self.store(ctx), self.records(ctx))
        return TransitionView(self.store(ctx), self.records(ctx), window=self.window, k=self.k)

    def train_records(self, ctx: RunContext) -> dict[str, list[int]]:
        """{name: record numbers} the in-repo models learn from (the manifest's ``train``)."""
        if self.protocol == "mpm":  # one model per held-out material group, trained on the other groups
            return {f"fold{f.held_out}": f.train.tolist() for f in mpm_folds(self.store(ctx))}
        if self.protocol == "real":
            return {s: real_tables.split_records(self.store(ctx))[s].tolist() for s in self.train_splits}
        return {s: ctx.records(self.train_panel, s).tolist() for s in self.train_splits}


def _revisit(gap: int) -> Callable[[RunContext], np.ndarray]:
    def select(ctx: RunContext) -> np.ndarray:  # table3's targets of one gap
        idx = ctx.store("revisit").index()
        return idx.index[(idx["split"] == "val") & (idx["matched_group"] >= 0)
                         & (idx["scenario"] == f"revisit:gap{gap}")].to_numpy()
    return select


def mpm_folds(store: Store) -> list[Fold]:
    """The MPM tables' folds (``pbdata.splits.Fold``) that hold targets, each with ``test`` cut to its
    targets (valid, scoop 5 on), in the order ``tables.mpm.fold_errors`` evaluates them."""
    idx = store.index()
    folds = []
    for fold in material_folds(idx[idx["valid"].astype(bool)]):
        held = fold.test[mpm_protocol.target_mask(idx.loc[fold.test])]
        if len(held):  # a group without a fifth scoop is not eligible (as the tables)
            folds.append(dataclasses.replace(fold, test=held))
    if not folds:
        raise DataError(f"{store.path}: no valid MPM target from scoop {mpm_protocol.FIRST_TARGET_SCOOP} on; the MPM "
                        "tables need segments of at least five scoops")
    return folds


def _mpm_targets(ctx: RunContext) -> np.ndarray:
    return np.concatenate([f.test for f in mpm_folds(ctx.mpm_store())])


def _real_targets(ctx: RunContext) -> np.ndarray:
    return real_tables.split_records(ctx.real_store())["heldout"]


TARGET_SETS = {s.name: s for s in (
    TargetSet("onestep", "onestep", "tiles"),
    TargetSet("rollout", "rollout", "rollout", window="all"),
    TargetSet("decision", "decision", "decision", train_splits=("train", "calibration"), train_panel="decision"),
    TargetSet("onestep-revisit-gap1", "onestep", "revisit", "all", minislope.REVISIT_K, _revisit(1),
              train_panel="revisit"),
    TargetSet("onestep-revisit-gap20", "onestep", "revisit", "all", minislope.REVISIT_K, _revisit(20),
              train_panel="revisit"),
    TargetSet("onestep-ablation", "onestep", "ablation", train_panel="ablation"),
    TargetSet("mpm", "mpm", "mpm", "recent", mpm_protocol.K, _mpm_targets, train_panel="mpm"),
    TargetSet("real", "real", "scans", "recent", real_protocol.K, _real_targets, train_splits=("train", "dev"),
              train_panel="scans"),
)}
TABLE_SETS = {
    "table1": ("onestep", "rollout", "decision"),
    "table2": ("onestep",),
    "table3": ("onestep-revisit-gap1", "onestep-revisit-gap20"),
    "table6": ("onestep-ablation",),
    "fig-rollout": ("rollout",),
    "fig-decision": ("decision",),
    "table4": ("mpm",),
    "table5": ("real",),
    "table7": ("mpm",),
    "table8": ("mpm",),
    "table9": ("mpm",),
}
"""The target sets each scorable table reads (module docstring: what is not scorable, and why)."""

PREDICTION_FIELDS = {
    "onestep": {"delta_m": ((*CROP_SHAPE,), "post - pre height [m]"),
                "outcome": ((4,), "[bucket_volume_m3, peak_force_kn, boundary_flow_m3, failure_volume_m3]")},
    "rollout": {"delta_m": ((ROLLOUT_STEPS, *CROP_SHAPE), "per step post - pre height [m]"),
                "outcome": ((ROLLOUT_STEPS, 4), "per step [V m3, F kN, q m3, R m3]")},
    "decision": {"score": ((CANDIDATES,), "score per candidate [utility units]; the highest is selected")},
    "mpm": {"delta_m": ((*CROP_SHAPE,), "post - pre height [m]"),
            "outcome": ((4,), "[V m3, F kN, q m3, R m3]; V and F are scored, q and R any finite value")},
    "real": {"delta_m": ((*CROP_SHAPE,), "post - pre height [m]"),
             "outcome": ((4,), "[V m3, F kN, q m3, R m3]; only V is scored, the rest any finite value")},
}
"""Per protocol: predicted array -> (shape after the row axis, meaning). Beside them every set has
``record`` (int64) and ``store_hash`` (str) of the key shape: (N,) or, for rollout, (E,)."""


def table_sets(table: str) -> tuple[TargetSet, ...]:
    """The target sets of ``table``; RunError naming the scorable tables for another name."""
    if table not in TABLE_SETS:
        raise RunError(f"{table!r}: not a table scored from predictions (its rows edit or difference the in-repo "
                       f"models, or run an environment in the loop); scorable: {', '.join(TABLE_SETS)}")
    return tuple(TARGET_SETS[n] for n in TABLE_SETS[table])


# ------------------------------------------------------------------ targets
def rollout_records(ctx: RunContext) -> tuple[np.ndarray, int]:
    """(E, S) record numbers of each rollout episode's steps and the measured evidence scoops before step 1."""
    store = ctx.store("rollout")
    measured = rollout_protocol.measured_scoops(store)
    return np.stack(rollout_protocol.episode_steps(store, ROLLOUT_STEPS, measured), 1), measured


def _inputs(batch: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v for k, v in batch.items() if k not in LABEL_KEYS}


def target_inputs(ctx: RunContext, ts: TargetSet) -> dict[str, np.ndarray]:
    """What a model reads for set ``ts``: the keys (``record``, ``store_hash``) and the inputs.

    onestep / decision: every TransitionView batch key but the labels, (N, ...); decision adds
    ``candidate_action`` (N, C, 8). rollout: ``record`` (E,) of step 1 (the episode's key) and
    ``step_record`` (E, S) of every step; ``height_m``, ``valid`` (E, A, L) of
    step 1; ``action`` (E, S, 8), ``transform`` (E, S, 3) of every step; the evidence ``hist_*``
    (E, K, ...) with K = ``measured`` (0: no evidence, the first step is the local prior's).
    """
    store = ts.store(ctx)
    if ts.protocol == "rollout":
        rows, measured = rollout_records(ctx)
        view = TransitionView(store, rows.ravel(), window="none")
        if len(view) != rows.size:  # an invalid step would shift every later episode's rows
            raise DataError(f"{store.path}: a rollout step is an invalid record; regenerate the rollout panel")
        b = view.batch(np.arange(len(view)))
        e, s = rows.shape
        out = {"record": rows[:, 0], "step_record": rows, "height_m": b["height_m"].reshape(e, s, *CROP_SHAPE)[:, 0],
               "valid": b["valid"].reshape(e, s, *CROP_SHAPE)[:, 0],
               "action": b["action"].reshape(e, s, -1), "transform": b["transform"].reshape(e, s, -1),
               "episode_id": b["episode_id"].reshape(e, s)[:, 0], "measured": np.array(measured)}
        first = TransitionView(store, rows[:, 0], window="all" if measured else "none", k=max(measured, 1))
        ev = first.batch(np.arange(len(first)))
        out |= {k: v for k, v in ev.items() if k.startswith("hist_")}
        if not measured:
            out |= {k: v[:, :0] for k, v in ev.items() if k.startswith("hist_")}  # (E, 0, ...)
    else:
        view = ts.view(ctx)
        out = _inputs(view.batch(np.arange(len(view))))
        if ts.protocol == "mpm":  # the fold a target is held out in: its model never saw this group
            out["heldout_group"] = view.index["material_group"].to_numpy()[view.records].astype(np.int64)
    out["store_hash"] = np.full(out["record"].shape[:1], store.content_hash)
    return out


def export_targets(table: str, out: Path, ctx: RunContext) -> Path:
    """Write ``<set>.npz`` per target set of ``table`` and ``manifest.json`` under ``out``; return the manifest.

    A folder that already holds a manifest is an error (nothing written is overwritten)."""
    out = Path(out)
    manifest_path = out / "manifest.json"
    if manifest_path.exists():
        raise RunError(f"{out}: already holds exported targets (manifest.json); pass a new folder to --out")
    sets = table_sets(table)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"format": TARGETS_FORMAT, "table": table, "scale": str(ctx.scale), "data_seed": ctx.data_seed,
                "prediction_format": PREDICTIONS_FORMAT, "sets": {}}
    for ts in sets:
        arrays = target_inputs(ctx, ts)
        np.savez(out / f"{ts.name}.npz", **arrays)
        store = train_store = ts.store(ctx)
        if ts.train_panel != ts.panel:
            train_store = ctx.store(ts.train_panel)
        manifest["sets"][ts.name] = {
            "protocol": ts.protocol, "file": f"{ts.name}.npz", "rows": int(len(arrays["record"])),
            "store": {"panel": ts.panel, "path": str(store.path), "content_hash": store.content_hash},
            "window": ts.window if ts.protocol != "rollout" else "measured evidence before step 1",
            "k": ts.k if ts.protocol != "rollout" else int(arrays["measured"]),
            "predict": {k: [list(shape), what] for k, (shape, what) in PREDICTION_FIELDS[ts.protocol].items()},
            "train": {"panel": ts.train_panel, "path": str(train_store.path), "content_hash": train_store.content_hash,
                      "records": ts.train_records(ctx)},
        }
    tmp = manifest_path.with_suffix(".partial")
    tmp.write_text(json.dumps(manifest, indent=1))
    tmp.replace(manifest_path)
    return manifest_path


def read_targets(folder: Path) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    """(manifest, {set: arrays}) of an ``export_targets`` folder."""
    folder = Path(folder)
    path = folder / "manifest.json"
    if not path.is_file():
        raise MissingFileError(f"{folder}: no manifest.json; write the targets with `pbbench export-targets TABLE --out {folder}`")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != TARGETS_FORMAT:
        raise DataError(f"{path}: format {manifest.get('format')!r}, not {TARGETS_FORMAT}; export the targets again")
    with_arrays = {}
    for name, s in manifest["sets"].items():
        with np.load(folder / s["file"]) as z:
            with_arrays[name] = {k: z[k] for k in z.files}
    return manifest, with_arrays


# -------------------------------------------------------------- predictions
def write_predictions(path: Path, sets: Mapping[str, Mapping[str, np.ndarray]], model: str = "") -> Path:
    """Write one model's predictions (one seed) as ``path`` (.npz): ``sets`` is {set name: {"record",
    "store_hash", and the ``PREDICTION_FIELDS`` of its protocol}}; ``model`` labels the row."""
    path = Path(path)
    if path.suffix != ".npz":
        raise DataError(f"{path}: a prediction file ends in .npz")
    if path.exists():
        raise DataError(f"{path}: already exists; pass a new file name")
    arrays = {"format": np.array(PREDICTIONS_FORMAT), "model": np.array(model)}
    for name, fields in sets.items():
        arrays |= {f"{name}/{k}": np.asarray(v) for k, v in fields.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return path


def read_predictions(path: Path) -> tuple[str, dict[str, dict[str, np.ndarray]]]:
    """(model label, {set: {field: array}}) of a prediction file; DataError on a foreign format."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: no such prediction file; write one as docs/predictions.md shows")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: not an .npz prediction file ({e})") from None
    with z:
        files = {k: z[k] for k in z.files}
    fmt = str(files.pop("format", ""))
    if fmt != PREDICTIONS_FORMAT:
        raise DataError(f"{path}: format {fmt!r}, not {PREDICTIONS_FORMAT!r}; add format={PREDICTIONS_FORMAT!r} "
                        "(docs/predictions.md)")
    model = str(files.pop("model", "")) or path.stem
    sets: dict[str, dict[str, np.ndarray]] = {}
    for key, v in files.items():
        name, sep, field = key.partition("/")
        if not sep:
            raise DataError(f"{path}: entry {key!r} is not <set>/<field>; sets: {', '.join(TARGET_SETS)}")
        sets.setdefault(name, {})[field] = v
    return model, sets


def _key(h: str, r: int) -> str:
    return f"(store {h[:16]}, record {int(r)})"


def check_keys(path: Path, ts: TargetSet, pred: Mapping[str, np.ndarray], want_hash: str,
               want_records: np.ndarray) -> None:
    """DataError naming the first bad key unless ``pred`` holds exactly ``want_records`` of the store
    ``want_hash``, each once and in that order; then that every predicted array has its shape and is finite.

    Checked in this order, each naming its first offending key: a foreign store hash, a duplicated
    key, a record that is no target, a missing target, a row out of order."""
    where = f"{path} [{ts.name}]"
    for field in ("record", "store_hash"):
        if field not in pred:
            raise DataError(f"{where}: no {ts.name}/{field}; every set keys its rows by record and store_hash")
    rec, hashes = np.asarray(pred["record"]), np.asarray(pred["store_hash"]).astype(str)
    if rec.ndim != 1 or hashes.shape != rec.shape or not np.issubdtype(rec.dtype, np.integer):
        raise DataError(f"{where}: record (int) and store_hash (str) must be two 1-D arrays of one length, got "
                        f"{rec.dtype}{list(rec.shape)} and {list(hashes.shape)}")
    foreign = np.flatnonzero(hashes != want_hash)
    if foreign.size:
        i = foreign[0]
        raise DataError(f"{where}: key {_key(hashes[i], rec[i])} is of another store, not {ts.panel} {want_hash[:16]}; "
                        f"predict on targets exported from this data (`pbbench export-targets`)")
    seen: set[int] = set()
    for r in rec.tolist():
        if r in seen:
            raise DataError(f"{where}: key {_key(want_hash, r)} appears twice; one row per target")
        seen.add(r)
    want = np.asarray(want_records).ravel()
    targets = set(want.tolist())
    for r in rec.tolist():
        if r not in targets:
            raise DataError(f"{where}: key {_key(want_hash, r)} is not a target of {ts.name}; predict the exported rows only")
    for r in want.tolist():
        if r not in seen:
            raise DataError(f"{where}: key {_key(want_hash, r)} is missing; predict every exported row")
    order = np.flatnonzero(rec != want)  # same keys, once each: only the order can differ now
    if order.size:
        i = order[0]
        raise DataError(f"{where}: key {_key(want_hash, rec[i])} is out of order at row {i} (the targets have "
                        f"record {int(want[i])} there); write rows in the exported order")
    for field, (shape, _) in PREDICTION_FIELDS[ts.protocol].items():
        if field not in pred:
            raise DataError(f"{where}: no {ts.name}/{field} {list(shape)} per row; see docs/predictions.md")
        v = np.asarray(pred[field])
        if v.shape != (len(rec), *shape):
            raise DataError(f"{where}: {ts.name}/{field} has shape {list(v.shape)}, expected {[len(rec), *shape]}")
        bad = ~np.isfinite(v.reshape(len(rec), -1)).all(1)
        if bad.any():
            raise DataError(f"{where}: {ts.name}/{field} of key {_key(want_hash, rec[np.flatnonzero(bad)[0]])} is not "
                            "finite; predict a number for every cell and channel")


def sets_in(table: str, sets: Sequence[str]) -> list[str]:
    """Names of ``table``'s target sets present in ``sets``."""
    return [n for n in TABLE_SETS[table] if n in sets]
