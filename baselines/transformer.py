"""History Transformer baseline (paper App. C.1): spatial event tokens read by attention.

It receives PileBelief's event stream (``pbbench.models.types.Event``). ``write`` turns each
event's crop (crop channels + deformation / 0.08 m) into P = 5 x 4 = 20 spatial tokens by
three stride-2 convolutions, adds action and response embeddings, and keeps the tokens with
the event's pose and write index (the Transformer "retains the event tokens"). ``predict``
adds patch-position, relative-time and relative-pose embeddings (event pose in the query's
action frame) and runs a pre-norm Transformer over

    [event tokens (M x P) | query patch tokens (P) | query token (1)]

with a block-causal mask: an event's tokens attend to events written no later than it,
query tokens attend to every stored event and to each other. The query patch tokens give
the spatial read (upsampled to A x L), the query token the vector read; the shared gated
residual heads turn them into corrections of the local prior.

Memory: ``tokens`` (B, M, P, D), ``transform`` (B, M, 3), ``index`` (B, M) int64,
``present`` (B, M) bool, with M <= ``max_events`` (oldest dropped).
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
from pbbench.models.heads import ResidualConfig
from pbbench.models.layers import channels_last, conv_nhwc
from pbbench.models.local import LocalOutput, LocalPrior
from pbbench.models.types import Belief, Event, ModelConfig, Obs, stack_events
from pbbench.models.world_model import HistoryModel

GRID = ((A + 7) // 8, (L + 7) // 8)  # (5, 4) token grid after three stride-2 convolutions
P = GRID[0] * GRID[1]  # 20 tokens per crop, each covering about 1.25 x 1.7 m
POSE_SCALE_M = 5.0


@dataclasses.dataclass(frozen=True)
class TransformerConfig(ModelConfig):
    """History Transformer dimensions."""

    d_model: int = 32
    """Token width D."""
    heads: int = 4
    """Attention heads."""
    layers: int = 2
    """Pre-norm Transformer blocks."""
    ff: int = 64
    """Hidden width of each block's feed-forward layer."""
    max_events: int = 16
    """Stored events M; the oldest are dropped beyond this."""
    width: int = 24
    """Channels of the read features handed to the correction heads."""
    residual: ResidualConfig = dataclasses.field(default_factory=ResidualConfig)
    """Gates and bounds of the shared correction heads."""

    def __post_init__(self) -> None:
        for name, lo, hi in (("d_model", 1, 1024), ("heads", 1, 64), ("layers", 1, 32), ("ff", 1, 4096),
                             ("max_events", 1, 1024), ("width", 1, 512)):
            if not lo <= getattr(self, name) <= hi:
                raise ConfigError(f"{name} must be in [{lo}, {hi}], got {getattr(self, name)}")
        if self.d_model % self.heads:
            raise ConfigError(f"d_model must be divisible by heads, got {self.d_model} and {self.heads}")


class Block(nn.Module):
    """Pre-norm self-attention block with a boolean attention mask (True = may attend)."""

    def __init__(self, d: int, heads: int, ff: int):
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (B, S, D), mask (B, S, S) bool -> (B, S, D)."""
        B, S, D = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(B, S, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        att = (q @ k.transpose(-1, -2)) * (D // self.heads) ** -0.5  # (B, heads, S, S); short sequences:
        att = att.masked_fill(~mask[:, None], float("-inf")).softmax(-1)  # plain attention beats SDPA on CPU
        y = att @ v  # (B, heads, S, D / heads)
        x = x + self.proj(y.transpose(1, 2).reshape(B, S, D))
        return x + self.mlp(self.norm2(x))


def tokeniser(in_channels: int, d: int) -> nn.Module:
    """(B, C, A, L) -> (B, D, 5, 4): three stride-2 3x3 convolutions."""
    return channels_last(nn.Sequential(
        nn.Conv2d(in_channels, 16, 3, stride=2, padding=1), nn.SiLU(),
        nn.Conv2d(16, d, 3, stride=2, padding=1), nn.SiLU(),
        nn.Conv2d(d, d, 3, stride=2, padding=1),
    ))  # fmt: skip


def relative_pose(event_tf: torch.Tensor, query_tf: torch.Tensor) -> torch.Tensor:
    """(B, M, 4) event pose in the query's action frame: du / 5 m, dv / 5 m, sin dh, cos dh.

    event_tf: (B, M, 3); query_tf: (B, 3).
    """
    d = event_tf[..., :2] - query_tf[:, None, :2]
    c, s = torch.cos(query_tf[:, 2])[:, None], torch.sin(query_tf[:, 2])[:, None]
    du = c * d[..., 0] + s * d[..., 1]
    dv = -s * d[..., 0] + c * d[..., 1]
    dh = event_tf[..., 2] - query_tf[:, None, 2]
    return torch.stack([du / POSE_SCALE_M, dv / POSE_SCALE_M, torch.sin(dh), torch.cos(dh)], -1)


class HistoryTransformer(HistoryModel):
    """History Transformer baseline with the shared verbs."""

    name = "transformer"
    config_class = TransformerConfig

    def __init__(self, prior: LocalPrior | None = None, config: TransformerConfig | None = None):
        config = config or TransformerConfig()
        prior = prior or LocalPrior()
        super().__init__(prior, config, config.residual, config.width, config.width)
        d = config.d_model
        self.event_tokens = tokeniser(CHANNEL_COUNT + 1, d)
        self.query_tokens = tokeniser(prior.feature_channels, d)
        self.action_emb = nn.Linear(ACTION_FEATURE_COUNT, d)
        self.response_emb = nn.Linear(8, d)
        self.pose_emb = nn.Linear(4, d)
        self.time_emb = nn.Embedding(config.max_events + 1, d)
        self.patch_pos = nn.Parameter(torch.randn(P, d) * 0.02)
        self.query_type = nn.Parameter(torch.randn(d) * 0.02)
        self.query_token = nn.Parameter(torch.randn(d) * 0.02)
        self.blocks = nn.ModuleList(Block(d, config.heads, config.ff) for _ in range(config.layers))
        self.norm = nn.LayerNorm(d)
        self.map_out = nn.Sequential(nn.Linear(d, config.width), nn.SiLU())
        self.vec_out = nn.Sequential(nn.Linear(d, config.width), nn.SiLU())

    def _init_memory(self, batch_size: int, device: torch.device) -> dict[str, torch.Tensor]:
        d = self.config.d_model
        return {
            "tokens": torch.zeros(batch_size, 0, P, d, device=device),
            "transform": torch.zeros(batch_size, 0, 3, device=device),
            "index": torch.zeros(batch_size, 0, dtype=torch.int64, device=device),
            "present": torch.zeros(batch_size, 0, dtype=torch.bool, device=device),
        }

    def _tokens(self, event: Event) -> torch.Tensor:
        """(B, P, D) content tokens of an event: crop + deformation, action and response embeddings."""
        x = torch.cat([crop_channels(event.height_m, event.valid, event.action),
                       (event.deformation_m / DELTA_SCALE_M)[:, None]], 1)
        tok = conv_nhwc(self.event_tokens, x.permute(0, 2, 3, 1).contiguous()).flatten(1, 2)  # (B, P, D)
        resp = torch.cat([response_features(event.outcome, event.outcome_measured), event.outcome_measured.float()], 1)
        return tok + (self.action_emb(action_features(event.action)) + self.response_emb(resp))[:, None]

    def _append(self, memory: Mapping[str, torch.Tensor], new: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        keep = self.config.max_events
        return {k: torch.cat([memory[k], v], 1)[:, -keep:] for k, v in new.items()}

    def _write_memory(self, memory: Mapping[str, torch.Tensor], event: Event,
                      event_count: torch.Tensor) -> dict[str, torch.Tensor]:
        return self._append(memory, {"tokens": self._tokens(event)[:, None], "transform": event.transform[:, None],
                                     "index": event_count[:, None], "present": event.present[:, None]})

    def _write_memory_many(self, memory: Mapping[str, torch.Tensor], events: list[Event],
                           event_count: torch.Tensor) -> dict[str, torch.Tensor]:
        stacked, present = stack_events(events)  # (K*B, ...), (B, K)
        K, B = len(events), present.shape[0]
        tok = self._tokens(stacked).unflatten(0, (K, B)).transpose(0, 1)  # (B, K, P, D)
        index = event_count[:, None] + present.long().cumsum(1) - present.long()  # (B, K)
        tf = stacked.transform.unflatten(0, (K, B)).transpose(0, 1)  # (B, K, 3)
        return self._append(memory, {"tokens": tok, "transform": tf, "index": index, "present": present})

    def _evidence(self, obs: Obs, action: torch.Tensor, belief: Belief,
                  local: LocalOutput) -> tuple[torch.Tensor, torch.Tensor]:
        mem = belief.memory
        B, M, _, d = mem["tokens"].shape
        rel_t = (belief.event_count[:, None] - mem["index"]).clamp(0, self.config.max_events)  # (B, M)
        ev = (mem["tokens"] + self.patch_pos
              + (self.time_emb(rel_t) + self.pose_emb(relative_pose(mem["transform"], obs.transform)))[:, :, None])
        qt = conv_nhwc(self.query_tokens, local.features).flatten(1, 2)  # (B, P, D)
        act = self.action_emb(action_features(action))[:, None]  # (B, 1, D)
        qt = qt + self.patch_pos + self.query_type + act  # (B, P, D)
        x = torch.cat([ev.reshape(B, M * P, d), qt, self.query_token + act], 1)  # (B, S, D)
        x = self._run(x, self._mask(mem["present"]))
        z = self.map_out(x[:, M * P : M * P + P]).reshape(B, *GRID, -1)  # (B, 5, 4, width)
        z_map = F.interpolate(z.permute(0, 3, 1, 2), size=(A, L), mode="bilinear", align_corners=True)
        return z_map.permute(0, 2, 3, 1), self.vec_out(x[:, -1])  # (B, A, L, width), (B, width)

    def _run(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x, mask)
        return self.norm(x)

    @staticmethod
    def _mask(present: torch.Tensor) -> torch.Tensor:
        """(B, S, S) block-causal mask over M events of P tokens plus P + 1 query tokens."""
        B, M = present.shape
        slot = torch.arange(M, device=present.device)
        ev = (slot[None, :, None] >= slot[None, None, :]) & present[:, None, :]  # (B, M, M): i may read j
        ev = ev | torch.eye(M, dtype=torch.bool, device=present.device)  # absent slots read themselves
        ev = ev.repeat_interleave(P, 1).repeat_interleave(P, 2)  # (B, M*P, M*P)
        Q = P + 1
        top = torch.cat([ev, ev.new_zeros(B, M * P, Q)], 2)  # events never read queries
        bottom = torch.cat([present.repeat_interleave(P, 1)[:, None].expand(B, Q, M * P), ev.new_ones(B, Q, Q)], 2)
        return torch.cat([top, bottom], 1)
