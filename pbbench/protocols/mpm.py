"""Newton/MPM aggregation (paper App. C.2-C.4): errors averaged within scene-seed groups, then
over the scene groups of each material, then over materials; paired bootstrap over materials.

Inputs are per-target absolute errors with their grouping columns; outputs are plain floats,
so the same functions serve table4 (all held-out targets), table7 (per material), table8
(the second collection wave) and table9 (15 m scenes). Each fold's models are trained by
``pbbench.train.mpm.train_fold``; the folds themselves are the MPM tables' (``pbbench.tables.mpm``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd
import torch

from pbbench.features import crop_uv_m
from pbbench.protocols import predicted_batches, require_store
from pbbench.protocols.metrics import target_height_mae_m
from pbbench.stats import paired_bootstrap_ci
from pbbench.train.mpm import K
from pbdata.dataset import TransitionView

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


# ---------------------------------------------------------------- per-target errors


def in_view(batch: dict) -> dict:
    """Table 9's in-view masking: history pixels outside the current 5 x 5 m view are masked
    (invalid, deformation zeroed) before the memory writes; the events themselves, their order,
    actions and responses stay (paper App. C.6).

    A history sample [a, l] of event k lies at u_a, v_l in that event's action frame; it is
    kept when its world position falls inside the current crop (u in [-1, 4] m, |v| <= 2.5 m).
    """
    t, h = batch["transform"].float(), batch["hist_transform"].float()  # (B, 3), (B, K, 3)
    u, v = crop_uv_m(t.device)  # (A, 1), (1, L)
    ch, sh = torch.cos(h[..., 2])[..., None, None], torch.sin(h[..., 2])[..., None, None]  # (B, K, 1, 1)
    x = h[..., 0, None, None] + ch * u - sh * v  # (B, K, A, L) world x of each history sample [m]
    y = h[..., 1, None, None] + sh * u + ch * v
    dx, dy = x - t[:, 0, None, None, None], y - t[:, 1, None, None, None]
    ct, st = torch.cos(t[:, 2])[:, None, None, None], torch.sin(t[:, 2])[:, None, None, None]
    uc, vc = ct * dx + st * dy, -st * dx + ct * dy  # in the current action frame [m]
    inside = (uc >= u.min() - 1e-6) & (uc <= u.max() + 1e-6) & (vc.abs() <= v.max() + 1e-6)
    valid = batch["hist_valid"].bool() & inside
    return batch | {"hist_valid": valid,
                    "hist_deformation_m": torch.where(valid, batch["hist_deformation_m"],
                                                      torch.zeros_like(batch["hist_deformation_m"]))}


@torch.no_grad()
def target_errors(model, store, records: np.ndarray, window: str, device: str = "cpu",
                  intervene=None, index: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per-target errors with GROUP_COLUMNS: height_mm (valid-cell MAE), V_l, F_kn.

    index: ``store.index()`` when the caller has it (saves re-reading the store)."""
    require_store(store, "mpm/", "the MPM protocol", whole=False)  # a partial one scores under runs/ only
    view = TransitionView(store, records, window=window, k=K)
    rows = []
    for b, pred in predicted_batches(model, view, device, 64, intervene):
        rows.append(prediction_errors(b, pred.delta_m.cpu().numpy(), pred.outcome.cpu().numpy()))
    return with_groups(pd.concat(rows, ignore_index=True), store.index() if index is None else index)


def prediction_errors(labels: Mapping[str, np.ndarray], delta_m: np.ndarray, outcome: np.ndarray) -> pd.DataFrame:
    """Per-target errors of predicted dH ``delta_m`` (T, A, L) and ``outcome`` (T, 4) against ``labels``
    (``record``, ``target_delta_m``, ``target_valid``, ``target_outcome`` of a ``TransitionView`` batch):
    record, height_mm (valid-cell MAE), V_l, F_kn. ``target_errors`` and ``pbbench score`` both use it."""
    h = target_height_mae_m(delta_m, labels["target_delta_m"], labels["target_valid"])
    return pd.DataFrame({"record": labels["record"], "height_mm": 1000 * h,
                         "V_l": 1000 * np.abs(outcome[:, 0] - labels["target_outcome"][:, 0]),
                         "F_kn": np.abs(outcome[:, 1] - labels["target_outcome"][:, 1])})


def with_groups(errors: pd.DataFrame, index: pd.DataFrame) -> pd.DataFrame:
    """``errors`` (a ``record`` column) with each target's GROUP_COLUMNS and ``collection`` from ``index``."""
    idx = index.loc[errors["record"].to_numpy(), list(GROUP_COLUMNS) + ["collection"]].reset_index(drop=True)
    return pd.concat([errors, idx], axis=1)
