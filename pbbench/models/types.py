"""Data types shared by every world model: inputs, predictions, the belief and the config base.

Shape letters: B batch, K history events, A = 33 and L = 25 crop samples, W = 120 world
cells per side.

Belief (paper Sec. 3, App. A.4). A ``Belief`` is an immutable bundle of tensors: the
accumulated world height (refreshed by observations, advanced by deformation), counters,
and the model's own memory. ``WorldModel.write`` returns a new belief and never modifies
its input, so the *measured* belief changes only when the caller replaces it after an
executed action, and ``imagine`` advances a copy with the predicted consequences.

``obs_from_batch`` and ``events_from_batch`` turn a ``pbbench.data.to_torch`` batch into
these types; they are the single place where the event stream is built.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import torch

from pbbench.config import Config
from pbbench.errors import DataError
from pbbench.models import world_grid
from pbdata.config import from_dict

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


def where_rows(present: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """Row-wise select: ``new`` where present (B,), else ``old``."""
    return torch.where(present.reshape(-1, *([1] * (new.dim() - 1))), new, old)


def fifo_push(fifo: torch.Tensor, item: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """Append item (B, 1, ...) to a chronological FIFO (B, N, ...), dropping the oldest;
    rows without a present event keep their FIFO."""
    pushed = torch.cat([fifo[:, 1:], item], dim=1)
    return pushed if bool(present.all()) else where_rows(present, pushed, fifo)


def render_obs(belief: Belief, transform: torch.Tensor) -> Obs:
    """Observation of the accumulated world height at a crop (observation-free rollout)."""
    if belief.world_height_m is None:
        raise DataError("belief does not track world height; build it with init_belief(..., track_height=True)")
    h, inside = world_grid.gather(belief.world_height_m, transform)
    known, _ = world_grid.gather(belief.world_known, transform)
    return Obs(h[:, 0], known[:, 0] & inside, transform)


# --------------------------------------------------------------------------- configs


@dataclasses.dataclass(frozen=True)
class ModelConfig(Config):
    """Base of the model configs: dict round trip (``pbdata.config.Config``), unknown keys are errors."""

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> ModelConfig:
        """``Config.from_dict``; None is the default config."""
        return from_dict(cls, d or {})
