"""Five-step observation-free rollout J_1:h after measured evidence (paper Sec. 5.4, App. C.5).

Each rollout episode opens with ``measured`` scoops whose observations and outcomes every model
reads into its belief (the evidence a belief has to carry); the rollout then starts from the
next measured observation. Step 1 reads that observation and the measured belief (with no
measured scoops, as on stores made before the panel had them, step 1 uses the local prior: the
provenance switch); later steps read the model's own imagined world height, masks and outcomes.
Errors are against the measured transitions.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.models import Prediction, obs_from_batch, rollout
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
def predict(model, step1: Mapping[str, torch.Tensor], evidence: Mapping[str, torch.Tensor] | None,
            actions: Sequence[torch.Tensor], transforms: Sequence[torch.Tensor], corrupt=None) -> list[Prediction]:
    """The S predictions of one batch of rollouts: the measured ``evidence`` (its ``hist_*``, (E, K, ...))
    written first, step 1 read from ``step1`` (``height_m``, ``valid`` (E, A, L), ``transform`` (E, 3)),
    then S - 1 imagined steps; ``actions`` S tensors (E, 8), ``transforms`` S tensors (E, 3).

    Without evidence (None) the belief starts empty and step 1 uses the local prior (the provenance
    switch). ``joint_rollout`` and ``pbbench score``'s exported rollouts both predict through here."""
    model.eval()
    obs = obs_from_batch(step1)
    if evidence is not None:
        belief = model.belief_from_batch(evidence, track_height=True)
    else:
        belief = model.init_belief(step1["height_m"].shape[0], step1["height_m"].device)
    preds, _ = rollout(model, belief, obs, list(actions), [t.float() for t in transforms],
                       local_first=evidence is None, corrupt=corrupt)
    return preds


def step_scores(delta_m: Sequence[np.ndarray], outcome: Sequence[np.ndarray], target_delta_m: Sequence[np.ndarray],
                target_valid: Sequence[np.ndarray], target_outcome: Sequence[np.ndarray],
                target_measured: Sequence[np.ndarray]) -> dict:
    """Per-step J_t and height MAE [mm], and J_1:h (the mean of the first h steps) for h = 1..S, from
    S per-step arrays each: predicted and measured dH (E, A, L), its valid mask, outcomes (E, 4) and
    their measured mask."""
    J, height_mm = [], []
    for d, o, td, tv, to, tm in zip(delta_m, outcome, target_delta_m, target_valid, target_outcome, target_measured):
        e_h, e_r = metrics.height_mae_m(d, td, tv), metrics.outcome_mae(o, to, tm)
        J.append(metrics.joint_error(e_h, e_r))
        height_mm.append(1000 * e_h)
    return {"J_step": J, "J_1:h": [float(np.mean(J[:h])) for h in range(1, len(J) + 1)], "height_mm_step": height_mm}


@torch.no_grad()
def joint_rollout(model, store: Store, steps: int = 5, device: str = "cpu", corrupt=None) -> dict:
    """Per-step J_t and J_1:h for h = 1..steps, and per-step height MAE [mm].

    ``corrupt`` edits every imagined event before it is written (``pbbench.protocols.
    interventions``: shifted evidence, wrong responses, height-only feedback)."""
    measured = measured_scoops(store)
    rows = episode_steps(store, steps, measured)
    view = TransitionView(store, np.concatenate(rows), window="none")
    pos = {int(r): i for i, r in enumerate(view.records)}
    batches = [to_torch(view.batch(np.array([pos[int(r)] for r in rs])), device) for rs in rows]
    evidence = None
    if measured:
        # the measured evidence: step 1's own causal window holds exactly the episode's earlier scoops
        first = TransitionView(store, rows[0], window="all", k=measured)
        evidence = to_torch(first.batch(np.arange(len(rows[0]))), device)
    preds = predict(model, batches[0], evidence, [b["action"] for b in batches], [b["transform"] for b in batches],
                    corrupt)
    out = step_scores(*([p.delta_m.cpu().numpy() for p in preds], [p.outcome.cpu().numpy() for p in preds]),
                      *([b[k].cpu().numpy() for b in batches] for k in ("target_delta_m", "target_valid",
                                                                         "target_outcome", "target_outcome_measured")))
    return out | {"episodes": len(rows[0]), "measured": measured}
