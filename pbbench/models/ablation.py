"""Super-network of the cumulative information ablation (paper Table 6, App. "priors").

Every arm is the same network with the same maximum input capacity; an arm enables a
cumulative subset of the inputs and the disabled ones are zeroed (a fixed mask buffer), so
arms differ in information only, never in parameters or training budget.

Inputs (``inputs(batch)``), shape letters as in ``pbbench.features``::

    maps (B, A, L, 12): 0 height / 3 m, 1 validity          (Height)
                        2-3 gradient d h/du, d h/dv         (+ gradient)
                        4 sweep weight, 5 progress          (+ action envelope)
                        6 depth-weighted sweep              (+ sweep volume)
                        7 fill, 8 inflow                    (+ mass/flow prior)
                        9-11 deformation evidence / 0.08 m  (+ completed history)
    vector (B, 18):     0-5 action features                 (every arm)
                        6-17 response FIFO / c              (+ completed history)

Network: CNN 12 -> 24 -> 24 -> 24 (SiLU) plus MLP 18 -> 24 -> 24 broadcast over the crop,
a 3x3 conv head for dH (0.08 m units) and a pooled head for the outcomes, as the local prior.
The history reads are PileBelief's parameter-free sparse reader (TopK = 12 tiles of the three
latest registered events) and response FIFO, so the completed-history arm sees exactly the
evidence PileBelief sees.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from pbbench.errors import ConfigError
from pbbench.features import (
    DELTA_SCALE_M,
    action_features,
    crop_channels,
    prior_channels,
)
from pbbench.models.layers import conv_nhwc
from pbbench.models.local import PriorNet, pool_features
from pbbench.models.types import obs_from_batch

ARMS = ("height", "gradient", "envelope", "sweep_volume", "mass_flow", "history")
ARM_LABELS = {"height": "Height", "gradient": "+ gradient", "envelope": "+ action envelope",
              "sweep_volume": "+ sweep volume", "mass_flow": "+ mass/flow prior",
              "history": "+ completed history"}
MAP_CHANNELS = 12
VECTOR_FEATURES = 18
_ARM_MAPS = {"height": (0, 1), "gradient": (2, 3), "envelope": (4, 5), "sweep_volume": (6,), "mass_flow": (7, 8),
             "history": (9, 10, 11)}
_ARM_VECTOR = {"history": tuple(range(6, 18))}


def arm_masks(arm: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(12,) map and (18,) vector input masks of ``arm``: its inputs and every earlier arm's."""
    if arm not in ARMS:
        raise ConfigError(f"arm must be one of {ARMS}, got {arm!r}")
    upto = ARMS[: ARMS.index(arm) + 1]
    maps, vec = torch.zeros(MAP_CHANNELS), torch.zeros(VECTOR_FEATURES)
    vec[:6] = 1.0  # the planned action reaches every arm
    for a in upto:
        maps[list(_ARM_MAPS[a])] = 1.0
        vec[list(_ARM_VECTOR.get(a, ()))] = 1.0
    return maps, vec


@torch.no_grad()
def inputs(batch: Mapping[str, torch.Tensor], reader) -> tuple[torch.Tensor, torch.Tensor]:
    """Full input stack of a torch batch: maps (B, A, L, 12) and vector (B, 18).

    reader: a PileBelief (its reads have no parameters) in sparse read mode.
    """
    obs = obs_from_batch(batch)
    action = batch["action"].float()
    crop = crop_channels(obs.height_m, obs.valid, action)  # (B, 5, A, L): h, valid, sweep, depth-sweep, progress
    prior = prior_channels(obs.height_m, obs.valid, action)  # (B, 4, A, L): grad u, grad v, fill, inflow
    reads = reader.static_reads(obs, reader.belief_from_batch(batch))
    maps = torch.cat([crop[:, :2], prior[:, :2], crop[:, 2:3], crop[:, 4:5], crop[:, 3:4], prior[:, 2:],
                      reads["evidence"]], 1)  # order of the module docstring
    vec = torch.cat([action_features(action), reads["responses"]], 1)
    return maps.permute(0, 2, 3, 1).contiguous(), vec


class InfoAblationNet(PriorNet):
    """``forward(maps, vector) -> (delta_m (B, A, L), outcome_norm (B, 4))`` with arm masking."""

    def __init__(self, arm: str, width: int = 24):
        super().__init__()
        self.arm = arm
        maps, vec = arm_masks(arm)
        self.register_buffer("map_mask", maps)
        self.register_buffer("vector_mask", vec)
        self._build(MAP_CHANNELS, VECTOR_FEATURES, width, "vector_mlp")

    def forward(self, maps: torch.Tensor, vector: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = maps * self.map_mask  # disabled channels zeroed
        emb = self.vector_mlp(vector * self.vector_mask)  # (B, 24)
        f = nn.functional.silu(conv_nhwc(self.cnn, x) + emb[:, None, None])  # (B, A, L, 24)
        delta = DELTA_SCALE_M * conv_nhwc(self.delta_head, f)[..., 0]
        pooled = pool_features(f, x[..., 4:5])  # masked sweep weight: arms without the envelope pool the mean only
        return delta, self.outcome_head(pooled)
