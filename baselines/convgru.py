"""ConvGRU history baseline (paper App. C.1): recurrent state over event feature maps.

It receives exactly PileBelief's event stream (``pbbench.models.types.Event``) but no world
registration: each completed event becomes a feature map in its own crop frame, with
action, response, time and world-coordinate channels, and a convolutional GRU folds the
maps into one state in a fixed (half-resolution) canvas. A query reads that state with
its own coordinate channels and the frozen prior's crop features; the shared gated
residual heads turn the read into corrections of the local prior.

Event map channels (on the A x L crop), ``event_maps``::

    spatial (8):  crop channels of the event's pre-action crop and action (pbbench.features),
                  deformation / 0.08 m, world coordinates x / 15 m - 1, y / 15 m - 1
    constant (15): action features, response features [V, F, q, R] / c with their measured
                  flags, time = write index / 20 (clipped to 1)

The encoder is ``SiLU(Conv3x3_s2(spatial) + Linear(constant))``: the constant channels are
broadcast over the map, which is what a 1x1 convolution over constant channels computes.

Memory: ``state`` (B, hidden, 17, 13).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from pbbench.errors import ConfigError
from pbbench.features import (
    ACTION_FEATURE_COUNT,
    CHANNEL_COUNT,
    DELTA_SCALE_M,
    A,
    L,
    action_features,
    crop_channels,
    response_features,
)
from pbbench.models import world_grid
from pbbench.models.heads import ResidualConfig
from pbbench.models.layers import ConvGRUCell, channels_last
from pbbench.models.local import LocalOutput, LocalPrior
from pbbench.models.types import Belief, Event, ModelConfig, Obs, stack_events
from pbbench.models.world_model import HistoryModel

SPATIAL_CHANNELS = CHANNEL_COUNT + 1 + 2  # 8
CONSTANT_CHANNELS = ACTION_FEATURE_COUNT + 8 + 1  # 15
HALF = ((A + 1) // 2, (L + 1) // 2)  # (17, 13): stride-2 canvas


@dataclasses.dataclass(frozen=True)
class ConvGRUConfig(ModelConfig):
    """ConvGRU baseline dimensions."""

    hidden: int = 16
    """Channels of the event encoding and of the ConvGRU state."""
    width: int = 24
    """Channels of the read features handed to the correction heads."""
    time_scale_events: float = 20.0
    """Write index is divided by this (and clipped to 1) in the time channel [events]."""
    residual: ResidualConfig = dataclasses.field(default_factory=ResidualConfig)
    """Gates and bounds of the shared correction heads."""

    def __post_init__(self) -> None:
        for name in ("hidden", "width"):
            if not 1 <= getattr(self, name) <= 512:
                raise ConfigError(f"{name} must be in [1, 512], got {getattr(self, name)}")
        if not self.time_scale_events > 0:
            raise ConfigError(f"time_scale_events must be > 0, got {self.time_scale_events}")


def coordinate_channels(transform: torch.Tensor) -> torch.Tensor:
    """(B, 2, A, L) world coordinates of the crop samples, scaled to [-1, 1] over the world."""
    xy = world_grid.crop_world_xy_m(transform)  # (B, A, L, 2)
    return (xy / (world_grid.SIZE_M / 2) - 1).permute(0, 3, 1, 2)


def event_maps(event: Event, index: torch.Tensor, time_scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Feature maps of one event (module docstring): spatial (B, 8, A, L) and constant (B, 15)
    channels; index (B,) is the event's write index."""
    resp = torch.cat([response_features(event.outcome, event.outcome_measured), event.outcome_measured.float()], 1)
    time = (index.float() / time_scale).clamp(max=1)[:, None]
    spatial = torch.cat([
        crop_channels(event.height_m, event.valid, event.action),
        (event.deformation_m / DELTA_SCALE_M)[:, None],
        coordinate_channels(event.transform),
    ], dim=1)  # fmt: skip
    return spatial, torch.cat([action_features(event.action), resp, time], 1)


def half(x: torch.Tensor) -> torch.Tensor:
    """(B, C, A, L) -> (B, C, 17, 13) average pooling to the stride-2 canvas."""
    return F.avg_pool2d(x, 3, stride=2, padding=1, count_include_pad=False)


class ConvGRUModel(HistoryModel):
    """ConvGRU baseline with the shared verbs."""

    name = "convgru"
    config_class = ConvGRUConfig

    def __init__(self, prior: LocalPrior | None = None, config: ConvGRUConfig | None = None):
        config = config or ConvGRUConfig()
        prior = prior or LocalPrior()
        super().__init__(prior, config, config.residual, config.width, config.width)
        h, c = config.hidden, config.width
        self.encoder = channels_last(nn.Conv2d(SPATIAL_CHANNELS, h, 3, stride=2, padding=1))
        self.encoder_constant = nn.Linear(CONSTANT_CHANNELS, h)
        self.cell = ConvGRUCell(h, h)
        self.readout = channels_last(
            nn.Sequential(nn.Conv2d(h + 2 + prior.feature_channels, c, 3, padding=1), nn.SiLU())
        )
        self.summary = nn.Sequential(nn.Linear(2 * h, c), nn.SiLU())

    def _init_memory(self, batch_size: int, device: torch.device) -> dict[str, torch.Tensor]:
        return {"state": torch.zeros(batch_size, self.config.hidden, *HALF, device=device)}

    def _write_memory(self, memory: Mapping[str, torch.Tensor], event: Event,
                      event_count: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self._encode(event, event_count)
        h = memory["state"]
        new = self.cell(x, h)
        return {"state": new if bool(event.present.all()) else torch.where(event.present[:, None, None, None], new, h)}

    def _encode(self, event: Event, index: torch.Tensor) -> torch.Tensor:
        """(B, hidden, 17, 13) encoding of an event written at index (B,)."""
        spatial, constant = event_maps(event, index, self.config.time_scale_events)
        x = self.encoder(spatial.contiguous(memory_format=torch.channels_last))  # (B, hidden, 17, 13)
        return F.silu(x + self.encoder_constant(constant)[:, :, None, None])

    def _write_memory_many(self, memory: Mapping[str, torch.Tensor], events: list[Event],
                           event_count: torch.Tensor) -> dict[str, torch.Tensor]:
        stacked, present = stack_events(events)  # (K*B, ...), (B, K)
        index = event_count[:, None] + present.long().cumsum(1) - present.long()  # (B, K) write indices
        x = self._encode(stacked, index.T.reshape(-1))
        x = x.unflatten(0, (len(events), present.shape[0]))  # (K, B, hidden, 17, 13)
        h = memory["state"]
        for k in range(len(events)):  # the recurrence itself stays sequential
            new = self.cell(x[k], h)
            h = new if bool(present[:, k].all()) else torch.where(present[:, k, None, None, None], new, h)
        return {"state": h}

    def _evidence(self, obs: Obs, action: torch.Tensor, belief: Belief,
                  local: LocalOutput) -> tuple[torch.Tensor, torch.Tensor]:
        h = belief.memory["state"]  # (B, hidden, 17, 13)
        crop = half(local.features.permute(0, 3, 1, 2))  # (B, 24, 17, 13)
        q = torch.cat([h, half(coordinate_channels(obs.transform)), crop], 1)
        z = self.readout(q.contiguous(memory_format=torch.channels_last))  # (B, width, 17, 13)
        z_map = F.interpolate(z, size=(A, L), mode="bilinear", align_corners=True).permute(0, 2, 3, 1)  # (B, A, L, width)
        z_vec = self.summary(torch.cat([h.mean((2, 3)), h.amax((2, 3))], 1))  # (B, width)
        return z_map, z_vec
