"""`pbbench run transfer`: MiniSlope pretraining fine-tuned on the Newton/MPM folds against MPM
alone, at fractions of each fold's training records (beyond the paper; docs/transfer.md).

The protocol is table4's (``pbbench.tables.mpm``): seven-fold leave-one-material-group-out, per fold
and seed Local, Fixed first three and Recent three, scored on the held-out group's valid targets
from the fifth scoop and aggregated within scene-seed groups, then materials. Two arms per fraction:

- **MPM alone**: ``train_fold`` on a nested seeded subset of the fold's training records; at
  fraction 1.0 it is table4's fold work itself (same cache, same numbers);
- **Fine-tuned**: the same, its local prior starting from the MiniSlope Local prior of table1
  (tiles training split, same seed; ``pretrained_local``): ``train_fold(..., pretrained=)``.

Rows: each arm's H mm, V L, F kN per condition and fraction (mean and t interval over seeds), the
paired difference fine-tuned minus MPM alone per seed, and the training records per fold.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pbbench import leaderboard as lb
from pbbench.context import RunContext, key_of
from pbbench.errors import ConfigError, DataError, RunError
from pbbench.models import LocalModel
from pbbench.protocols import mpm
from pbbench.tables import mpm as mpm_tables
from pbbench.train import load_checkpoint
from pbbench.train.config import derive_seed
from pbbench.train.mpm import CONDITIONS, train_fold
from pbdata.errors import StoreError
from pbdata.splits import material_folds
from pbdata.store import Store

FRACTIONS = (0.1, 0.25, 0.5, 1.0)
"""Fractions of each fold's training records the registered table trains on."""
MPM_ALONE, FINE_TUNED = "MPM alone", "MiniSlope + MPM"
ARMS = (MPM_ALONE, FINE_TUNED)
TRANSFER_KEY = "transfer-v1"
"""Tag in the cache keys: bump when the subsets, the pretraining or the fine-tuning change."""
PRETRAIN_PANEL, PRETRAIN_SPLIT, PRETRAIN_WINDOW = "tiles", "train", "recent"
"""table1's training data: its Local prior is the pretrained model."""
TABLE1_MODELS = tuple(inspect.signature(RunContext.trained).parameters["models"].default)
"""The models table1 trains together (its checkpoint key names them in this order)."""
PAIRED_NOTE = (f"'{FINE_TUNED} - {MPM_ALONE}' rows: per seed, the fine-tuned arm's value minus the MPM-alone arm's "
               "on the same fold subsets, targets and seed (negative: pretraining on MiniSlope helps).")
RECORDS_NOTE = ("train_records: training records per fold (mean over the folds) at that fraction; the subsets are "
                "nested (each fraction's records contain the smaller fractions') and drawn per seed and fold.")


def check_fractions(fractions: Sequence[float]) -> tuple[float, ...]:
    """``fractions`` as sorted distinct floats, each in (0, 1]; a ConfigError naming a bad one."""
    out = []
    for f in fractions:
        try:
            v = float(f)
        except (TypeError, ValueError):
            v = float("nan")
        if not 0.0 < v <= 1.0:
            raise ConfigError(f"transfer fraction {f!r}: not a fraction of the training records; use values in "
                              f"(0, 1], e.g. {','.join(f'{x:g}' for x in FRACTIONS)}")
        out.append(v)
    if not out:
        raise ConfigError(f"transfer fractions: none given; use values in (0, 1], e.g. {FRACTIONS}")
    return tuple(sorted(set(out)))


def nested_subset(records: np.ndarray, fraction: float, seed: int, held_out: int) -> np.ndarray:
    """The first ceil(fraction * n) of one seeded permutation of ``records`` (n,), in store order.

    One permutation per (seed, held-out group), so a smaller fraction's records are a subset of
    every larger one's; fraction 1.0 returns ``records`` unchanged (order included: table4's fold)."""
    (fraction,) = check_fractions([fraction])
    records = np.asarray(records)
    if fraction == 1.0:
        return records
    order = np.random.default_rng(derive_seed(seed, "transfer-subset", held_out)).permutation(len(records))
    n = max(1, math.ceil(fraction * len(records) - 1e-9))
    return np.sort(records[order[:n]])


def table1_local_path(ctx: RunContext, seed: int) -> Path:
    """Where table1's Local checkpoint of ``seed`` lies (``load_or_train``'s key for table1's models)."""
    store = ctx.store(PRETRAIN_PANEL)
    cfg = ctx.train_config(seed, models=TABLE1_MODELS)
    key = key_of(store.content_hash, ctx.records(PRETRAIN_PANEL, PRETRAIN_SPLIT).tolist(), PRETRAIN_WINDOW, 3,
                 cfg.key_dict())
    return ctx.root / ctx.scale / "ckpt" / key / "local" / f"seed{seed}" / "model.pt"


def pretrained_local(ctx: RunContext, seed: int) -> tuple[LocalModel, str]:
    """The MiniSlope Local model of ``seed`` and where it came from: table1's checkpoint when that
    exists, else the Local prior alone trained with table1's config on the same data (the same
    weights: stage one reads neither the other models nor their config fields)."""
    path = table1_local_path(ctx, seed)
    if path.exists():
        return load_checkpoint(path, ctx.device)[0], "table1 checkpoint"
    model = ctx.trained(PRETRAIN_PANEL, PRETRAIN_SPLIT, seed, window=PRETRAIN_WINDOW, models=("local",))["local"]
    return model, "trained here (local only)"


def layout(mini: Store, mpm_store: Store) -> dict:
    """What the MiniSlope and MPM records share and how they differ; a DataError when a model could
    not read both (crop, action or outcome shapes differ)."""
    out: dict = {}
    for field in ("pre_height_m", "action", "outcome", "action_to_world"):
        a, b = mini.read(field, [0]).shape[1:], mpm_store.read(field, [0]).shape[1:]
        if a != b:
            raise DataError(f"{field}: MiniSlope records {a} vs MPM records {b}; the transfer study needs one layout")
        out[f"{field}_shape"] = list(a)
    for name, s in (("minislope", mini), ("mpm", mpm_store)):
        idx = s.index()
        rec = idx.index[idx["valid"].astype(bool)].to_numpy()
        act = s.read("action", rec)
        h = s.read("pre_height_m", rec)
        o = s.read("outcome", rec)
        out[name] = {
            "records": int(len(rec)),
            "controller": "controller" in s.fields,
            "outcome_measured_fraction": [round(float(x), 4) for x in s.read("outcome_measured", rec).mean(0)],
            "action_range": {c: [round(float(act[:, i].min()), 4), round(float(act[:, i].max()), 4)]
                             for i, c in ((2, "travel_m"), (3, "depth_m"), (4, "speed_mps"), (5, "curl_deg"))},
            "pre_height_m_range": [round(float(np.nanmin(h)), 4), round(float(np.nanmax(h)), 4)],
            "outcome_median": [None if not np.isfinite(m) else round(float(m), 4) for m in np.nanmedian(o, 0)],
        }
    return out


def _fold_targets(store: Store, idx: pd.DataFrame) -> list[tuple]:
    """(fold, held-out targets) of every fold with a valid target from the fifth scoop (table4's)."""
    folds = []
    for fold in material_folds(idx[idx["valid"].astype(bool)]):
        held = fold.test[mpm.target_mask(idx.loc[fold.test])]
        if len(held):
            folds.append((fold, held))
    if not folds:
        raise StoreError(f"{store.path}: no valid target from scoop {mpm.FIRST_TARGET_SCOOP} on; the MPM tables "
                         "need segments of at least five scoops (the paper collection)")
    return folds


def _score(models: dict, store: Store, held: np.ndarray, device: str, idx: pd.DataFrame) -> dict:
    parts = [mpm.target_errors(models[label], store, held, window, device, index=idx).assign(condition=label)
             for label, window in CONDITIONS.items()]
    return pd.concat(parts, ignore_index=True).to_dict(orient="list")


def collect_errors(ctx: RunContext, fractions: Sequence[float]) -> tuple[dict, dict]:
    """({(arm, fraction): {seed: per-target errors of every fold}}, info): the study's fold work,
    trained once per (arm, fraction, fold, seed) and cached; info holds the datasets, the record
    counts, the pretraining's source and the layout comparison."""
    fractions = check_fractions(fractions)
    store = ctx.mpm_store()
    idx = store.index()
    folds = _fold_targets(store, idx)
    mini = ctx.store(PRETRAIN_PANEL)
    info = {"datasets": {"mpm": store.content_hash, PRETRAIN_PANEL: mini.content_hash},
            "layout": layout(mini, store), "train_records": {},
            "pretrained": {s: "not trained in this run (results cached)" for s in ctx.seeds}}
    scale = ctx.train_config(0).epoch_scale
    table4 = mpm_tables.fold_errors(ctx) if 1.0 in fractions else {}
    errors: dict = {}
    for seed in ctx.seeds:
        pretrain_key = [mini.content_hash, ctx.train_config(seed, models=("local",)).key_dict()]
        pretrained = None
        for f in fractions:
            counts = []
            for fold, held in folds:
                sub = nested_subset(fold.train, f, seed, fold.held_out)
                counts.append(len(sub))
                base = mpm_tables.fold_key(store, fold.held_out, seed, ctx)
                for arm in ARMS:
                    if arm == MPM_ALONE and f == 1.0:
                        continue  # table4's fold, below
                    key = [TRANSFER_KEY, arm, f, *base] + (pretrain_key if arm == FINE_TUNED else [])
                    out_dir = ctx.root / ctx.scale / "ckpt" / "transfer" / key_of(*key, ctx.device) / f"fold{fold.held_out}"

                    def compute(arm=arm, sub=sub, held=held, out_dir=out_dir, seed=seed):
                        nonlocal pretrained
                        if arm == MPM_ALONE:
                            models = train_fold(store, sub, seed, ctx.device, scale, out_dir)
                        else:
                            if pretrained is None:
                                pretrained, info["pretrained"][seed] = pretrained_local(ctx, seed)
                            models = train_fold(store, sub, seed, ctx.device, scale, out_dir, pretrained)
                        return _score(models, store, held, ctx.device, idx)

                    frame = pd.DataFrame(ctx.cached("transfer-fold", key, compute))
                    errors.setdefault((arm, f), {}).setdefault(seed, []).append(frame)
            info["train_records"].setdefault(f, []).append(float(np.mean(counts)))
            if f == 1.0:
                e = table4[seed]
                errors.setdefault((MPM_ALONE, f), {})[seed] = [e[e["condition"].isin(list(CONDITIONS))]]
    return {k: {s: pd.concat(v, ignore_index=True) for s, v in by_seed.items()} for k, by_seed in errors.items()}, info


def _group(arm: str, condition: str, fraction: float) -> str:
    return f"{arm}, {condition}, fraction {fraction:g}"


def rows_of(errors: dict, info: dict, fractions: Sequence[float]) -> list[lb.Row]:
    """Leaderboard rows: per arm, condition and fraction the table4 metrics; the paired rows; the
    training records per fraction."""
    rows = []
    for f in check_fractions(fractions):
        values = {}
        for arm in ARMS:
            for label in CONDITIONS:
                for j, m in enumerate(mpm_tables.METRICS):
                    v = [mpm.aggregate(e[e["condition"] == label], m) for e in errors[(arm, f)].values()]
                    values[(arm, label, m)] = v
                    paper = mpm_tables.PAPER_TABLE4[label][j] if arm == MPM_ALONE and f == 1.0 else None
                    rows.append(lb.Row(_group(arm, label, f), m, v, paper))
        for label in CONDITIONS:
            for m in mpm_tables.METRICS:
                diff = list(np.subtract(values[(FINE_TUNED, label, m)], values[(MPM_ALONE, label, m)]))
                rows.append(lb.Row(_group(f"{FINE_TUNED} - {MPM_ALONE}", label, f), m, diff, note=PAIRED_NOTE))
        rows.append(lb.Row(f"Training records, fraction {f:g}", "train_records", info["train_records"][f],
                           note=RECORDS_NOTE))
    return rows


def transfer_study(ctx: RunContext, fractions: Sequence[float] = FRACTIONS) -> tuple[list[lb.Row], dict]:
    """The study at ``fractions`` (each in (0, 1]): rows and meta as table4's, marked PARTIAL on a
    partial MPM collection (the runner then writes under runs/, never to leaderboards/)."""
    fractions = check_fractions(fractions)
    path = ctx.user_path("mpm") or ctx.mpm_default_path()
    if not path.exists():  # before any MiniSlope data is made or trained for the study
        raise RunError(f"{path}: no MPM store (`pbbench run transfer` fine-tunes on it); make one with `pbdata generate "
                       f"mpm --scale {ctx.scale} --out {path}` (paper scale on a GPU, docs/mpm.md) and pass "
                       f"--mpm-store {path}")
    errors, info = collect_errors(ctx, fractions)
    meta = mpm_tables.run_meta(ctx, "Transfer: MiniSlope pretraining fine-tuned on the Newton/MPM folds against MPM "
                                 "alone, at fractions of each fold's training records (table4 protocol)")
    meta["datasets"] = info["datasets"]
    meta["config"]["transfer"] = {
        "fractions": list(fractions), "arms": list(ARMS), "subsets": "nested, seeded per (seed, held-out group)",
        "pretrain": {"panel": PRETRAIN_PANEL, "split": PRETRAIN_SPLIT, "model": "local prior of table1",
                     "train": meta_train(ctx), "source": {str(k): v for k, v in info["pretrained"].items()}},
        "fine_tune": "local prior from the pretrained weights, MPM budget and fixed outcome scales; the recursive "
                     "PileBelief trained around it from its seeded initialisation (pbbench.train.mpm.train_fold)",
        "layout": info["layout"]}
    return rows_of(errors, info, fractions), meta


def meta_train(ctx: RunContext) -> dict:
    """The pretraining's TrainConfig (seed 0), as saved in its checkpoint."""
    return ctx.train_config(0, models=("local",)).to_dict()


def transfer(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Local, Fixed first three, Recent three at ``FRACTIONS`` of the MPM training records, MPM alone
    and fine-tuned from MiniSlope, with paired differences."""
    return transfer_study(ctx, FRACTIONS)


TRANSFER_TABLES = {"transfer": transfer}
TRANSFER_DESCRIPTIONS = {"transfer": "MiniSlope-pretrained Local prior fine-tuned on the MPM folds vs MPM alone at "
                                     "0.1-1.0 of the training records (beyond the paper; tiles, mpm; docs/transfer.md)"}
