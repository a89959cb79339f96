"""Five-step observation-free rollout J_1:h after measured evidence (paper Sec. 5.4, App. C.5).

Each rollout episode opens with ``measured`` scoops whose observations and outcomes every model
reads into its belief (the evidence a belief has to carry); the rollout then starts from the
next measured observation. Step 1 reads that observation and the measured belief (with no
measured scoops, as on stores made before the panel had them, step 1 uses the local prior: the
provenance switch); later steps read the model's own imagined world height, masks and outcomes.
Errors are against the measured transitions.
"""

from __future__ import annotations

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.models import obs_from_batch, rollout
from pbbench.protocols import metrics, require_store
from pbdata.dataset import TransitionView
from pbdata.store import Store


def measured_scoops(store: Store) -> int:
    """Measured evidence scoops before each rollout of this store (its plan records them; 0 if it does not)."""
    return int(store.meta.get("config", {}).get("rollout_measured", 0))


def episode_steps(store: Store, steps: int = 5, measured: int | None = None) -> list[np.ndarray]:
    """Record numbers per rollout step: a list of ``steps`` arrays (E,) over episodes with enough scoops;
    step 1 is the record after the ``measured`` evidence scoops."""
    require_store(store, "minislope/rollout", "the rollout protocol")
    measured = measured_scoops(store) if measured is None else measured
    idx = store.index()
    sizes = idx.groupby("episode_id").size()
    eps = sizes.index[sizes >= measured + steps].to_numpy()
    first = idx.reset_index().groupby("episode_id")["record"].min().loc[eps].to_numpy()
    return [first + measured + s for s in range(steps)]


@torch.no_grad()
def joint_rollout(model, store: Store, steps: int = 5, device: str = "cpu", corrupt=None) -> dict:
    """Per-step J_t and J_1:h for h = 1..steps, and per-step height MAE [mm].

    ``corrupt`` edits every imagined event before it is written (``pbbench.protocols.
    interventions``: shifted evidence, wrong responses, height-only feedback)."""
    model.eval()
    measured = measured_scoops(store)
    rows = episode_steps(store, steps, measured)
    view = TransitionView(store, np.concatenate(rows), window="none")
    pos = {int(r): i for i, r in enumerate(view.records)}
    batches = [to_torch(view.batch(np.array([pos[int(r)] for r in rs])), device) for rs in rows]
    obs = obs_from_batch(batches[0])
    if measured:
        # the measured evidence: step 1's own causal window holds exactly the episode's earlier scoops
        first = TransitionView(store, rows[0], window="all", k=measured)
        belief = model.belief_from_batch(to_torch(first.batch(np.arange(len(rows[0]))), device), track_height=True)
    else:
        belief = model.init_belief(len(rows[0]), device)
    preds, _ = rollout(model, belief, obs, [b["action"] for b in batches], [b["transform"].float() for b in batches],
                       local_first=not measured, corrupt=corrupt)
    per_step = []
    for pred, b in zip(preds, batches):
        e_h = metrics.height_mae_m(pred.delta_m.cpu().numpy(), b["target_delta_m"].cpu().numpy(),
                                   b["target_valid"].cpu().numpy())
        e_r = metrics.outcome_mae(pred.outcome.cpu().numpy(), b["target_outcome"].cpu().numpy(),
                                  b["target_outcome_measured"].cpu().numpy())
        per_step.append({"J": metrics.joint_error(e_h, e_r), "height_mm": 1000 * e_h})
    J = [s["J"] for s in per_step]
    return {"J_step": J, "J_1:h": [float(np.mean(J[:h])) for h in range(1, steps + 1)],
            "height_mm_step": [s["height_mm"] for s in per_step], "episodes": len(rows[0]), "measured": measured}
