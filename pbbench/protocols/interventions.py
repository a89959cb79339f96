"""Fixed-network evidence interventions (paper Table 2, App. C.3).

Each intervention edits only the history evidence of a torch batch (never the current crop,
the action or the targets) and leaves the trained weights untouched. Disabled evidence is
zeroed, as in the paper.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

SHIFT_M = 2.0  # shifted spatial evidence: events registered 2 m off along world x
MISALIGN_RAD = math.pi / 2  # misaligned action: evidence read in a frame turned by 90 degrees


def empty(b: dict) -> dict:
    """No history at all (Local / empty)."""
    return b | {"hist_mask": torch.zeros_like(b["hist_mask"])}


def response_only(b: dict) -> dict:
    """Response FIFO kept, spatial evidence zeroed."""
    return b | {"hist_deformation_m": torch.zeros_like(b["hist_deformation_m"])}


def spatial_only(b: dict) -> dict:
    """Spatial evidence kept, responses zeroed and marked unmeasured."""
    return b | {"hist_outcome": torch.zeros_like(b["hist_outcome"]),
                "hist_outcome_measured": torch.zeros_like(b["hist_outcome_measured"])}


def shifted_spatial(b: dict) -> dict:
    """Every historical event registered SHIFT_M metres off in world x."""
    t = b["hist_transform"].clone()
    t[..., 0] += SHIFT_M
    return b | {"hist_transform": t}


def misaligned_action(b: dict) -> dict:
    """Evidence read in a frame turned by MISALIGN_RAD (the local prior's inputs are unchanged)."""
    t = b["transform"].clone()
    t[:, 2] += MISALIGN_RAD
    return b | {"transform": t}


def wrong_response(b: dict) -> dict:
    """Responses taken from another target's history (the batch rolled by one matched group)."""
    shift = int((b["matched_group"] == b["matched_group"][0]).sum()) if "matched_group" in b else 1
    return b | {"hist_outcome": torch.roll(b["hist_outcome"], shift, 0),
                "hist_outcome_measured": torch.roll(b["hist_outcome_measured"], shift, 0)}


Intervention = Callable[[dict], dict]


# ---- rollout interventions (Fig. 4a): edits of each imagined event before it is written


def shifted_event(e):
    """The imagined event registered SHIFT_M metres off in world x."""
    t = e.transform.clone()
    t[:, 0] += SHIFT_M
    return e._replace(transform=t)


def wrong_response_event(e):
    """The imagined event carries another episode's predicted responses (batch rolled by one)."""
    return e._replace(outcome=torch.roll(e.outcome, 1, 0), outcome_measured=torch.roll(e.outcome_measured, 1, 0))


def height_only_event(e):
    """Height-only feedback: the imagined deformation is written, its outcomes are not."""
    return e._replace(outcome=torch.zeros_like(e.outcome), outcome_measured=torch.zeros_like(e.outcome_measured))
