"""One-step joint error J (paper Eq. 5) and per-output MAEs on held-out targets; on matched
panels also the within-group split of the error (R^2 within groups, J_within)."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.protocols import metrics, predicted_batches
from pbdata.dataset import TransitionView

Batch = Mapping[str, torch.Tensor]


@torch.no_grad()
def predictions(model, view: TransitionView, device: str = "cpu", batch_size: int = 128,
                intervene: Callable[[dict], dict] | None = None) -> dict[str, np.ndarray]:
    """Predicted and measured dH (T, A, L) and outcomes (T, 4) over the view's targets, with their
    matched-group ids ``group`` (T,) (-1 off matched panels).

    ``intervene`` edits a torch batch before prediction (evidence interventions, Table 2);
    targets are never edited.
    """
    out: dict[str, list] = {k: [] for k in ("delta", "outcome", "target_delta", "target_valid", "target_outcome",
                                            "target_measured", "group")}
    for b, pred in predicted_batches(model, view, device, batch_size, intervene):
        out["delta"].append(pred.delta_m.cpu().numpy())
        out["outcome"].append(pred.outcome.cpu().numpy())
        out["target_delta"].append(b["target_delta_m"])
        out["target_valid"].append(b["target_valid"])
        out["target_outcome"].append(b["target_outcome"])
        out["target_measured"].append(b["target_outcome_measured"])
        out["group"].append(b["matched_group"])
    return {k: np.concatenate(v) for k, v in out.items()}


def scores(p: Mapping[str, np.ndarray]) -> dict[str, float]:
    """height_mm, V/F/q/R MAEs and J from ``predictions`` output."""
    e_h = metrics.height_mae_m(p["delta"], p["target_delta"], p["target_valid"])
    e_r = metrics.outcome_mae(p["outcome"], p["target_outcome"], p["target_measured"])
    return {"height_mm": 1000 * e_h, "V_m3": float(e_r[0]), "F_kn": float(e_r[1]), "q_m3": float(e_r[2]),
            "R_m3": float(e_r[3]), "J": metrics.joint_error(e_h, e_r)}


WITHIN_GROUP_METRICS = ("R2_within_V", "R2_within_F", "R2_within_dH", "J_within")
WITHIN_GROUP_NOTE = (
    "R2_within_V / _F / _dH: within-group R^2 of bucket volume, peak force and terrain change, "
    "1 - SSE/SS after centring predictions and targets each on their matched-group mean (dH over cells "
    "valid in every member): the share of the within-group variation the model's use of history "
    "captures (0 for a perfect current-only model, negative when it adds error). J_within: J of the "
    "predictions moved onto each group's true mean (prediction - its group mean + target group mean), "
    "the between-group error removed: the part of J only belief can lower.")
"""Leaderboard note explaining ``WITHIN_GROUP_METRICS``."""


def within_group_scores(p: Mapping[str, np.ndarray]) -> dict[str, float]:
    """``WITHIN_GROUP_METRICS`` from ``predictions`` output of a matched panel's targets."""
    g = p["group"]
    r2 = {name: metrics.within_group_r2(p["outcome"][:, j], p["target_outcome"][:, j], g, p["target_measured"][:, j])
          for j, name in ((0, "R2_within_V"), (1, "R2_within_F"))}
    r2["R2_within_dH"] = metrics.within_group_r2(p["delta"], p["target_delta"], g, p["target_valid"])
    return r2 | {"J_within": metrics.within_group_joint_error(p["delta"], p["target_delta"], p["target_valid"],
                                                              p["outcome"], p["target_outcome"],
                                                              p["target_measured"], g)}


def evaluate(model, view: TransitionView, device: str = "cpu", intervene=None,
             within_group: bool = False) -> dict[str, float]:
    """Scores of ``model`` on ``view`` (optionally under an evidence intervention); with
    ``within_group`` (matched panels) also ``within_group_scores``."""
    p = predictions(model, view, device, intervene=intervene)
    return scores(p) | (within_group_scores(p) if within_group else {})


@torch.no_grad()
def tiles_touched(model, view: TransitionView, device: str = "cpu", batch_size: int = 128) -> dict[str, float]:
    """Mean historical tiles per target that the sparse read keeps and the dense read covers
    (active tiles: at least one supported cell in a stored event)."""
    sparse = dense = n = 0.0
    for b in view.batches(batch_size):
        batch = to_torch(b, device)
        belief = model.belief_from_batch(batch)
        active = belief.memory["tile_count"].sum(1).flatten(1) > 0  # (B, T*T)
        kept = model.read_tiles(belief)
        sparse += float(kept.sum()) if kept is not None else float(active.sum())
        dense += float(active.sum())
        n += active.shape[0]
    return {"sparse": sparse / n, "dense": dense / n}
