"""Gated residual correction heads shared by the three history models (paper Eq. 3, App. A.3).

History models correct the frozen local prior with two gated, bounded residual branches:
``y = y_L + g_S * d_S + g_R * d_R``, gates ``0.35 * sigmoid(W z + b)`` with zero-initialised
W and b = -2.5, terrain residuals ``0.07 tanh`` (spatial) and ``0.05 tanh`` m (response),
outcome residuals ``tanh`` in normalised units. Shape letters: B batch, A = 33 and L = 25
crop samples.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
from torch import nn

from pbbench.errors import ConfigError
from pbbench.models.local import LocalOutput, pool_features
from pbbench.models.types import ModelConfig


@dataclasses.dataclass(frozen=True)
class ResidualConfig(ModelConfig):
    """Gated residual correction shared by all history models (App. A.3)."""

    width: int = 16
    """Channels of each branch's fused map h = SiLU(W z + U f) (the paper gives no width)."""
    gate_max: float = 0.35
    """Gate ceiling: g = gate_max * sigmoid(W z + b)."""
    gate_bias: float = -2.5
    """Initial gate bias b (weights W start at zero)."""
    spatial_bound_m: float = 0.07
    """Spatial-branch terrain residual bound: 0.07 tanh(.) [m]."""
    response_bound_m: float = 0.05
    """Response-branch terrain residual bound: 0.05 tanh(.) [m]."""
    outcome_bound: float = 1.0
    """Outcome residual bound of each branch, in normalised outcome units."""

    def __post_init__(self) -> None:
        if not 1 <= self.width <= 512:
            raise ConfigError(f"width must be in [1, 512], got {self.width}")
        for name in ("gate_max", "spatial_bound_m", "response_bound_m", "outcome_bound"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")


class ResidualOutput(NamedTuple):
    delta_m: torch.Tensor
    """(B, A, L) summed gated terrain residuals g_S d_S + g_R d_R [m]."""
    outcome_norm: torch.Tensor
    """(B, 4) summed gated outcome residuals, normalised units."""
    features: torch.Tensor
    """(B, 2 width + 4) decision features: crop means of both branches' fused maps, outcome residual."""


class ResidualHeads(nn.Module):
    """The spatial and response correction branches (Eq. 3, App. A.3), computed side by side.

    Spatial branch: evidence map z_S (B, A, L, Cs); response branch: vector z_R (B, Cr)
    broadcast over the crop. Each is fused with the frozen prior's crop features f
    (B, A, L, 24): ``h_X = SiLU(W_X z_X + U_X f)``; the heads give

        d_X = bound_X tanh(w_X . h_X),   g_X = 0.35 sigmoid(v_X . h_X + b)   per cell
        r_X = tanh(P_X pool(h_X)),       k_X = 0.35 sigmoid(Q_X pool(h_X) + b)  per outcome

    with v, Q zero-initialised and b = -2.5. Both branches live in one 2 x width map and
    block-diagonal head weights keep them separate (fewer, larger ops on CPU); maps are
    channels last and every 1x1 layer is an ``nn.Linear`` on the last axis.
    """

    def __init__(self, spatial_channels: int, response_channels: int, crop_channels: int, config: ResidualConfig):
        super().__init__()
        c = self.width = config.width
        self.gate_max, self.outcome_bound = config.gate_max, config.outcome_bound
        self.spatial_in = nn.Linear(spatial_channels, c)
        self.response_in = nn.Linear(response_channels, c)
        self.crop_in = nn.Linear(crop_channels, 2 * c, bias=False)
        self.delta = nn.Linear(2 * c, 4)  # [d_S, g_S, d_R, g_R]
        self.outcome = nn.Linear(4 * c, 16)  # [r_S (4), k_S (4), r_R (4), k_R (4)] from [mean_S, mean_R, sweep_S, sweep_R]
        self.register_buffer("bounds_m", torch.tensor([config.spatial_bound_m, config.response_bound_m]))
        dmask = torch.zeros(4, 2 * c)
        dmask[:2, :c], dmask[2:, c:] = 1, 1
        omask = torch.zeros(16, 4 * c)
        omask[:8, :c], omask[:8, 2 * c : 3 * c], omask[8:, c : 2 * c], omask[8:, 3 * c :] = 1, 1, 1, 1
        self.register_buffer("delta_mask", dmask)
        self.register_buffer("outcome_mask", omask)
        with torch.no_grad():  # gates: zero weights, bias -2.5 (App. A.3)
            for rows, layer in (([1, 3], self.delta), ([4, 5, 6, 7, 12, 13, 14, 15], self.outcome)):
                layer.weight[rows] = 0
                layer.bias[rows] = config.gate_bias

    def forward(self, z_map: torch.Tensor, z_vec: torch.Tensor, local: LocalOutput) -> ResidualOutput:
        c = self.width
        z = torch.cat([self.spatial_in(z_map), self.response_in(z_vec)[:, None, None].expand(*z_map.shape[:3], c)], -1)
        h = nn.functional.silu(z + self.crop_in(local.features))  # (B, A, L, 2c) = [h_S | h_R]
        d = nn.functional.linear(h, self.delta.weight * self.delta_mask, self.delta.bias)  # (B, A, L, 4)
        g = self.gate_max * torch.sigmoid(d[..., 1::2])  # (B, A, L, 2)
        delta = (g * self.bounds_m * torch.tanh(d[..., 0::2])).sum(-1)  # (B, A, L)
        p = pool_features(h, local.sweep)  # (B, 4c)
        o = nn.functional.linear(p, self.outcome.weight * self.outcome_mask, self.outcome.bias).view(-1, 2, 2, 4)
        r = (self.gate_max * torch.sigmoid(o[:, :, 1]) * self.outcome_bound * torch.tanh(o[:, :, 0])).sum(1)  # (B, 4)
        return ResidualOutput(delta, r, torch.cat([p[:, : 2 * c], r], 1))
