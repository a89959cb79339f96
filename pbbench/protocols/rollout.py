"""Five-step observation-free rollout J_1:h on fresh episodes (paper Sec. 5.4, App. C.5).

Every model starts from the same measured first observation with an empty history; step 1
uses the local prior (the provenance switch), later steps read the model's own imagined
world height, masks and outcomes. Errors are against the measured transitions.
"""

from __future__ import annotations

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.models.base import obs_from_batch, rollout
from pbbench.protocols import metrics, require_store
from pbdata.dataset import TransitionView
from pbdata.store import Store


def episode_steps(store: Store, steps: int = 5) -> list[np.ndarray]:
    """Record numbers per step: a list of ``steps`` arrays (E,) over episodes with enough scoops."""
    require_store(store, "minislope/rollout", "the rollout protocol")
    idx = store.index()
    sizes = idx.groupby("episode_id").size()
    eps = sizes.index[sizes >= steps].to_numpy()
    first = idx.reset_index().groupby("episode_id")["record"].min().loc[eps].to_numpy()
    return [first + s for s in range(steps)]


@torch.no_grad()
def joint_rollout(model, store: Store, steps: int = 5, device: str = "cpu", corrupt=None) -> dict:
    """Per-step J_t and J_1:h for h = 1..steps, and per-step height MAE [mm].

    ``corrupt`` edits every imagined event before it is written (``pbbench.protocols.
    interventions``: shifted evidence, wrong responses, height-only feedback)."""
    model.eval()
    rows = episode_steps(store, steps)
    view = TransitionView(store, np.concatenate(rows), window="none")
    pos = {int(r): i for i, r in enumerate(view.records)}
    batches = [to_torch(view.batch(np.array([pos[int(r)] for r in rs])), device) for rs in rows]
    obs = obs_from_batch(batches[0])
    belief = model.init_belief(len(rows[0]), device)
    preds, _ = rollout(model, belief, obs, [b["action"] for b in batches], [b["transform"].float() for b in batches],
                       local_first=True, corrupt=corrupt)
    per_step = []
    for pred, b in zip(preds, batches):
        e_h = metrics.height_mae_m(pred.delta_m.cpu().numpy(), b["target_delta_m"].cpu().numpy(),
                                   b["target_valid"].cpu().numpy())
        e_r = metrics.outcome_mae(pred.outcome.cpu().numpy(), b["target_outcome"].cpu().numpy(),
                                  b["target_outcome_measured"].cpu().numpy())
        per_step.append({"J": metrics.joint_error(e_h, e_r), "height_mm": 1000 * e_h})
    J = [s["J"] for s in per_step]
    return {"J_step": J, "J_1:h": [float(np.mean(J[:h])) for h in range(1, steps + 1)],
            "height_mm_step": [s["height_mm"] for s in per_step], "episodes": len(rows[0])}
