"""Newton/MPM aggregation (paper App. C.2-C.4): errors averaged within scene-seed groups, then
over the scene groups of each material, then over materials; paired bootstrap over materials.

Inputs are per-target absolute errors with their grouping columns; outputs are plain floats,
so the same functions serve table4 (all held-out targets), table7 (per material), table8
(the second collection wave) and table9 (15 m scenes). The models and folds live with the
MPM tables (issue 7).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from pbbench.stats import paired_bootstrap_ci

GROUP_COLUMNS = ("material_group", "source", "scenario", "scene_seed")
"""A scene-seed group: the targets of one pile (source, scenario, scene seed) of one material."""
FIRST_TARGET_SCOOP = 5
"""Targets start at the fifth scoop: before it the first and recent three-scoop windows coincide."""


def per_material(errors: pd.DataFrame, metric: str) -> pd.Series:
    """Mean of ``metric`` per material: within scene-seed groups, then over its groups.

    errors: one row per target with GROUP_COLUMNS and the metric column.
    """
    missing = [c for c in (*GROUP_COLUMNS, metric) if c not in errors.columns]
    if missing:
        raise ValueError(f"per_material: missing columns {missing}")
    groups = errors.groupby(list(GROUP_COLUMNS), sort=True)[metric].mean()
    return groups.groupby(level="material_group").mean()


def aggregate(errors: pd.DataFrame, metric: str) -> float:
    """The reported value: per-material means (``per_material``) averaged over materials."""
    return float(per_material(errors, metric).mean())


def paired_material_ci(a: pd.DataFrame, b: pd.DataFrame, metric: str, replicates: int = 10_000,
                       seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high) of the per-material difference a - b, materials resampled in pairs.

    a, b: errors of two conditions on the same targets (table7's intervals, 10,000 replicates).
    """
    pa, pb = per_material(a, metric), per_material(b, metric)
    if not pa.index.equals(pb.index):
        raise ValueError(f"paired_material_ci: materials differ: {list(pa.index)} vs {list(pb.index)}")
    return paired_bootstrap_ci(pa.to_numpy(), pb.to_numpy(), replicates, seed=seed)


def target_mask(index: pd.DataFrame, subset: Mapping[str, object] | None = None) -> np.ndarray:
    """Bool (N,) over ``index`` rows: valid targets from the fifth scoop, optionally restricted to
    column values (e.g. {"collection": "added"} for table8, {"source": "mpm-15m"} for table9)."""
    keep = (index["scoop_index"] >= FIRST_TARGET_SCOOP) & index["valid"].astype(bool)
    for col, value in (subset or {}).items():
        keep &= index[col] == value
    return keep.to_numpy()
