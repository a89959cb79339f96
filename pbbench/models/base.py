"""The shared verbs of every world model, its belief state and the gated correction heads.

Shape letters: B batch, K history events, A = 33 and L = 25 crop samples, W = 120 world
cells per side, C channels.

Belief (paper Sec. 3, App. A.4). A ``Belief`` is an immutable bundle of tensors: the
accumulated world height (refreshed by observations, advanced by deformation), counters,
and the model's own memory. ``write`` returns a new belief and never modifies its input, so
the *measured* belief changes only when the caller replaces it with ``write(belief,
event)`` after an executed action, and ``imagine`` advances a copy with the predicted
consequences. Every candidate action at a decision step reads the same pre-action belief.

Verbs (one small set for all four models, looked up by name in ``pbbench.models``)::

    belief = model.init_belief(B)                      # empty history
    belief = model.write(belief, event)                # completed (measured) event
    delta_m, outcome = model.predict(obs, action, belief)   # (B, A, L) [m], (B, 4) [V, F, q, R]
    prediction, imagined = model.imagine(belief, obs, action)
    prediction = model.predict_batch(batch)            # belief built from a batch's hist_* tensors

History models (PileBelief and both baselines) correct the frozen local prior with two
gated, bounded residual branches (Eq. 3, App. A.3): ``y = y_L + g_S * d_S + g_R * d_R``,
gates ``0.35 * sigmoid(W z + b)`` with zero-initialised W and b = -2.5, terrain residuals
``0.07 tanh`` (spatial) and ``0.05 tanh`` m (response), outcome residuals ``tanh`` in
normalised units. An empty history disables both branches, so the prediction equals the
local prior bit for bit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

import torch
from torch import nn

from pbbench.models import world

if TYPE_CHECKING:
    from pbbench.models.local import LocalOutput, LocalPrior


def channels_last(module: nn.Module) -> nn.Module:
    """Store 4-D weights channels-last (1.5-3x faster small convolutions on CPU)."""
    return module.to(memory_format=torch.channels_last)


# --------------------------------------------------------------------------- inputs


class Obs(NamedTuple):
    """Current (pre-action) observation."""

    height_m: torch.Tensor
    """(B, A, L) absolute height on the action crop [m]; any value where invalid."""
    valid: torch.Tensor
    """(B, A, L) bool: scanned, visible cells."""
    transform: torch.Tensor
    """(B, 3) action-to-world transform (x_m, y_m, heading_rad)."""


class Event(NamedTuple):
    """One completed event per batch row, as every history model receives it (App. C.1)."""

    height_m: torch.Tensor
    """(B, A, L) pre-action absolute height [m]."""
    valid: torch.Tensor
    """(B, A, L) bool: cells valid before and after (supported deformation)."""
    deformation_m: torch.Tensor
    """(B, A, L) post - pre height [m], 0 where not valid."""
    action: torch.Tensor
    """(B, 8) executed action (``pbdata.schema.ACTION_NAMES``)."""
    transform: torch.Tensor
    """(B, 3) action-to-world transform (x_m, y_m, heading_rad)."""
    outcome: torch.Tensor
    """(B, 4) measured [V m3, F kN, q m3, R m3], 0 where unmeasured."""
    outcome_measured: torch.Tensor
    """(B, 4) bool: measured outcome channels."""
    present: torch.Tensor
    """(B,) bool: the row has an event at this step (rows without one are left unchanged)."""


class Prediction(NamedTuple):
    """A model's prediction; unpacks as ``delta_m, outcome = prediction``."""

    delta_m: torch.Tensor
    """(B, A, L) predicted terrain change [m]."""
    outcome: torch.Tensor
    """(B, 4) predicted [V m3, F kN, q m3, R m3]."""


def imagined_event(obs: Obs, action: torch.Tensor, pred: Prediction) -> Event:
    """The event a prediction implies: predicted deformation (on valid cells) and outcomes,
    all channels marked measured, detached (rollout exposure uses detached inputs)."""
    ones = torch.ones_like(pred.outcome, dtype=torch.bool)
    delta = torch.where(obs.valid, pred.delta_m, torch.zeros_like(pred.delta_m)).detach()
    return Event(obs.height_m, obs.valid, delta, action, obs.transform, pred.outcome.detach(), ones, ones[:, 0])


def stack_events(events: list[Event]) -> tuple[Event, torch.Tensor]:
    """K events of B rows as one Event of K*B rows (event-major) and their present mask (B, K)."""
    stacked = Event(*(torch.cat(ts, 0) for ts in zip(*events)))
    return stacked, torch.stack([e.present for e in events], 1)


def obs_from_batch(batch: Mapping[str, torch.Tensor]) -> Obs:
    """The current observation of a ``pbbench.data.to_torch`` batch."""
    return Obs(batch["height_m"], batch["valid"].bool(), batch["transform"].float())


def events_from_batch(batch: Mapping[str, torch.Tensor]) -> list[Event]:
    """The K chronological history events of a batch (keys ``hist_*``), oldest first.

    This is the single place where the event stream is built, so all four models receive
    identical event tensors.
    """
    K = batch["hist_mask"].shape[1]
    return [
        Event(
            batch["hist_height_m"][:, k],
            batch["hist_valid"][:, k].bool(),
            batch["hist_deformation_m"][:, k],
            batch["hist_action"][:, k],
            batch["hist_transform"][:, k].float(),
            batch["hist_outcome"][:, k],
            batch["hist_outcome_measured"][:, k].bool(),
            batch["hist_mask"][:, k].bool(),
        )
        for k in range(K)
    ]


# --------------------------------------------------------------------------- belief


@dataclasses.dataclass(frozen=True)
class Belief:
    """Predictive state of B parallel worlds; immutable (``write`` returns a new one)."""

    event_count: torch.Tensor
    """(B,) int64 events written (measured and imagined)."""
    imagined_count: torch.Tensor
    """(B,) int64 imagined events written (provenance of the state)."""
    memory: Mapping[str, torch.Tensor]
    """Model-specific memory tensors, each with the batch axis first."""
    world_height_m: torch.Tensor | None = None
    """(B, 1, W, W) accumulated world height [m]; None when not tracked (training)."""
    world_known: torch.Tensor | None = None
    """(B, 1, W, W) bool: cells whose height has been observed."""

    @property
    def batch_size(self) -> int:
        return int(self.event_count.shape[0])

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every tensor by name (``memory.*`` for memory entries)."""
        out = {"event_count": self.event_count, "imagined_count": self.imagined_count}
        if self.world_height_m is not None:
            out["world_height_m"], out["world_known"] = self.world_height_m, self.world_known
        out.update({f"memory.{k}": v for k, v in self.memory.items()})
        return out

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> Belief:
        """A new belief with ``fn`` applied to every tensor."""
        def opt(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else fn(t)

        return Belief(fn(self.event_count), fn(self.imagined_count), {k: fn(v) for k, v in self.memory.items()},
                      opt(self.world_height_m), opt(self.world_known))

    def clone(self) -> Belief:
        return self.map(torch.clone)

    def detach(self) -> Belief:
        return self.map(torch.Tensor.detach)

    def repeat_interleave(self, n: int) -> Belief:
        """Each row repeated n times (B*n rows): n candidates reading the same state."""
        return self.map(lambda t: t.repeat_interleave(n, dim=0))

    def select(self, rows: torch.Tensor) -> Belief:
        """Rows ``rows`` (index tensor) of this belief."""
        return self.map(lambda t: t[rows])

    def equal(self, other: Belief) -> bool:
        """True when every tensor is bit-for-bit equal."""
        a, b = self.tensors(), other.tensors()
        return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _where_rows(present: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """Row-wise select: ``new`` where present (B,), else ``old``."""
    return torch.where(present.reshape(-1, *([1] * (new.dim() - 1))), new, old)


def fifo_push(fifo: torch.Tensor, item: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """Append item (B, 1, ...) to a chronological FIFO (B, N, ...), dropping the oldest;
    rows without a present event keep their FIFO."""
    pushed = torch.cat([fifo[:, 1:], item], dim=1)
    return pushed if bool(present.all()) else _where_rows(present, pushed, fifo)


def render_obs(belief: Belief, transform: torch.Tensor) -> Obs:
    """Observation of the accumulated world height at a crop (observation-free rollout)."""
    if belief.world_height_m is None:
        raise ValueError("belief does not track world height; build it with init_belief(..., track_height=True)")
    h, inside = world.gather(belief.world_height_m, transform)
    known, _ = world.gather(belief.world_known, transform)
    return Obs(h[:, 0], known[:, 0] & inside, transform)


# --------------------------------------------------------------------------- configs


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Base of the model configs: dict round trip, unknown keys are errors."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> ModelConfig:
        d = dict(d or {})
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(fields)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
        for name, f in fields.items():  # nested configs arrive as dicts
            if isinstance(d.get(name), Mapping) and f.default_factory is not dataclasses.MISSING:
                d[name] = type(f.default_factory()).from_dict(d[name])
        return cls(**d)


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
            raise ValueError(f"width must be in [1, 512], got {self.width}")
        for name in ("gate_max", "spatial_bound_m", "response_bound_m", "outcome_bound"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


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
        from pbbench.models.local import pool_features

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


class ConvGRUCell(nn.Module):
    """3x3 convolutional GRU: h' = (1 - z) h + z tanh(W [x, r h])."""

    def __init__(self, in_channels: int, hidden: int):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 2 * hidden, 3, padding=1)
        self.candidate = nn.Conv2d(in_channels + hidden, hidden, 3, padding=1)
        channels_last(self)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """x (B, Cin, H, W), h (B, hidden, H, W) -> h' (B, hidden, H, W)."""
        xh = torch.cat([x, h], 1).contiguous(memory_format=torch.channels_last)
        z, r = torch.sigmoid(self.gates(xh)).chunk(2, dim=1)
        xrh = torch.cat([x, r * h], 1).contiguous(memory_format=torch.channels_last)
        return (1 - z) * h + z * torch.tanh(self.candidate(xrh))


# --------------------------------------------------------------------------- models


class WorldModel(nn.Module):
    """Base of all four models: the shared verbs around a local prior.

    Subclasses set ``name`` and ``config_class`` and override ``_init_memory``,
    ``_write_memory`` and ``_evidence`` (history models); optionally ``_write_memory_many``
    (batched writes) and ``static_reads`` / ``_encode_reads`` (cacheable reads).
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[ModelConfig]] = ModelConfig

    def __init__(self, prior: LocalPrior, config: ModelConfig):
        super().__init__()
        self.prior = prior
        self.config = config
        self.read_mode = "sparse"
        self._prior_frozen = False

    # ---- verbs
    def init_belief(self, batch_size: int, device: torch.device | str | None = None,
                    track_height: bool = True) -> Belief:
        """Empty-history belief of ``batch_size`` rows (world height tracked unless told)."""
        device = device if device is not None else self.prior.outcome_mean.device
        zeros = torch.zeros(batch_size, dtype=torch.int64, device=device)
        height = known = None
        if track_height:
            height = torch.zeros(batch_size, 1, world.W, world.W, device=device)
            known = torch.zeros(batch_size, 1, world.W, world.W, dtype=torch.bool, device=device)
        return Belief(zeros, zeros.clone(), self._init_memory(batch_size, torch.device(device)), height, known)

    def write(self, belief: Belief, event: Event, imagined: bool = False) -> Belief:
        """Belief after a completed event (measured, or imagined by ``imagine``); pure."""
        p = event.present
        height, known = belief.world_height_m, belief.world_known
        if height is not None:
            # observations refresh visible cells, deformation advances height additively (App. A.2)
            obs_mean, obs_sup = world.register(event.height_m[:, None], event.valid, event.transform)
            dH, dH_sup = world.register(event.deformation_m[:, None], event.valid, event.transform)
            new_h = torch.where(obs_sup, obs_mean, height) + dH
            height = _where_rows(p, new_h, height)
            known = _where_rows(p, known | obs_sup | dH_sup, known)
        memory = self._write_memory(belief.memory, event, belief.event_count)
        step = p.long()
        return Belief(belief.event_count + step, belief.imagined_count + step * int(imagined), memory, height, known)

    def predict(self, obs: Obs, action: torch.Tensor, belief: Belief,
                local: LocalOutput | None = None) -> Prediction:
        """Terrain change (B, A, L) [m] and outcomes (B, 4) for candidate ``action`` (B, 8).

        ``local`` may pass precomputed prior outputs for (obs, action) (frozen-prior training).
        """
        delta, outcome_norm = self.predict_normalised(obs, action, belief, local)[:2]
        return Prediction(delta, self.prior.denormalise(outcome_norm))

    def imagine(self, belief: Belief, obs: Obs, action: torch.Tensor) -> tuple[Prediction, Belief]:
        """Predict, then advance a copy of ``belief`` with the predicted (detached) event.

        The input belief is left unchanged; the returned one counts one imagined event.
        """
        pred = self.predict(obs, action, belief)
        return pred, self.write(belief, imagined_event(obs, action, pred), imagined=True)

    def predict_batch(self, batch: Mapping[str, torch.Tensor], local: LocalOutput | None = None) -> Prediction:
        """Prediction for a TransitionView batch: belief built by writing its hist_* events."""
        return self.predict(obs_from_batch(batch), batch["action"], self.belief_from_batch(batch), local)

    def write_events(self, belief: Belief, events: list[Event], imagined: bool = False) -> Belief:
        """Belief after writing ``events`` in order; the same as calling ``write`` on each, but
        models may batch the per-event work (``_write_memory_many``)."""
        if belief.world_height_m is not None or len(events) < 2:
            for event in events:
                belief = self.write(belief, event, imagined)
            return belief
        memory = self._write_memory_many(belief.memory, events, belief.event_count)
        n = sum(e.present.long() for e in events)
        return Belief(belief.event_count + n, belief.imagined_count + n * int(imagined), memory)

    def belief_from_batch(self, batch: Mapping[str, torch.Tensor], track_height: bool = False) -> Belief:
        """Empty belief plus every present history event of the batch, in order."""
        belief = self.init_belief(batch["height_m"].shape[0], batch["height_m"].device, track_height)
        return self.write_events(belief, events_from_batch(batch))

    # ---- internals shared by all models
    def local(self, obs: Obs, action: torch.Tensor) -> LocalOutput:
        """Local prior outputs; without gradient while the prior is frozen."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._prior_frozen):
            return self.prior(obs, action)

    def has_history(self, belief: Belief) -> torch.Tensor:
        """(B,) bool: rows whose belief holds at least one event (corrections enabled)."""
        return belief.event_count > 0

    def predict_normalised(self, obs: Obs, action: torch.Tensor, belief: Belief | None,
                           local: LocalOutput | None = None, reads: Mapping[str, torch.Tensor] | None = None
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Training-side predict: delta_m (B, A, L), outcome_norm (B, 4) and history features
        (B, 36) (None without history).

        ``local``: precomputed prior outputs; ``reads``: precomputed ``static_reads`` (then
        ``belief`` may be None). Both are optional caches of gradient-free work.
        """
        local = local if local is not None else self.local(obs, action)
        hist = reads["has_history"] if reads is not None else self.has_history(belief)
        if not bool(hist.any()):
            return local.delta_m, local.outcome_norm, None
        if reads is not None:
            z_map, z_vec = self._encode_reads(reads, obs, action, local)
        else:
            z_map, z_vec = self._evidence(obs, action, belief, local)
        res = self.residual(z_map, z_vec, local)
        delta, outcome = local.delta_m + res.delta_m, local.outcome_norm + res.outcome_norm
        if bool(hist.all()):
            return delta, outcome, res.features
        return (torch.where(hist[:, None, None], delta, local.delta_m),  # rows without history stay Local
                torch.where(hist[:, None], outcome, local.outcome_norm), torch.where(hist[:, None], res.features, 0.0))

    @property
    def learned_writes(self) -> bool:
        """Whether ``write`` has parameters (then training must track gradients through it)."""
        return bool(self.residual_parameters()) and not self.has_static_reads

    @property
    def has_static_reads(self) -> bool:
        """Whether ``static_reads`` returns tensors (reads without parameters)."""
        return False

    def static_reads(self, obs: Obs, belief: Belief) -> dict[str, torch.Tensor] | None:
        """Parameter-free reads of ``belief`` for queries at ``obs.transform`` (with key
        ``has_history`` (B,)), or None when reading involves parameters. Training caches
        them per record while the history is measured data."""
        return None

    def _encode_reads(self, reads: Mapping[str, torch.Tensor], obs: Obs, action: torch.Tensor,
                      local: LocalOutput) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError(f"{type(self).__name__} has no static reads")

    @property
    def history_feature_dim(self) -> int:
        """Width of the history part of ``decision_features``: 2 x residual width + 4."""
        residual = getattr(self, "residual", None)
        return 2 * (residual.width if residual is not None else ResidualConfig().width) + 4

    def decision_features(self, obs: Obs, action: torch.Tensor, belief: Belief) -> tuple[torch.Tensor, torch.Tensor]:
        """Frozen features for the decision head: local (B, 52) and history (B, 36).

        local = [prior pooled features (48), prior outcome (4, normalised)];
        history = [spatial- and response-branch crop means (16 + 16), outcome correction (4)],
        zero without history (and always for Local).
        """
        with torch.no_grad():
            local = self.local(obs, action)
            _, _, feats = self.predict_normalised(obs, action, belief, local)
            loc = torch.cat([local.pooled, local.outcome_norm], 1)
            if feats is None:
                feats = loc.new_zeros(loc.shape[0], self.history_feature_dim)
            return loc, feats

    def _init_memory(self, batch_size: int, device: torch.device) -> dict[str, torch.Tensor]:
        return {}

    def _write_memory(self, memory: Mapping[str, torch.Tensor], event: Event,
                      event_count: torch.Tensor) -> dict[str, torch.Tensor]:
        return dict(memory)

    def _write_memory_many(self, memory: Mapping[str, torch.Tensor], events: list[Event],
                           event_count: torch.Tensor) -> dict[str, torch.Tensor]:
        """Memory after several events; override to batch work across events."""
        for event in events:
            memory = self._write_memory(memory, event, event_count)
            event_count = event_count + event.present.long()
        return dict(memory)

    def _evidence(self, obs: Obs, action: torch.Tensor, belief: Belief,
                  local: LocalOutput) -> tuple[torch.Tensor, torch.Tensor]:
        """History evidence: spatial map z_S (B, A, L, C) (channels last) and response vector z_R (B, D)."""
        raise NotImplementedError

    # ---- training helpers
    def freeze_prior(self, frozen: bool = True) -> None:
        """Freeze (stage two) or release the local prior; frozen priors run without grad."""
        self._prior_frozen = frozen
        self.prior.requires_grad_(not frozen)
        self.prior.train(not frozen and self.training)

    def train(self, mode: bool = True) -> WorldModel:
        super().train(mode)
        if self._prior_frozen:
            self.prior.eval()
        return self

    def set_read_mode(self, mode: str) -> None:
        """'sparse' (TopK tiles) or 'dense' reads; only PileBelief distinguishes them."""
        if mode not in ("sparse", "dense"):
            raise ValueError(f"read mode must be 'sparse' or 'dense', got {mode!r}")
        self.read_mode = mode

    def residual_parameters(self) -> list[nn.Parameter]:
        """Parameters outside the local prior (what stage two trains)."""
        prior = {id(p) for p in self.prior.parameters()}
        return [p for p in self.parameters() if id(p) not in prior]

    def parameter_counts(self) -> dict[str, int]:
        """{'prior': n, 'history': n, 'total': n} trainable-or-frozen parameter counts."""
        prior = sum(p.numel() for p in self.prior.parameters())
        hist = sum(p.numel() for p in self.residual_parameters())
        return {"prior": prior, "history": hist, "total": prior + hist}


class HistoryModel(WorldModel):
    """Base of the three history models: adds the spatial and response correction branches."""

    def __init__(self, prior: LocalPrior, config: ModelConfig, residual: ResidualConfig,
                 spatial_channels: int, response_channels: int):
        super().__init__(prior, config)
        self.residual = ResidualHeads(spatial_channels, response_channels, prior.feature_channels, residual)


def rollout(model: WorldModel, belief: Belief, obs: Obs, actions: list[torch.Tensor],
            transforms: list[torch.Tensor], local_first: bool = True,
            corrupt: Callable[[Event], Event] | None = None) -> tuple[list[Prediction], Belief]:
    """Observation-free rollout (Sec. 4.4, App. A.4) from a measured belief.

    Step 1 reads ``obs``; later steps read the imagined world height at ``transforms[s]``
    (B, 3). With ``local_first`` step 1 uses the local prior and corrections start after
    the first imagined write (the paper's provenance switch). ``corrupt`` edits each imagined
    event before it is written (the rollout interventions of Fig. 4a). ``belief`` is not
    modified. Returns the S predictions and the final imagined belief.
    """
    preds = []
    for s, action in enumerate(actions):
        if s > 0:
            obs = render_obs(belief, transforms[s])
        empty = s == 0 and local_first  # step 1 from the local prior: read an empty history
        read = model.init_belief(belief.batch_size, track_height=False) if empty else belief
        pred = model.predict(obs, action, read)  # then write as ``imagine`` does, optionally corrupted
        event = imagined_event(obs, action, pred)
        belief = model.write(belief, corrupt(event) if corrupt is not None else event, imagined=True)
        preds.append(pred)
    return preds, belief
