"""`pbbench run table4|table7|table8|table9`: the Newton/MPM results (paper Sec. 5.6.1, App. C.2-C.6).

Seven-fold leave-one-material-group-out (``pbdata.splits.material_folds``): per fold and seed,
Local, Fixed first three and Recent three are trained on the other groups
(``pbbench.train.mpm.train_fold``) and predict the held-out group's valid targets from the fifth
scoop. Per-target errors are cached per (fold, seed); every table aggregates them within
scene-seed groups, then over the groups of a material, then over materials
(``protocols.mpm.aggregate``), and reports mean and 95 % interval over seeds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pbbench import leaderboard as lb
from pbbench.context import RunContext, key_of
from pbbench.protocols import mpm
from pbbench.train.mpm import CONDITIONS, MPM_MODEL, MPM_TRAIN, train_fold
from pbdata.errors import StoreError
from pbdata.splits import material_folds

METRICS = ("height_mm", "V_l", "F_kn")
PAPER_TABLE4 = {"Local": (18.721, 35.808, 3.804), "Fixed first three": (15.228, 47.602, 4.064),
                "Recent three": (12.673, 33.666, 3.653)}
PAPER_TABLE7 = {  # per held-out material: (Local, Fixed, Recent) x (H mm, V L, F kN), paper App. C.4
    1400: ((51.023, 89.841, 4.844), (39.841, 94.580, 4.310), (32.312, 72.153, 4.460)),
    1475: ((16.198, 26.883, 4.528), (13.141, 43.864, 4.136), (12.350, 25.094, 2.826)),
    1550: ((13.778, 19.128, 4.250), (7.929, 36.216, 2.534), (8.869, 36.194, 4.249)),
    1625: ((8.921, 15.665, 4.308), (9.363, 35.755, 5.202), (7.688, 21.707, 4.089)),
    1700: ((7.568, 28.303, 1.707), (9.031, 39.022, 6.096), (6.502, 26.244, 2.883)),
    1850: ((14.839, 35.028, 3.188), (12.065, 36.175, 2.108), (8.320, 20.605, 3.413)),
}
PAPER_DIFFS = {("Local - Recent three", "height_mm"): 6.048, ("Local - Recent three", "V_l"): 2.142,
               ("Local - Recent three", "F_kn"): 0.151, ("Fixed first three - Recent three", "V_l"): 13.936}
PAPER_TABLE8 = {"Local": (39.361, 61.872, 5.236), "Fixed first three": (30.543, 72.863, 5.094),
                "Recent three": (26.321, 51.282, 4.191)}
PAPER_TABLE9 = {"Local": (69.238, 108.976, 5.503), "In-view history": (42.101, 87.891, 5.327),
                "Recent three": (40.821, 86.430, 5.325)}
SOURCE_15M = "mpm-15m"


def fold_key(store, held_out: int, seed: int, ctx: RunContext) -> list:
    """Cache key of one MPM fold's training and errors (also its checkpoint folder's name)."""
    return [store.content_hash, held_out, seed, ctx.scale, ctx.train_config(0).epoch_scale, MPM_TRAIN, MPM_MODEL]


def fold_dir(key: list, held_out: int, ctx: RunContext) -> Path:
    """Folder of one MPM fold's checkpoints (``train_fold`` writes ``<condition>/seed<s>/model.pt`` there)."""
    return ctx.root / ctx.scale / "ckpt" / "mpm" / key_of(*key, ctx.device) / f"fold{held_out}"


def fold_errors(ctx: RunContext) -> dict[int, pd.DataFrame]:
    """{seed: per-target errors of every fold} with a ``condition`` column (Local, Fixed first
    three, Recent three, In-view history); trained and evaluated once, then cached."""

    store = ctx.mpm_store()
    idx = store.index()
    scale = ctx.train_config(0).epoch_scale
    out = {}
    for seed in ctx.seeds:
        frames = []
        for fold in material_folds(idx[idx["valid"].astype(bool)]):
            held = fold.test[mpm.target_mask(idx.loc[fold.test])]
            if len(held) == 0:  # a group without a fifth scoop is not eligible (paper: six of seven)
                continue

            key = fold_key(store, fold.held_out, seed, ctx)

            def compute(fold=fold, held=held, seed=seed, key=key):
                models = train_fold(store, fold.train, seed, ctx.device, scale, fold_dir(key, fold.held_out, ctx))
                parts = [mpm.target_errors(models[label], store, held, window, ctx.device, index=idx).assign(condition=label)
                         for label, window in CONDITIONS.items()]
                parts.append(mpm.target_errors(models["Recent three"], store, held, "recent", ctx.device,
                                               intervene=mpm.in_view, index=idx).assign(condition="In-view history"))
                return pd.concat(parts, ignore_index=True).to_dict(orient="list")

            r = ctx.cached("mpm-fold", key, compute)
            frames.append(pd.DataFrame(r))
        if not frames:
            raise StoreError(f"{store.path}: no valid target from scoop {mpm.FIRST_TARGET_SCOOP} on; the MPM tables "
                             "need segments of at least five scoops (the paper collection)")
        out[seed] = pd.concat(frames, ignore_index=True)
    return out


def _rows(errors: dict[int, pd.DataFrame], conditions, paper: dict, subset=None) -> list[lb.Row]:
    rows = []
    for label in conditions:
        for j, m in enumerate(METRICS):
            vals = []
            for e in errors.values():
                e = e[e["condition"] == label]
                if subset is not None:
                    e = e[subset(e)]
                vals.append(mpm.aggregate(e, m))
            rows.append(lb.Row(label, m, vals, paper.get(label, (None,) * 3)[j]))
    return rows


def run_meta(ctx: RunContext, title: str) -> dict:
    """Meta of an MPM-protocol table (table4, 7-9 and the transfer study): the collection's hash and
    provenance, the MPM training budget, and ``title`` marked PARTIAL on a partial collection."""
    store = ctx.mpm_store()
    if store.complete is False:
        title += f" - PARTIAL collection ({store.units_done} of {store.planned_units} units), not a leaderboard"
    return {"datasets": {"mpm": store.content_hash}, "title": title,
            "config": {"train": MPM_TRAIN, "model": MPM_MODEL, "scale": ctx.scale,
                       "epoch_scale": ctx.train_config(0).epoch_scale},
            "mpm_collection": {"path": str(store.path), "generator": store.meta.get("generator"),
                               "scale": store.config.get("scale"), "made_on": store.meta.get("made_on", []),
                               "partial": store.partial_problem()}}


def table4(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Held-out material groups: H mm, V L, F kN for Local, Fixed first three, Recent three."""
    return _rows(fold_errors(ctx), CONDITIONS, PAPER_TABLE4), run_meta(ctx, "Newton/MPM held-out materials (paper Table 4)")


def table7(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Per held-out material group, and the paired differences with their t interval over materials."""
    errors = fold_errors(ctx)
    rows = []
    first = next(iter(errors.values()))
    for g in sorted(first["material_group"].unique()):
        for c, label in enumerate(CONDITIONS):
            for j, m in enumerate(METRICS):
                vals = [mpm.aggregate(e[(e["condition"] == label) & (e["material_group"] == g)], m)
                        for e in errors.values()]
                paper = PAPER_TABLE7.get(int(g), None)
                rows.append(lb.Row(f"{int(g)} {label}", m, vals, paper[c][j] if paper else None))
    for a, b in (("Local", "Recent three"), ("Fixed first three", "Recent three")):
        for m in METRICS:
            # values = per-material differences averaged over seeds, so the row's interval is
            # over materials, the unit App. C.4 resamples
            diffs = np.mean([mpm.per_material(e[e["condition"] == a], m).to_numpy()
                             - mpm.per_material(e[e["condition"] == b], m).to_numpy() for e in errors.values()], 0)
            rows.append(lb.Row(f"{a} - {b}", m, list(diffs), PAPER_DIFFS.get((f"{a} - {b}", m)), unit="material"))
    meta = run_meta(ctx, "Newton/MPM errors by held-out material group (paper Table 7)")
    return rows, meta | {"figure": ("fig_mpm_materials", "mpm_material_bars")}


def table8(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """The second collection wave ("added") subset of the table4 targets."""
    return (_rows(fold_errors(ctx), CONDITIONS, PAPER_TABLE8, lambda e: e["collection"] == "added"),
            run_meta(ctx, "Newton/MPM newly collected target subset (paper Table 8)"))


def table9(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """15-m scenes: Local, in-view history masking and full recent history."""
    return (_rows(fold_errors(ctx), ("Local", "In-view history", "Recent three"), PAPER_TABLE9,
                  lambda e: e["source"] == SOURCE_15M),
            run_meta(ctx, "Newton/MPM history masking in the 15-m scenes (paper Table 9)"))


MPM_TABLES = {"table4": table4, "table7": table7, "table8": table8, "table9": table9}
