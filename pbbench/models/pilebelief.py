"""PileBelief: world-addressed deformation and response memory (paper Sec. 4, App. A.2-A.4).

Memory (per batch row; W = 120 world cells, T = 30 tiles per side, E = 3 raw events)::

    deformation_m   (B, E, W, W)  registered dH of the E most recent events, oldest first
    support         (B, E, W, W)  bool, cells each event supported (validity-masked writes)
    tile_abs_sum_m, tile_count (B, E, T, T)  per-tile sums of |dH| and supported cells (rho)
    responses       (B, 3, 4)     FIFO of the latest completed [V, F, q, R], oldest first
    responses_measured (B, 3, 4)  bool
    state           (B, S, T, T)  recursive variant only: masked spatial ConvGRU state
                                  ((B, S) GRU state with memory="global")

The read-correct-write loop::

    write(belief, event):                                  # after an executed action
        dH_w, sup = register(event.dH, event.valid, event.transform)    # nearest cell, averaged
        G, S = push(G, dH_w), push(S, sup);  Q = push(Q, event.outcome)
        [recursive] h = where(tile supported, ConvGRU(tile features(dH_w, Q), h), h)

    predict(obs, action, belief):
        y_L = prior(obs, action)                                         # frozen
        keep = TopK_12(rho) (sparse) or every tile (dense)   # rho from per-tile |dH| sums
        E = bilinear read of G at the crop, kept tiles only / 0.08       # (B, 3, A, L)
        z_S = CNN_3-24-24([E, resample(h)]);  z_R = MLP_12-24-24(Q / c)
        y = y_L + g_S d_S(z_S, crop) + g_R d_R(z_R, crop)                # heads.ResidualHeads

``recursive=True`` adds the ConvGRU state on the 1 m tile grid: every write is one
recurrent update (``recurrent_updates`` counts them), so a 12-step sequence costs 12
updates where full replay of each prefix costs 0 + 1 + ... + 11 = 66.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import torch
from torch import nn

from pbbench.errors import ConfigError
from pbbench.features import DELTA_SCALE_M, response_features
from pbbench.models import world_grid
from pbbench.models.heads import ResidualConfig
from pbbench.models.layers import ConvGRUCell, channels_last, conv_nhwc
from pbbench.models.local import LocalOutput, LocalPrior
from pbbench.models.types import Belief, Event, ModelConfig, Obs, fifo_push
from pbbench.models.world_model import HistoryModel

MEMORIES = ("spatial", "global")


@dataclasses.dataclass(frozen=True)
class PileBeliefConfig(ModelConfig):
    """PileBelief memory and reader (App. A.2-A.3)."""

    raw_events: int = 3
    """Chronological deformation channels kept in the world map (3; 1 in the recursive control)."""
    response_events: int = 3
    """Length of the response FIFO; its flattened 3 x 4 features feed the 12 -> 24 -> 24 MLP."""
    topk_tiles: int = 12
    """Tiles kept by the sparse reader, ranked by mean |dH| over supported cells (K = 12)."""
    width: int = 24
    """Width of the spatial CNN (3 -> 24 -> 24) and the response MLP (12 -> 24 -> 24)."""
    recursive: bool = False
    """Add the recurrent state that compresses older events (App. A.2)."""
    memory: str = "spatial"
    """Structure of the recurrent state (persistence controls, paper Sec. 5.4 / Fig. 3a):
    "spatial", a masked ConvGRU on the 1 m tile grid read back at the crop; or "global", a
    GRU over the event's tile features pooled over its supported tiles, broadcast over the crop."""
    state_channels: int = 8
    """Channels S of the recursive ConvGRU state on the 1 m tile grid."""
    residual: ResidualConfig = dataclasses.field(default_factory=ResidualConfig)
    """Gates and residual bounds of the two correction branches."""

    def __post_init__(self) -> None:
        if self.memory not in MEMORIES:
            raise ConfigError(f"memory must be one of {MEMORIES}, got {self.memory!r}")
        for name, lo, hi in (("raw_events", 1, 64), ("response_events", 1, 64), ("topk_tiles", 1, world_grid.T**2),
                             ("width", 1, 512), ("state_channels", 1, 256)):
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ConfigError(f"{name} must be in [{lo}, {hi}], got {v}")


TILE_FEATURES = 7  # mean dH / 0.08, mean |dH| / 0.08, support fraction, 4 response features


class PileBelief(HistoryModel):
    """PileBelief world model; see the module docstring for the algorithm."""

    name = "pilebelief"
    config_class = PileBeliefConfig

    def __init__(self, prior: LocalPrior | None = None, config: PileBeliefConfig | None = None):
        config = config or PileBeliefConfig()
        prior = prior or LocalPrior()
        c = config.width
        super().__init__(prior, config, config.residual, c, c)
        spatial_in = config.raw_events + (config.state_channels if config.recursive else 0)
        self.spatial_cnn = channels_last(
            nn.Sequential(nn.Conv2d(spatial_in, c, 3, padding=1), nn.SiLU(), nn.Conv2d(c, c, 3, padding=1), nn.SiLU())
        )
        self.response_mlp = nn.Sequential(nn.Linear(4 * config.response_events, c), nn.SiLU(), nn.Linear(c, c), nn.SiLU())
        self.cell = None
        if config.recursive:
            self.cell = (ConvGRUCell(TILE_FEATURES, config.state_channels) if config.memory == "spatial"
                         else nn.GRUCell(TILE_FEATURES, config.state_channels))
        self.recurrent_updates = 0  # ConvGRU updates run (recursive variant), for the replay-cost check

    # ---- memory
    def _init_memory(self, batch_size: int, device: torch.device) -> dict[str, torch.Tensor]:
        cfg = self.config
        B, E, R, Wc, T = batch_size, cfg.raw_events, cfg.response_events, world_grid.W, world_grid.T
        mem = {
            "deformation_m": torch.zeros(B, E, Wc, Wc, device=device),
            "support": torch.zeros(B, E, Wc, Wc, dtype=torch.bool, device=device),
            "tile_abs_sum_m": torch.zeros(B, E, T, T, device=device),
            "tile_count": torch.zeros(B, E, T, T, device=device),
            "responses": torch.zeros(B, R, 4, device=device),
            "responses_measured": torch.zeros(B, R, 4, dtype=torch.bool, device=device),
        }
        if cfg.recursive:
            shape = (B, cfg.state_channels, T, T) if cfg.memory == "spatial" else (B, cfg.state_channels)
            mem["state"] = torch.zeros(shape, device=device)
        return mem

    def _write_memory(self, memory: Mapping[str, torch.Tensor], event: Event,
                      event_count: torch.Tensor) -> dict[str, torch.Tensor]:
        mem, tiles = self._write_static(memory, event)
        if self.cell is not None:
            mem["state"] = self.write_tiles(memory["state"], tiles, event.present)
        return mem

    def _write_static(self, memory: Mapping[str, torch.Tensor],
                      event: Event) -> tuple[dict[str, torch.Tensor], tuple[torch.Tensor, ...] | None]:
        """The parameter-free part of a write: the FIFOs after ``event`` and, for the recursive variant,
        its tile evidence (mean and mean |dH| / 0.08, support fraction (B, 3, T, T), response features
        (B, 4), tile support (B, 1, T, T) bool; ``_tile_input`` stacks them)."""
        items, tiles = self._register(event)
        return self._push(memory, items, event.present), tiles

    def _register(self, event: Event) -> tuple[dict[str, torch.Tensor], tuple[torch.Tensor, ...] | None]:
        """``event``'s FIFO items (B, 1, ...) by memory key and, for the recursive variant, its tile evidence."""
        dH, sup = world_grid.register(event.deformation_m[:, None], event.valid, event.transform)  # (B, 1, W, W)
        # per-tile sums kept beside the map so the TopK reader never scans the whole world
        count = world_grid.tile_pool(sup.to(dH.dtype))  # (B, 1, T, T)
        abs_sum = world_grid.tile_pool(dH.abs())
        items = {"deformation_m": dH, "support": sup, "tile_abs_sum_m": abs_sum, "tile_count": count,
                 "responses": event.outcome[:, None], "responses_measured": event.outcome_measured[:, None]}
        return items, (None if self.cell is None else self._tile_features(dH, count, event))

    @staticmethod
    def _push(memory: Mapping[str, torch.Tensor], items: Mapping[str, torch.Tensor],
              present: torch.Tensor) -> dict[str, torch.Tensor]:
        """The FIFOs of ``memory`` with ``items`` appended on rows where ``present`` (B,)."""
        return {k: fifo_push(memory[k], v, present) for k, v in items.items()}

    def _update_state(self, h: torch.Tensor, x: torch.Tensor, tile_sup: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """One recurrent update of state ``h`` with tile features x (B, 7, T, T) where supported and present."""
        self.recurrent_updates += 1
        if self.config.memory == "spatial":
            update = tile_sup & p[:, None, None, None]  # (B, 1, T, T): updates restricted to supported tiles
            return torch.where(update, self.cell(x, h), h)
        # one summary of the event: its tile features averaged over supported tiles
        n = tile_sup.flatten(1).sum(1, keepdim=True).clamp_min(1)  # (B, 1)
        pooled = (x * tile_sup).flatten(2).sum(2) / n  # (B, 7)
        return torch.where((p & tile_sup.flatten(1).any(1))[:, None], self.cell(pooled, h), h)

    @staticmethod
    def _tile_features(dH: torch.Tensor, count: torch.Tensor, event: Event) -> tuple[torch.Tensor, ...]:
        """Event evidence on the tile grid: maps (B, 3, T, T), response features (B, 4) and support (B, 1, T, T)."""
        mean = world_grid.tile_pool(dH) / count.clamp_min(1) / DELTA_SCALE_M
        mean_abs = world_grid.tile_pool(dH.abs()) / count.clamp_min(1) / DELTA_SCALE_M
        frac = count / world_grid.TILE_CELLS**2
        return torch.cat([mean, mean_abs, frac], 1), response_features(event.outcome, event.outcome_measured), count > 0

    @staticmethod
    def _tile_input(maps: torch.Tensor, resp: torch.Tensor, tile_sup: torch.Tensor) -> torch.Tensor:
        """The ConvGRU input (B, 7, T, T): the tile maps and the responses on supported tiles."""
        return torch.cat([maps, resp[:, :, None, None] * tile_sup], 1)

    # ---- read
    def read_tiles(self, belief: Belief) -> torch.Tensor | None:
        """(B, T*T) bool tiles the sparse reader keeps (TopK by rho); None for dense reads."""
        if self.read_mode == "dense":
            return None
        score = world_grid.tile_scores(belief.memory["tile_abs_sum_m"], belief.memory["tile_count"])
        return world_grid.topk_tiles(score, self.config.topk_tiles)

    def evidence(self, belief: Belief, transform: torch.Tensor) -> torch.Tensor:
        """E_t(a): (B, raw_events, A, L) selected deformation [m] resampled to the action frame."""
        return world_grid.read_cells(belief.memory["deformation_m"], transform, self.read_tiles(belief))

    @property
    def has_static_reads(self) -> bool:
        return self.cell is None

    @property
    def has_event_reads(self) -> bool:
        return self.cell is not None

    def static_reads(self, obs: Obs, belief: Belief) -> dict[str, torch.Tensor] | None:
        """Evidence E / 0.08 m (B, E, A, L), response features (B, 12) and has_history (B,);
        None for the recursive variant (its state is learned)."""
        if self.cell is not None:
            return None
        q = response_features(belief.memory["responses"], belief.memory["responses_measured"])  # (B, 3, 4)
        return {"evidence": self.evidence(belief, obs.transform) / DELTA_SCALE_M, "responses": q.flatten(1),
                "has_history": self.has_history(belief)}

    def event_reads(self, obs: Obs, events: list[Event]) -> dict[str, torch.Tensor] | None:
        """The recursive variant's parameter-free work on measured ``events`` (K of them), computed once:
        ``static_reads``'s keys for the belief after them, plus each event's tile evidence for the
        ConvGRU: ``event_maps`` (B, K, 3, T, T), ``event_responses`` (B, K, 4), ``event_support``
        (B, K, 1, T, T) bool and ``event_present`` (B, K) bool. ``_encode_reads`` runs the state on
        them with the same operations as a write. For rollout exposure (``latest_reads``,
        ``write_latest``), of the belief before each row's latest present event: ``latest_evidence``
        (B, E, A, L) read at that event's crop, ``latest_responses`` (B, 12), ``latest_has_history`` (B,)
        and ``kept_<key>``, each memory FIFO but its oldest entry (what pushing the latest event keeps).
        None for the non-recursive variant."""
        if self.cell is None:
            return None
        B, device = obs.height_m.shape[0], obs.height_m.device
        memory = {k: v for k, v in self._init_memory(B, device).items() if k != "state"}
        before = dict(memory)  # the FIFOs before each row's latest event
        present = torch.stack([e.present for e in events], 1)  # (B, K)
        last = present.long().cumsum(1).argmax(1)  # (B,) slot of the latest event
        count = torch.zeros(B, dtype=torch.int64, device=device)
        count_before = count
        tiles = []
        for k, event in enumerate(events):
            items, t = self._register(event)
            memory = self._push(memory, items, event.present)
            early = event.present & (last > k)
            before = self._push(before, items, early)
            tiles.append(t)
            count = count + event.present.long()
            count_before = count_before + early.long()
        belief = Belief(count, torch.zeros_like(count), memory)
        q = response_features(memory["responses"], memory["responses_measured"])  # (B, 3, 4)
        rows = torch.arange(B, device=device)
        transform = torch.stack([e.transform for e in events], 1)[rows, last]  # (B, 3) of the latest event
        prev = Belief(count_before, torch.zeros_like(count), before)
        q_prev = response_features(before["responses"], before["responses_measured"])
        return {"evidence": self.evidence(belief, obs.transform) / DELTA_SCALE_M, "responses": q.flatten(1),
                "has_history": self.has_history(belief),
                **{f"event_{k}": torch.stack([t[j] for t in tiles], 1)
                   for j, k in enumerate(("maps", "responses", "support"))},
                "event_present": present,
                "latest_evidence": self.evidence(prev, transform) / DELTA_SCALE_M,
                "latest_responses": q_prev.flatten(1), "latest_has_history": self.has_history(prev),
                **{f"kept_{k}": v[:, 1:] for k, v in before.items()}}

    def latest_reads(self, reads: Mapping[str, torch.Tensor], state: torch.Tensor, obs: Obs) -> dict[str, torch.Tensor]:
        """``predict_normalised``'s reads of the belief before each row's latest event at its crop ``obs``:
        the cached ``latest_*`` of ``event_reads`` and the recurrent ``state`` after the earlier events."""
        return {"evidence": torch.cat([reads["latest_evidence"], self._read_state(state, obs)], 1),
                "responses": reads["latest_responses"], "has_history": reads["latest_has_history"]}

    def write_latest(self, reads: Mapping[str, torch.Tensor],
                     event: Event) -> tuple[dict[str, torch.Tensor], tuple[torch.Tensor, ...]]:
        """``_write_static`` of each row's latest ``event`` (present on every row) onto the FIFOs before
        it (the cached ``kept_*``; the oldest entry, which the push drops, reads as 0)."""
        B = event.present.shape[0]
        memory = {k[len("kept_"):]: torch.cat([v.new_zeros(B, 1, *v.shape[2:]), v], 1)
                  for k, v in reads.items() if k.startswith("kept_")}
        return self._write_static(memory, event)

    def write_tiles(self, state: torch.Tensor, tiles: tuple[torch.Tensor, ...], present: torch.Tensor) -> torch.Tensor:
        """The learned part of a write: the recurrent ``state`` after an event of tile evidence ``tiles``."""
        return self._update_state(state, self._tile_input(*tiles), tiles[-1], present)

    def _encode_reads(self, reads: Mapping[str, torch.Tensor], obs: Obs, action: torch.Tensor,
                      local: LocalOutput) -> tuple[torch.Tensor, torch.Tensor]:
        x = reads["evidence"]  # (B, E [+ S], A, L)
        if "event_maps" in reads:  # cached ``event_reads``: the recurrent state from their tile evidence
            B = x.shape[0]
            h = self._init_memory(B, x.device)["state"]
            for k in range(reads["event_maps"].shape[1]):
                h = self.write_tiles(h, tuple(reads[f"event_{j}"][:, k] for j in ("maps", "responses", "support")),
                                     reads["event_present"][:, k])
            x = torch.cat([x, self._read_state(h, obs)], 1)
        z_map = conv_nhwc(self.spatial_cnn, x.permute(0, 2, 3, 1).contiguous())  # (B, A, L, 24)
        return z_map, self.response_mlp(reads["responses"])  # (B, A, L, 24), (B, 24)

    def _read_state(self, state: torch.Tensor, obs: Obs) -> torch.Tensor:
        """The recursive state at the crop: (B, S, A, L)."""
        if self.config.memory == "spatial":
            return world_grid.resample(state, obs.transform)  # (B, S, A, L)
        return state[:, :, None, None].expand(-1, -1, *obs.height_m.shape[1:])  # broadcast over the crop

    def _evidence(self, obs: Obs, action: torch.Tensor, belief: Belief,
                  local: LocalOutput) -> tuple[torch.Tensor, torch.Tensor]:
        if self.cell is None:
            return self._encode_reads(self.static_reads(obs, belief), obs, action, local)
        q = response_features(belief.memory["responses"], belief.memory["responses_measured"])
        x = torch.cat([self.evidence(belief, obs.transform) / DELTA_SCALE_M, self._read_state(belief.memory["state"], obs)], 1)
        return self._encode_reads({"evidence": x, "responses": q.flatten(1)}, obs, action, local)
