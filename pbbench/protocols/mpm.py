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
import torch

from pbbench.protocols import require_store
from pbbench.protocols.metrics import target_height_mae_m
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


# ---------------------------------------------------------------- models, folds and per-target errors

MPM_TRAIN = {
    # App. C.2: 80 epochs, batch 16, AdamW 2e-4, weight decay 1e-5, clip 5, final epoch; MAE
    # scales 0.1 m, 0.2 m3, 20 kN (L1: smooth-L1 with a tiny beta); no matched groups in MPM
    "models": ("local", "pilebelief"), "local_epochs": 80, "residual_epochs": 80, "rollout_epochs": 0,
    "local_lr": 2e-4, "residual_lr": 2e-4, "batch_size": 16, "weight_decay": 1e-5, "grad_clip": 5.0,
    "outcome_norm": "fixed", "outcome_scales": (0.2, 20.0, 0.2, 0.2), "height_loss_scale_m": 0.1,
    "smooth_l1_beta": 1e-3, "matched_weight": 0.0,
}
MPM_MODEL = {
    # the recursive state: 32 channels on the 1 m tile grid (30 x 30 here; the paper's MPM grid is
    # 32 x 32), one raw event; output bounds 0.18 / 0.12 m
    "recursive": True, "raw_events": 1, "state_channels": 32,
    "residual": {"spatial_bound_m": 0.18, "response_bound_m": 0.12},
}
CONDITIONS = {"Local": "none", "Fixed first three": "first", "Recent three": "recent"}
"""Table rows -> history window (k = 3); Local is the prior with empty memory."""
K = 3


def in_view(batch: dict) -> dict:
    """Table 9's in-view masking: history pixels outside the current 5 x 5 m view are masked
    (invalid, deformation zeroed) before the memory writes; the events themselves, their order,
    actions and responses stay (paper App. C.6).

    A history sample [a, l] of event k lies at u_a, v_l in that event's action frame; it is
    kept when its world position falls inside the current crop (u in [-1, 4] m, |v| <= 2.5 m).
    """
    from pbbench.features import crop_uv_m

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


def train_fold(store, train_records: np.ndarray, seed: int, device: str = "cpu", epoch_scale: float = 1.0,
               out_dir=None) -> dict:
    """Local, Fixed first three and Recent three for one fold: one local prior, then the recursive
    PileBelief trained twice around it from the same initialisation and batch order, once per window.
    Checkpoints go to ``out_dir/<condition>/seed<s>/model.pt`` when given."""
    from pathlib import Path

    from pbbench.train import TensorData, TrainConfig, configure_torch, save_checkpoint, train_history, train_local
    from pbdata.dataset import TransitionView

    require_store(store, "mpm/", "the MPM protocol", whole=False)  # a partial one scores under runs/ only
    cfg = TrainConfig(seed=seed, device=device, epoch_scale=epoch_scale, model_configs={"pilebelief": MPM_MODEL},
                      **MPM_TRAIN)
    configure_torch(cfg)
    views = {w: TransitionView(store, train_records, window=w, k=K) for w in ("first", "recent")}
    data = {w: TensorData.from_view(v, device) for w, v in views.items()}
    local, _ = train_local(data["recent"], cfg)  # current inputs only: the window does not matter
    models = {"Local": local}
    for label, w in CONDITIONS.items():
        if w != "none":
            models[label], _ = train_history("pilebelief", local.prior, data[w], cfg)
    if out_dir is not None:
        for label, m in models.items():
            save_checkpoint(Path(out_dir) / label.replace(" ", "_") / f"seed{seed}" / "model.pt", m, cfg,
                            {"train_records": len(train_records)})
    return models


@torch.no_grad()
def target_errors(model, store, records: np.ndarray, window: str, device: str = "cpu",
                  intervene=None, index: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per-target errors with GROUP_COLUMNS: height_mm (valid-cell MAE), V_l, F_kn.

    index: ``store.index()`` when the caller has it (saves re-reading the store)."""
    from pbbench.data import to_torch
    from pbdata.dataset import TransitionView

    require_store(store, "mpm/", "the MPM protocol", whole=False)  # a partial one scores under runs/ only
    model.eval()
    view = TransitionView(store, records, window=window, k=K)
    rows = []
    for b in view.batches(64):
        batch = to_torch(b, device)
        if intervene is not None:
            batch = intervene(dict(batch))
        pred = model.predict_batch(batch)
        d, o = pred.delta_m.cpu().numpy(), pred.outcome.cpu().numpy()
        h = target_height_mae_m(d, b["target_delta_m"], b["target_valid"])
        rows.append(pd.DataFrame({"record": b["record"], "height_mm": 1000 * h,
                                  "V_l": 1000 * np.abs(o[:, 0] - b["target_outcome"][:, 0]),
                                  "F_kn": np.abs(o[:, 1] - b["target_outcome"][:, 1])}))
    out = pd.concat(rows, ignore_index=True)
    index = store.index() if index is None else index
    idx = index.loc[out["record"].to_numpy(), list(GROUP_COLUMNS) + ["collection"]].reset_index(drop=True)
    return pd.concat([out, idx], axis=1)
