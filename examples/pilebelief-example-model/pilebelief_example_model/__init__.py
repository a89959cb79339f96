"""History-mean world model: an example plug-in of the PileBelief benchmark (docs/models.md).

It corrects the benchmark's frozen local prior from two summaries of the last K completed events:
the mean deformation of their crops (each in its own crop frame: this model does not register
events to the world, which PileBelief does) and the mean of their measured outcomes. Registered in
pyproject.toml under the entry-point group ``pilebelief.models`` as ``histmean``.

Shape letters: B batch, K history slots, A = 33 and L = 25 crop samples.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import torch
from torch import nn

from pbbench.errors import ConfigError
from pbbench.models.local import LocalPrior
from pbbench.models.plugins import HistoryWindowConfig, HistoryWindowModel

OUTCOME_SCALES = (1.5, 100.0, 0.5, 0.5)
"""[V m3, F kN, q m3, R m3] divisors of the outcome summary (the J scales c of the benchmark)."""
DEFORMATION_SCALE_M = 0.08
"""Divisor of the mean deformation [m] (the J height scale)."""


@dataclasses.dataclass(frozen=True)
class HistoryMeanConfig(HistoryWindowConfig):
    """History-mean dimensions (plus ``history_events`` and ``residual`` of the base)."""

    hidden: int = 8
    """Channels of the spatial and response evidence."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.hidden <= 256:
            raise ConfigError(f"hidden must be in [1, 256], got {self.hidden}")


class HistoryMean(HistoryWindowModel):
    """Mean history deformation through a 3x3 convolution; mean measured outcomes through a linear layer."""

    config_class = HistoryMeanConfig

    def __init__(self, prior: LocalPrior, config: HistoryMeanConfig):
        super().__init__(prior, config, spatial_channels=config.hidden, response_channels=config.hidden)
        self.spatial = nn.Conv2d(3, config.hidden, 3, padding=1)  # [mean dH, valid fraction, query valid]
        self.response = nn.Linear(8, config.hidden)  # [mean outcome / c (4), measured fraction (4)]
        self.register_buffer("scales", torch.tensor(OUTCOME_SCALES))

    def evidence(self, batch: Mapping[str, torch.Tensor], features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mask = batch["hist_mask"].float()  # (B, K)
        n = mask.sum(1).clamp_min(1.0)  # (B,) events present
        valid = batch["hist_valid"].float() * mask[:, :, None, None]  # (B, K, A, L)
        dh = torch.where(batch["hist_valid"], batch["hist_deformation_m"], 0.0) * mask[:, :, None, None]
        mean_dh = dh.sum(1) / valid.sum(1).clamp_min(1.0) / DEFORMATION_SCALE_M  # (B, A, L)
        maps = torch.stack([mean_dh, valid.sum(1) / n[:, None, None], batch["valid"].float()], 1)  # (B, 3, A, L)
        z_map = nn.functional.silu(self.spatial(maps)).permute(0, 2, 3, 1)  # (B, A, L, hidden)
        measured = batch["hist_outcome_measured"].float() * mask[:, :, None]  # (B, K, 4)
        outcome = torch.where(batch["hist_outcome_measured"], batch["hist_outcome"], 0.0) * mask[:, :, None]
        mean_r = outcome.sum(1) / measured.sum(1).clamp_min(1.0) / self.scales  # (B, 4)
        z_vec = nn.functional.silu(self.response(torch.cat([mean_r, measured.sum(1) / n[:, None]], 1)))  # (B, hidden)
        return z_map, z_vec
