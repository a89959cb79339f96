"""The shared verbs of every world model, the history-model base and observation-free rollout.

Shape letters: B batch, K history events, A = 33 and L = 25 crop samples, W = 120 world
cells per side.

Every model wraps one local prior (``pbbench.models.local``) and reads and writes an
immutable ``Belief`` (``pbbench.models.types``). Verbs (one small set for all four models,
looked up by name in ``pbbench.models``)::

    belief = model.init_belief(B)                      # empty history
    belief = model.write(belief, event)                # completed (measured) event
    delta_m, outcome = model.predict(obs, action, belief)   # (B, A, L) [m], (B, 4) [V, F, q, R]
    prediction, imagined = model.imagine(belief, obs, action)
    prediction = model.predict_batch(batch)            # belief built from a batch's hist_* tensors

Every candidate action at a decision step reads the same pre-action belief. ``LocalModel``
is the prior alone; ``HistoryModel`` adds the gated correction heads
(``pbbench.models.heads``). An empty history disables both correction branches, so a
history model's prediction equals the local prior bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import ClassVar

import torch
from torch import nn

from pbbench.errors import ConfigError
from pbbench.models import world_grid
from pbbench.models.heads import ResidualConfig, ResidualHeads
from pbbench.models.local import LocalConfig, LocalOutput, LocalPrior
from pbbench.models.types import (
    Belief,
    Event,
    ModelConfig,
    Obs,
    Prediction,
    events_from_batch,
    imagined_event,
    obs_from_batch,
    render_obs,
    where_rows,
)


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
            height = torch.zeros(batch_size, 1, world_grid.W, world_grid.W, device=device)
            known = torch.zeros(batch_size, 1, world_grid.W, world_grid.W, dtype=torch.bool, device=device)
        return Belief(zeros, zeros.clone(), self._init_memory(batch_size, torch.device(device)), height, known)

    def write(self, belief: Belief, event: Event, imagined: bool = False) -> Belief:
        """Belief after a completed event (measured, or imagined by ``imagine``); pure."""
        p = event.present
        height, known = belief.world_height_m, belief.world_known
        if height is not None:
            # observations refresh visible cells, deformation advances height additively (App. A.2)
            obs_mean, obs_sup = world_grid.register(event.height_m[:, None], event.valid, event.transform)
            dH, dH_sup = world_grid.register(event.deformation_m[:, None], event.valid, event.transform)
            new_h = torch.where(obs_sup, obs_mean, height) + dH
            height = where_rows(p, new_h, height)
            known = where_rows(p, known | obs_sup | dH_sup, known)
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

    @property
    def has_event_reads(self) -> bool:
        """Whether ``event_reads`` returns tensors (the parameter-free part of learned writes)."""
        return False

    def event_reads(self, obs: Obs, events: list[Event]) -> dict[str, torch.Tensor] | None:
        """Like ``static_reads`` for a model whose writes have parameters: the reads and the
        parameter-free per-event work of writing measured ``events``, which ``_encode_reads``
        completes; None when the model has none. Training caches them per record."""
        return None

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
            raise ConfigError(f"read mode must be 'sparse' or 'dense', got {mode!r}")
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


class LocalModel(WorldModel):
    """Local: the prior alone; its belief carries only the world height (for rollouts)."""

    name = "local"
    config_class = LocalConfig

    def __init__(self, prior: LocalPrior | None = None, config: LocalConfig | None = None):
        prior = prior or LocalPrior(config)
        super().__init__(prior, prior.config)  # Local's config is its prior's

    def has_history(self, belief: Belief) -> torch.Tensor:
        return torch.zeros_like(belief.event_count, dtype=torch.bool)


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
