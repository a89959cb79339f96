"""Persistence controls (paper Sec. 5.4, Fig. 3, App. C.4).

- memory structure: current-only (Local), a global recurrent summary and the spatial ConvGRU
  state, one super-network (PileBelief's recursive variant with ``memory`` "global" or
  "spatial", one raw event), trained alike; height MAE on held-out sequential targets;
- recursive vs replay: carrying the recursive state reproduces the prediction of replaying
  every prefix, and counts its recurrent updates (12 vs 66 over 12 steps);
- latest-event-only cache: the same recursive network at the ten-interaction endpoint with
  its full history vs only the latest event.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from pbbench.models import Obs, events_from_batch


@torch.no_grad()
def replay_equivalence(model, batch: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """Predict each history event of ``batch`` (B rows, K events) from its predecessors twice:
    carrying the belief forward, and replaying the whole prefix from an empty belief.

    Returns transitions (B*K), the largest |difference| of dH [m] and outcomes, and the
    recurrent updates each way (K and K(K-1)/2 for K steps).
    """
    model.eval()
    events = events_from_batch(batch)
    B = batch["hist_mask"].shape[0]
    model.recurrent_updates = 0
    belief, carried = model.init_belief(B, track_height=False), []
    for ev in events:
        carried.append(model.predict(Obs(ev.height_m, ev.valid, ev.transform), ev.action, belief))
        belief = model.write(belief, ev)
    recursive_updates = model.recurrent_updates
    model.recurrent_updates = 0
    replayed = []
    for t, ev in enumerate(events):
        prefix = model.init_belief(B, track_height=False)
        for past in events[:t]:
            prefix = model.write(prefix, past)
        replayed.append(model.predict(Obs(ev.height_m, ev.valid, ev.transform), ev.action, prefix))
    replay_updates = model.recurrent_updates
    diff_h = max(float((a.delta_m - b.delta_m).abs().max()) for a, b in zip(carried, replayed))
    diff_r = max(float((a.outcome - b.outcome).abs().max()) for a, b in zip(carried, replayed))
    return {"transitions": float(B * len(events)), "max_abs_diff_delta_m": diff_h, "max_abs_diff_outcome": diff_r,
            "recursive_updates": float(recursive_updates), "replay_updates": float(replay_updates)}
