"""Training of the four world models (paper Sec. 4.4, App. A.3) and their checkpoints.

Schedule (``TrainConfig`` defaults are the paper's):

1. local prior: AdamW 8e-4, 35 epochs, batch 64;
2. residual stage (each history model): frozen prior, AdamW 6e-4, 50 epochs, eight matched
   groups per update, dense and sparse reads alternating update by update;
3. rollout stage: 18 epochs at 1.5e-4 where the latest history event of every target is
   replaced by the model's own detached prediction of it (predicted deformation and
   outcomes enter the belief as they do in an imagined rollout).

Weight decay 1e-4, gradient-norm clip 5, identical budgets for every history model.
Loss ``L = L_dH + L_r + 4 L_matched``: L_dH is the valid-pixel L1 of terrain change / 0.08
m; L_r the smooth-L1 of normalised outcomes over measured channels; L_matched the same two
terms on predictions and targets centred within each matched group (identical current
crop and action) present in the batch.

While the prior is frozen its outputs, and PileBelief's parameter-free evidence reads of
measured histories, are computed once per record and reused every epoch (``Cache``).
Seeds come from ``TrainConfig.seed`` only, through ``derive_seed``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

import pbbench
from pbbench.data import to_torch
from pbbench.features import DELTA_SCALE_M, JOINT_SCALES
from pbbench.models import HISTORY_MODELS, MODELS, build_model
from pbbench.models.base import Belief, Event, Obs, WorldModel, events_from_batch, obs_from_batch
from pbbench.models.local import LocalConfig, LocalModel, LocalOutput, LocalPrior
from pbbench.protocols.metrics import joint_error
from pbdata.dataset import TransitionView

CHECKPOINT_FORMAT = "pbbench-checkpoint/1"
OUTCOME_NORMS = ("train", "joint", "fixed")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run of the world models; saved inside every checkpoint."""

    seed: int = 0
    """The only seed: model initialisation and batch order derive from it (``derive_seed``)."""
    device: str = "cpu"
    """Torch device, "cpu" or "cuda[:n]"."""
    num_threads: int = 1
    """CPU threads for torch (0 keeps torch's default). One thread is the fastest choice on a
    shared 2-core machine: with both cores busy, two OpenMP threads run up to 10x slower."""
    deterministic: bool = True
    """Ask torch for deterministic algorithms (``torch.use_deterministic_algorithms``)."""
    models: tuple[str, ...] = tuple(MODELS)
    """Models to train; history models need "local" (their frozen prior) trained first."""
    model_configs: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    """Per-model config overrides, e.g. {"pilebelief": {"recursive": True}}."""
    outcome_norm: str = "train"
    """Outcome normalisation: "train" (training-split mean/std), "joint" (J scales c, mean 0) or
    "fixed" (``outcome_scales``, mean 0; the MPM protocol's MAE scales)."""
    outcome_scales: tuple[float, float, float, float] = (1.5, 100.0, 0.5, 0.5)
    """Outcome scales [V m3, F kN, q m3, R m3] of outcome_norm "fixed"."""
    height_loss_scale_m: float = 0.08
    """Divisor of the height L1 loss [m] (0.08 m = the J scale; MPM: 0.1 m)."""
    local_epochs: int = 35
    """Stage one epochs (local prior)."""
    local_lr: float = 8e-4
    """Stage one AdamW learning rate."""
    batch_size: int = 64
    """Stage one batch size [records]."""
    residual_epochs: int = 50
    """Stage two epochs (frozen prior, residual branches)."""
    residual_lr: float = 6e-4
    """Stage two AdamW learning rate."""
    groups_per_update: int = 8
    """Matched groups per stage-two/three update; unmatched records are spread over the updates."""
    rollout_epochs: int = 18
    """Stage three epochs with detached predicted inputs."""
    rollout_lr: float = 1.5e-4
    """Stage three AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay (all stages)."""
    grad_clip: float = 5.0
    """Gradient-norm clip (all stages)."""
    matched_weight: float = 4.0
    """Weight of the matched-group loss."""
    smooth_l1_beta: float = 1.0
    """Transition point of the smooth-L1 outcome loss [normalised units]."""
    epoch_scale: float = 1.0
    """Multiplies every stage's epochs (at least one each) for smoke runs, e.g. 0.05."""
    cache: bool = True
    """Reuse frozen-prior outputs and parameter-free reads across epochs (same results, faster)."""
    log_every: int = 0
    """Print a line every this many epochs (0: quiet)."""

    def __post_init__(self) -> None:
        unknown = [m for m in self.models if m not in MODELS]
        if unknown:
            raise ValueError(f"models must be among {sorted(MODELS)}, got {unknown}")
        bad = set(self.model_configs) - set(MODELS)
        if bad:
            raise ValueError(f"model_configs keys must be model names, got {sorted(bad)}")
        if self.outcome_norm not in OUTCOME_NORMS:
            raise ValueError(f"outcome_norm must be one of {OUTCOME_NORMS}, got {self.outcome_norm!r}")
        for name in ("local_epochs", "residual_epochs", "rollout_epochs", "num_threads", "log_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("batch_size", "groups_per_update"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if len(self.outcome_scales) != 4 or not all(c > 0 for c in self.outcome_scales):
            raise ValueError(f"outcome_scales must be 4 positive scales, got {self.outcome_scales}")
        for name in ("local_lr", "residual_lr", "rollout_lr", "grad_clip", "epoch_scale", "smooth_l1_beta",
                     "height_loss_scale_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.matched_weight < 0:
            raise ValueError(f"weight_decay and matched_weight must be >= 0, got {self.weight_decay}, {self.matched_weight}")

    def epochs(self, stage: str) -> int:
        """Epochs of stage "local" | "residual" | "rollout" after ``epoch_scale``."""
        n = getattr(self, f"{stage}_epochs")
        return 0 if n == 0 else max(1, int(round(n * self.epoch_scale)))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["models"] = list(self.models)
        d["model_configs"] = {k: dict(v) for k, v in self.model_configs.items()}
        return d

    def key_dict(self) -> dict[str, Any]:
        """``to_dict`` for cache keys: fields added after results were first cached are left
        out while they hold their defaults (the computation is then the one those results
        made), so growing the config does not invalidate finished checkpoints and results."""
        d = self.to_dict()
        for name in KEY_OPTIONAL_FIELDS:
            if d[name] == _DEFAULTS[name]:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"TrainConfig: unknown keys {sorted(unknown)}")
        d = dict(d)
        if "models" in d:
            d["models"] = tuple(d["models"])
        if "outcome_scales" in d:
            d["outcome_scales"] = tuple(d["outcome_scales"])
        return cls(**d)


KEY_OPTIONAL_FIELDS = ("outcome_scales", "height_loss_scale_m")  # added with the MPM protocol (issue 7)
_DEFAULTS = {f: TrainConfig().to_dict()[f] for f in KEY_OPTIONAL_FIELDS}


# --------------------------------------------------------------------------- seeds


def derive_seed(seed: int, *names: object) -> int:
    """A stable 31-bit seed for (seed, names...), e.g. derive_seed(0, "pilebelief", "init")."""
    return zlib.crc32(json.dumps([seed, *map(str, names)]).encode()) & 0x7FFFFFFF


def configure_torch(cfg: TrainConfig) -> None:
    """Threads and determinism, from the config (seeds are set where models are built)."""
    if cfg.deterministic:  # deterministic cuBLAS; read at the first cuBLAS call, so set it before
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", pbbench.CUBLAS_WORKSPACE_CONFIG)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.use_deterministic_algorithms(cfg.deterministic, warn_only=True)


def seeded_model(name: str, cfg: TrainConfig, prior: LocalPrior | None = None) -> WorldModel:
    """Build ``name`` with parameters initialised from ``derive_seed(cfg.seed, name, "init")``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(cfg.seed, name, "init"))
        model = build_model(name, prior, cfg.model_configs.get(name))
    return model.to(cfg.device)


# --------------------------------------------------------------------------- data


class TensorData:
    """A TransitionView held as tensors: every batch key as an (N, ...) tensor on a device."""

    def __init__(self, tensors: Mapping[str, torch.Tensor]):
        self.tensors = dict(tensors)
        self.n = int(next(iter(self.tensors.values())).shape[0])

    @classmethod
    def from_view(cls, view: TransitionView, device: str | torch.device = "cpu", chunk: int = 256) -> TensorData:
        parts = [to_torch(view.batch(np.arange(i, min(i + chunk, len(view)))), device) for i in range(0, len(view), chunk)]
        return cls({k: torch.cat([p[k] for p in parts]) for k in parts[0]})

    def __len__(self) -> int:
        return self.n

    def rows(self, idx: np.ndarray | torch.Tensor) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(idx, device=self.tensors["height_m"].device)
        return {k: v[idx] for k, v in self.tensors.items()}

    def outcome_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std (4,) of measured target outcomes (training-split normalisation)."""
        y, m = self.tensors["target_outcome"].double(), self.tensors["target_outcome_measured"].double()
        n = m.sum(0).clamp_min(1)
        mean = (y * m).sum(0) / n
        std = (((y - mean) ** 2 * m).sum(0) / n).sqrt()
        std = torch.where((std > 0) & (m.sum(0) > 1), std, torch.tensor(JOINT_SCALES, dtype=std.dtype, device=std.device))
        return mean.float().cpu(), std.float().cpu()


def group_batches(matched_group: np.ndarray, groups_per_update: int, rng: np.random.Generator,
                  batch_size: int = 64) -> list[np.ndarray]:
    """Shuffled row batches of ``groups_per_update`` whole matched groups each (App. A.3).

    Unmatched rows (group -1) are spread evenly over those batches, so an epoch still visits
    every row once; without any matched group, batches of ``batch_size`` rows.
    """
    g = np.asarray(matched_group)
    single = np.flatnonzero(g < 0)
    keys = np.unique(g[g >= 0])
    if len(keys) == 0:
        return record_batches(len(g), batch_size, rng)
    members = {k: np.flatnonzero(g == k) for k in keys}
    order = rng.permutation(keys)
    n = -(-len(keys) // groups_per_update)
    extra = np.array_split(rng.permutation(single), n)
    return [np.concatenate([*(members[k] for k in order[i * groups_per_update : (i + 1) * groups_per_update]), extra[i]])
            for i in range(n)]


def record_batches(n: int, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Shuffled row batches of ``batch_size``."""
    order = rng.permutation(n)
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]


# --------------------------------------------------------------------------- losses


def _height_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
               scale_m: float = DELTA_SCALE_M) -> torch.Tensor:
    v = valid.to(pred.dtype)
    return ((pred - target).abs() * v).sum() / v.sum().clamp_min(1) / scale_m


def _outcome_l1(pred: torch.Tensor, target: torch.Tensor, measured: torch.Tensor, beta: float) -> torch.Tensor:
    m = measured.to(pred.dtype)
    return (F.smooth_l1_loss(pred, target, reduction="none", beta=beta) * m).sum() / m.sum().clamp_min(1)


def matched_loss(delta_m: torch.Tensor, outcome_norm: torch.Tensor, target_delta_m: torch.Tensor,
                 target_norm: torch.Tensor, valid: torch.Tensor, measured: torch.Tensor,
                 matched_group: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Height and outcome losses of predictions and targets centred within matched groups.

    Groups are rows sharing ``matched_group`` >= 0 with at least two members in the batch;
    centring is per pixel over members valid there (per channel over measured members).
    """
    g = matched_group
    same = (g[:, None] == g[None, :]) & (g[:, None] >= 0)  # (B, B)
    in_group = same.sum(1) >= 2
    if not bool(in_group.any()):
        return delta_m.new_zeros(())
    S = (same & in_group[:, None] & in_group[None, :]).to(delta_m.dtype)  # (B, B) membership

    def centre(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:  # x, w: (B, D)
        mean = (S @ (x * w)) / (S @ w).clamp_min(1)
        return x - mean

    B = delta_m.shape[0]
    v = (valid & in_group[:, None, None]).reshape(B, -1).to(delta_m.dtype)
    m = (measured & in_group[:, None]).to(delta_m.dtype)
    dh = _height_l1(centre(delta_m.reshape(B, -1), v), centre(target_delta_m.reshape(B, -1), v), v > 0)
    dr = _outcome_l1(centre(outcome_norm, m), centre(target_norm, m), m > 0, beta)
    return dh + dr


def loss_terms(delta_m: torch.Tensor, outcome_norm: torch.Tensor, batch: Mapping[str, torch.Tensor],
               prior: LocalPrior, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """{'total', 'height', 'outcome', 'matched'} for predictions delta_m (B, A, L), outcome_norm (B, 4)."""
    target = prior.normalise(batch["target_outcome"])
    valid, measured = batch["target_valid"].bool(), batch["target_outcome_measured"].bool()
    h = _height_l1(delta_m, batch["target_delta_m"], valid, cfg.height_loss_scale_m)
    r = _outcome_l1(outcome_norm, target, measured, cfg.smooth_l1_beta)
    m = matched_loss(delta_m, outcome_norm, batch["target_delta_m"], target, valid, measured,
                     batch["matched_group"], cfg.smooth_l1_beta) if cfg.matched_weight > 0 else h.new_zeros(())
    return {"total": h + r + cfg.matched_weight * m, "height": h, "outcome": r, "matched": m}


# --------------------------------------------------------------------------- caches


class Cache:
    """Per-row tensors of gradient-free work: frozen-prior outputs and static reads.

    ``local``: LocalOutput fields (N, ...) of each target; ``last_local``: of each target's
    latest history event (rollout stage); ``reads[mode]``: the model's ``static_reads`` of
    the measured history for read mode "dense" / "sparse".
    """

    def __init__(self, model: WorldModel, data: TensorData, chunk: int = 128, reads: bool = True):
        self.local, self.last_local, self.reads = {}, {}, {}
        parts: dict[str, list] = {"local": [], "last_local": [], "dense": [], "sparse": []}
        mode = model.read_mode
        with torch.no_grad():
            for i in range(0, len(data), chunk):
                batch = data.rows(np.arange(i, min(i + chunk, len(data))))
                obs = obs_from_batch(batch)
                parts["local"].append(model.local(obs, batch["action"]))
                last = _last_event(batch)
                parts["last_local"].append(model.local(Obs(last.height_m, last.valid, last.transform), last.action))
                if reads and model.has_static_reads:
                    belief = model.belief_from_batch(batch)
                    for m in ("dense", "sparse"):
                        model.set_read_mode(m)
                        parts[m].append(model.static_reads(obs, belief))
        model.set_read_mode(mode)
        self.local = {f: torch.cat([getattr(p, f) for p in parts["local"]]) for f in LocalOutput._fields}
        self.last_local = {f: torch.cat([getattr(p, f) for p in parts["last_local"]]) for f in LocalOutput._fields}
        for m in ("dense", "sparse"):
            if parts[m] and parts[m][0] is not None:
                self.reads[m] = {k: torch.cat([p[k] for p in parts[m]]) for k in parts[m][0]}

    @staticmethod
    def _take(d: Mapping[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v[idx] for k, v in d.items()}

    def local_rows(self, idx: torch.Tensor, last: bool = False) -> LocalOutput:
        return LocalOutput(**self._take(self.last_local if last else self.local, idx))

    def read_rows(self, idx: torch.Tensor, mode: str) -> dict[str, torch.Tensor] | None:
        return self._take(self.reads[mode], idx) if mode in self.reads else None


def _last_event(batch: Mapping[str, torch.Tensor]) -> Event:
    """Each row's latest present history event (B rows; slot 0 for rows without history)."""
    mask = batch["hist_mask"].bool()
    last = (mask.long().cumsum(1).argmax(1)).clamp_min(0)  # index of the last present slot
    rows = torch.arange(mask.shape[0], device=mask.device)
    ev = events_from_batch(batch)
    stack = [torch.stack([getattr(e, f) for e in ev], 1)[rows, last] for f in Event._fields]
    return Event(*stack)


# --------------------------------------------------------------------------- steps


def _optimise(loss: torch.Tensor, params: Sequence[torch.nn.Parameter], opt: torch.optim.Optimizer,
              cfg: TrainConfig) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    opt.step()


def local_step(model: WorldModel, batch: Mapping[str, torch.Tensor], opt: torch.optim.Optimizer,
               cfg: TrainConfig) -> dict[str, float]:
    """One stage-one update of the local prior on ``batch``."""
    out = model.prior(obs_from_batch(batch), batch["action"])
    terms = loss_terms(out.delta_m, out.outcome_norm, batch, model.prior, cfg)
    _optimise(terms["total"], list(model.prior.parameters()), opt, cfg)
    return {k: float(v.detach()) for k, v in terms.items()}


def residual_step(model: WorldModel, batch: Mapping[str, torch.Tensor], opt: torch.optim.Optimizer,
                  cfg: TrainConfig, local: LocalOutput | None = None,
                  reads: Mapping[str, torch.Tensor] | None = None) -> dict[str, float]:
    """One stage-two update (frozen prior) on measured histories; caches optional."""
    obs = obs_from_batch(batch)
    belief = None if reads is not None else model.belief_from_batch(batch)
    delta, outcome_norm, _ = model.predict_normalised(obs, batch["action"], belief, local, reads)
    terms = loss_terms(delta, outcome_norm, batch, model.prior, cfg)
    _optimise(terms["total"], model.residual_parameters(), opt, cfg)
    return {k: float(v.detach()) for k, v in terms.items()}


def exposed_events(model: WorldModel, batch: Mapping[str, torch.Tensor],
                   last_local: LocalOutput | None = None) -> tuple[list[Event], Belief]:
    """History events with each row's latest event replaced by the model's detached
    prediction of it from the earlier events (predicted dH on valid cells, outcomes all
    marked measured), as an imagined rollout would have written it.

    last_local: optional cached prior outputs (B, ...) of each row's latest event.
    Returns the events and the gradient-free belief after writing all of them (for models
    whose writes have parameters only as far as the predictions needed it).
    """
    events = events_from_batch(batch)
    mask = batch["hist_mask"].bool()
    last = mask.long().cumsum(1).argmax(1)  # (B,) slot of the latest event
    has = mask.any(1)
    out = list(events)
    with torch.no_grad():
        belief = model.init_belief(mask.shape[0], mask.device, track_height=False)
        for k, ev in enumerate(events):
            rows = torch.nonzero(has & (last == k))[:, 0]
            if len(rows):  # predict only the rows whose latest event this is
                every = len(rows) == len(last)  # then skip selecting: it would copy the world maps
                sub = ev if every else Event(*(t[rows] for t in ev))
                local = last_local
                if last_local is not None and not every:
                    local = LocalOutput(*(t[rows] for t in last_local))
                delta, outcome_norm, _ = model.predict_normalised(
                    Obs(sub.height_m, sub.valid, sub.transform), sub.action, belief if every else belief.select(rows), local)
                d, o, m = ev.deformation_m.clone(), ev.outcome.clone(), ev.outcome_measured.clone()
                d[rows] = torch.where(sub.valid, delta, torch.zeros_like(delta))
                o[rows] = model.prior.denormalise(outcome_norm)
                m[rows] = True
                out[k] = ev._replace(deformation_m=d, outcome=o, outcome_measured=m)
            # rows whose latest event is k never read this belief again, so writing the
            # replaced event serves both the later predictions and the final belief
            if bool((last > k).any()) or not model.learned_writes:
                belief = model.write(belief, out[k])
    return out, belief


def rollout_step(model: WorldModel, batch: Mapping[str, torch.Tensor], opt: torch.optim.Optimizer,
                 cfg: TrainConfig, local: LocalOutput | None = None,
                 last_local: LocalOutput | None = None) -> dict[str, float]:
    """One stage-three update: the latest history event is the model's own detached prediction."""
    events, belief = exposed_events(model, batch, last_local)
    if model.learned_writes:  # the history encoding needs gradients: write again, tracked
        belief = model.init_belief(batch["height_m"].shape[0], batch["height_m"].device, track_height=False)
        belief = model.write_events(belief, events)
    delta, outcome_norm, _ = model.predict_normalised(obs_from_batch(batch), batch["action"], belief, local)
    terms = loss_terms(delta, outcome_norm, batch, model.prior, cfg)
    _optimise(terms["total"], model.residual_parameters(), opt, cfg)
    return {k: float(v.detach()) for k, v in terms.items()}


# --------------------------------------------------------------------------- loops


def adamw(params: Sequence[torch.nn.Parameter], lr: float, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with the run's weight decay; the fused kernel (5x faster steps for many small tensors)."""
    return torch.optim.AdamW(list(params), lr=lr, weight_decay=cfg.weight_decay, fused=True)


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} if rows else {}


def _log(cfg: TrainConfig, name: str, stage: str, epoch: int, n: int, terms: dict[str, float], t0: float) -> None:
    if cfg.log_every and ((epoch + 1) % cfg.log_every == 0 or epoch + 1 == n):
        print(f"{name:<12} {stage:<8} epoch {epoch + 1:>3}/{n}  loss {terms['total']:.4f}  "
              f"(dH {terms['height']:.4f}  r {terms['outcome']:.4f}  matched {terms['matched']:.4f})  "
              f"{time.perf_counter() - t0:.0f} s", flush=True)


def train_local(data: TensorData, cfg: TrainConfig) -> tuple[LocalModel, list[dict[str, float]]]:
    """Stage one: a fresh local prior trained on ``data``; returns the Local model and epoch losses."""
    model = seeded_model("local", cfg)
    if cfg.outcome_norm == "train":
        model.prior.set_outcome_normalisation(*data.outcome_stats())
    elif cfg.outcome_norm == "fixed":
        model.prior.set_outcome_normalisation(torch.zeros(4), torch.tensor(cfg.outcome_scales))
    model.train()
    opt = adamw(model.prior.parameters(), cfg.local_lr, cfg)
    rng = np.random.default_rng(derive_seed(cfg.seed, "local", "batches"))
    history, n, t0 = [], cfg.epochs("local"), time.perf_counter()
    for epoch in range(n):
        rows = [local_step(model, data.rows(b), opt, cfg) for b in record_batches(len(data), cfg.batch_size, rng)]
        history.append(_mean(rows))
        _log(cfg, "local", "local", epoch, n, history[-1], t0)
    model.eval()
    return model, history


def train_history(name: str, prior: LocalPrior, data: TensorData,
                  cfg: TrainConfig) -> tuple[WorldModel, list[dict[str, float]]]:
    """Stages two and three for history model ``name`` around a copy of the frozen ``prior``."""
    model = seeded_model(name, cfg, prior)
    model.freeze_prior()
    model.train()
    params = model.residual_parameters()
    groups = data.tensors["matched_group"].cpu().numpy()
    cache = Cache(model, data) if cfg.cache else None
    history, t0 = [], time.perf_counter()

    opt = adamw(params, cfg.residual_lr, cfg)
    rng = np.random.default_rng(derive_seed(cfg.seed, name, "residual"))
    n = cfg.epochs("residual")
    for epoch in range(n):
        rows = []
        for i, b in enumerate(group_batches(groups, cfg.groups_per_update, rng, cfg.batch_size)):
            mode = ("dense", "sparse")[i % 2]  # alternating reads of the same evidence (App. A.3)
            model.set_read_mode(mode)
            idx = torch.as_tensor(b, device=cfg.device)
            local = cache.local_rows(idx) if cache else None
            reads = cache.read_rows(idx, mode) if cache else None
            rows.append(residual_step(model, data.rows(idx), opt, cfg, local, reads))
        history.append(_mean(rows))
        _log(cfg, name, "residual", epoch, n, history[-1], t0)

    model.set_read_mode("sparse")
    opt = adamw(params, cfg.rollout_lr, cfg)
    rng = np.random.default_rng(derive_seed(cfg.seed, name, "rollout"))
    n = cfg.epochs("rollout")
    for epoch in range(n):
        rows = []
        for b in group_batches(groups, cfg.groups_per_update, rng, cfg.batch_size):
            idx = torch.as_tensor(b, device=cfg.device)
            local = cache.local_rows(idx) if cache else None
            last = cache.local_rows(idx, last=True) if cache else None
            rows.append(rollout_step(model, data.rows(idx), opt, cfg, local, last))
        history.append(_mean(rows))
        _log(cfg, name, "rollout", epoch, n, history[-1], t0)
    model.eval()
    return model, history


def train_models(cfg: TrainConfig, train: TransitionView | TensorData,
                 out_dir: str | Path | None = None) -> dict[str, WorldModel]:
    """Train ``cfg.models`` on ``train`` (the local prior first); save checkpoints under
    ``out_dir/<model>/seed<seed>/model.pt`` when given. Returns the trained models."""
    configure_torch(cfg)
    data = train if isinstance(train, TensorData) else TensorData.from_view(train, cfg.device)
    local, hist = train_local(data, cfg)
    models: dict[str, WorldModel] = {"local": local}
    logs = {"local": hist}
    for name in cfg.models:
        if name in HISTORY_MODELS:
            models[name], logs[name] = train_history(name, local.prior, data, cfg)
    if out_dir is not None:
        for name in cfg.models:
            save_checkpoint(Path(out_dir) / name / f"seed{cfg.seed}" / "model.pt", models[name], cfg,
                            {"losses": logs[name], "train_records": len(data)})
    return {n: models[n] for n in cfg.models}


@torch.no_grad()
def evaluate(model: WorldModel, data: TensorData, cfg: TrainConfig | None = None,
             batch_size: int = 128) -> dict[str, float]:
    """Mean loss terms, height MAE [m], outcome MAEs [V m3, F kN, q m3, R m3] and J on ``data``."""
    cfg = cfg or TrainConfig()
    was = model.training
    model.eval()
    sums: dict[str, float] = {}
    err_h = n_h = 0.0
    err_r, n_r = torch.zeros(4), torch.zeros(4)
    for i in range(0, len(data), batch_size):
        batch = data.rows(np.arange(i, min(i + batch_size, len(data))))
        delta, outcome_norm, _ = model.predict_normalised(obs_from_batch(batch), batch["action"],
                                                          model.belief_from_batch(batch))
        w = batch["hist_mask"].shape[0]
        for k, v in loss_terms(delta, outcome_norm, batch, model.prior, cfg).items():
            sums[k] = sums.get(k, 0.0) + float(v) * w
        v = batch["target_valid"].float()
        err_h += float(((delta - batch["target_delta_m"]).abs() * v).sum())
        n_h += float(v.sum())
        m = batch["target_outcome_measured"].float()
        err_r += (((model.prior.denormalise(outcome_norm) - batch["target_outcome"]).abs()) * m).sum(0).cpu()
        n_r += m.sum(0).cpu()
    model.train(was)
    out = {f"loss_{k}": v / len(data) for k, v in sums.items()}
    e_h, e_r = err_h / max(n_h, 1), (err_r / n_r.clamp_min(1)).tolist()
    out.update({"height_mae_m": e_h, **{f"{n}_mae": e for n, e in zip(("V", "F", "q", "R"), e_r)}})
    out["J"] = joint_error(e_h, e_r)
    return out


# --------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: str | Path, model: WorldModel, cfg: TrainConfig | None = None,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write model weights with everything needed to rebuild it (nanoGPT style)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": model.name,
        "model_config": model.config.to_dict(),
        "prior_config": model.prior.config.to_dict(),
        "train_config": cfg.to_dict() if cfg is not None else None,
        "state_dict": model.state_dict(),
        "extra": dict(extra or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[WorldModel, dict[str, Any]]:
    """Rebuild a model from ``save_checkpoint`` output; returns (model in eval mode, payload)."""
    payload = torch.load(Path(path), map_location=device, weights_only=False)
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} file (format {payload.get('format')!r})")
    prior = LocalPrior(LocalConfig.from_dict(payload["prior_config"]))
    model = build_model(payload["model"], prior, payload["model_config"], copy_prior=False)
    model.load_state_dict(payload["state_dict"], strict=True)
    if payload["model"] in HISTORY_MODELS:
        model.freeze_prior()
    return model.to(device).eval(), payload
