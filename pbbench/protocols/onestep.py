"""One-step joint error J (paper Eq. 5) and per-output MAEs on held-out targets."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.protocols import metrics
from pbdata.dataset import TransitionView

Batch = Mapping[str, torch.Tensor]


@torch.no_grad()
def predictions(model, view: TransitionView, device: str = "cpu", batch_size: int = 128,
                intervene: Callable[[dict], dict] | None = None) -> dict[str, np.ndarray]:
    """Predicted and measured dH (T, A, L) and outcomes (T, 4) over the view's targets.

    ``intervene`` edits a torch batch before prediction (evidence interventions, Table 2);
    targets are never edited.
    """
    model.eval()
    out: dict[str, list] = {k: [] for k in ("delta", "outcome", "target_delta", "target_valid", "target_outcome",
                                            "target_measured")}
    for b in view.batches(batch_size):
        batch = to_torch(b, device)
        if intervene is not None:
            batch = intervene(dict(batch))
        pred = model.predict_batch(batch)
        out["delta"].append(pred.delta_m.cpu().numpy())
        out["outcome"].append(pred.outcome.cpu().numpy())
        out["target_delta"].append(b["target_delta_m"])
        out["target_valid"].append(b["target_valid"])
        out["target_outcome"].append(b["target_outcome"])
        out["target_measured"].append(b["target_outcome_measured"])
    return {k: np.concatenate(v) for k, v in out.items()}


def scores(p: Mapping[str, np.ndarray]) -> dict[str, float]:
    """height_mm, V/F/q/R MAEs and J from ``predictions`` output."""
    e_h = metrics.height_mae_m(p["delta"], p["target_delta"], p["target_valid"])
    e_r = metrics.outcome_mae(p["outcome"], p["target_outcome"], p["target_measured"])
    return {"height_mm": 1000 * e_h, "V_m3": float(e_r[0]), "F_kn": float(e_r[1]), "q_m3": float(e_r[2]),
            "R_m3": float(e_r[3]), "J": metrics.joint_error(e_h, e_r)}


def evaluate(model, view: TransitionView, device: str = "cpu", intervene=None) -> dict[str, float]:
    """Scores of ``model`` on ``view`` (optionally under an evidence intervention)."""
    return scores(predictions(model, view, device, intervene=intervene))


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
