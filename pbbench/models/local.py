"""Observation-conditioned local prior (paper Sec. 4.1, App. A.1), which every world model wraps.

``LocalPrior`` maps the current crop and planned action to terrain change and outcomes:

    x = crop_channels(height, valid, action)            (B, 5, A, L)
    f = SiLU(CNN_5-24-24-24(x) + MLP_6-24-24(a))         (B, A, L, 24)  action broadcast
    dH = 0.08 m * Conv3x3_24-1(f)                        (B, A, L)
    r_norm = MLP(pool(f))                                (B, 4)         pooled head
    r = outcome_mean + outcome_scale * r_norm            (B, 4)

``pool`` concatenates the crop mean and the sweep-weighted mean of ``f`` (B, 48). Outcome
normalisation (buffers ``outcome_mean``, ``outcome_scale``) defaults to the joint-score
scales c and is set from training-split statistics by ``pbbench.train``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
from torch import nn

from pbbench.errors import ConfigError
from pbbench.features import (
    ACTION_FEATURE_COUNT,
    CHANNEL_COUNT,
    DELTA_SCALE_M,
    JOINT_SCALES,
    action_features,
    crop_channels,
)
from pbbench.models.layers import channels_last, conv_nhwc
from pbbench.models.types import ModelConfig, Obs


@dataclasses.dataclass(frozen=True)
class LocalConfig(ModelConfig):
    """Local prior dimensions (App. A.1)."""

    width: int = 24
    """Channels of each CNN layer and of the action embedding (5 -> 24 -> 24 -> 24)."""

    def __post_init__(self) -> None:
        if not 1 <= self.width <= 512:
            raise ConfigError(f"width must be in [1, 512], got {self.width}")


class LocalOutput(NamedTuple):
    """Local prior outputs for one batch."""

    delta_m: torch.Tensor
    """(B, A, L) predicted terrain change [m]."""
    outcome_norm: torch.Tensor
    """(B, 4) predicted outcomes in normalised units."""
    features: torch.Tensor
    """(B, A, L, 24) fused crop-action features, channels last (read by the correction branches)."""
    pooled: torch.Tensor
    """(B, 48) crop-mean and sweep-weighted-mean of ``features``."""
    sweep: torch.Tensor
    """(B, A, L, 1) sweep weight channel."""


def pool_features(features: torch.Tensor, sweep: torch.Tensor) -> torch.Tensor:
    """(B, 2C) crop mean and sweep-weighted mean of features (B, A, L, C), sweep (B, A, L, 1)."""
    B, A_, L_, C = features.shape
    flat = features.reshape(B, A_ * L_, C)
    w = torch.cat([torch.full_like(sweep, 1.0 / (A_ * L_)), sweep / sweep.sum((1, 2), keepdim=True).clamp_min(1e-6)], -1)
    return torch.bmm(w.reshape(B, A_ * L_, 2).transpose(1, 2), flat).reshape(B, 2 * C)  # [mean | weighted]


class PriorNet(nn.Module):
    """The local prior's layers and outcome normalisation, shared with the information-ablation
    super-network (``pbbench.models.ablation``): CNN in -> c -> c -> c, vector MLP -> c -> c,
    a 3x3 conv dH head, a pooled outcome head, and buffers ``outcome_mean``/``outcome_scale``."""

    def _build(self, in_channels: int, vector_features: int, c: int, mlp_name: str) -> None:
        """Create the layers, the vector MLP as ``mlp_name`` (creation and registration order
        are those of the original prior, so seeded initialisation is unchanged)."""
        self.cnn = channels_last(nn.Sequential(
            nn.Conv2d(in_channels, c, 3, padding=1), nn.SiLU(),
            nn.Conv2d(c, c, 3, padding=1), nn.SiLU(),
            nn.Conv2d(c, c, 3, padding=1),
        ))  # fmt: skip
        setattr(self, mlp_name, nn.Sequential(nn.Linear(vector_features, c), nn.SiLU(), nn.Linear(c, c)))
        self.delta_head = channels_last(nn.Conv2d(c, 1, 3, padding=1))
        self.outcome_head = nn.Sequential(nn.Linear(2 * c, c), nn.SiLU(), nn.Linear(c, 4))
        self.register_buffer("outcome_mean", torch.zeros(4))
        self.register_buffer("outcome_scale", torch.tensor(JOINT_SCALES))

    def set_outcome_normalisation(self, mean: torch.Tensor, scale: torch.Tensor) -> None:
        """Set outcome mean (4,) and scale (4,) in physical units (training-split stats)."""
        self.outcome_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.outcome_scale.copy_(torch.as_tensor(scale, dtype=torch.float32).clamp_min(1e-6))

    def normalise(self, outcome: torch.Tensor) -> torch.Tensor:
        """Physical outcomes (..., 4) -> normalised units."""
        return (outcome - self.outcome_mean) / self.outcome_scale

    def denormalise(self, outcome_norm: torch.Tensor) -> torch.Tensor:
        """Normalised outcomes (..., 4) -> physical units [m3, kN, m3, m3]."""
        return self.outcome_mean + self.outcome_scale * outcome_norm


class LocalPrior(PriorNet):
    """Current-observation prior: ``forward(obs, action) -> LocalOutput``."""

    def __init__(self, config: LocalConfig | None = None):
        super().__init__()
        self.config = config or LocalConfig()
        self._build(CHANNEL_COUNT, ACTION_FEATURE_COUNT, self.config.width, "action_mlp")

    @property
    def feature_channels(self) -> int:
        return self.config.width

    def forward(self, obs: Obs, action: torch.Tensor) -> LocalOutput:
        x = crop_channels(obs.height_m, obs.valid, action).permute(0, 2, 3, 1).contiguous()  # (B, A, L, 5)
        emb = self.action_mlp(action_features(action))  # (B, 24)
        f = nn.functional.silu(conv_nhwc(self.cnn, x) + emb[:, None, None])  # (B, A, L, 24)
        delta = DELTA_SCALE_M * conv_nhwc(self.delta_head, f)[..., 0]  # (B, A, L)
        sweep = x[..., 2:3]  # (B, A, L, 1)
        pooled = pool_features(f, sweep)  # (B, 48)
        return LocalOutput(delta, self.outcome_head(pooled), f, pooled, sweep)

