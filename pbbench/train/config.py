"""The training config, its cache key and the seeds (paper App. A.3 budgets as defaults).

``TrainConfig`` is saved inside every checkpoint and hashed into every checkpoint and
result cache key (``key_dict``; a plug-in model adds its package identity there);
``derive_seed`` turns its one seed into the seed of each initialisation and batch order.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zlib
from collections.abc import Mapping
from typing import Any

import torch

import pbbench
from pbbench.config import Config
from pbbench.errors import ConfigError
from pbbench.models import MODELS, LocalPrior, WorldModel, build_model, canonical_name, is_plugin, plugin_identity

OUTCOME_NORMS = ("train", "joint", "fixed")


@dataclasses.dataclass(frozen=True)
class TrainConfig(Config):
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
    """Models to train; history models need "local" (their frozen prior) trained first. Besides the
    built-in names, a plug-in's entry-point name or "module:Class" value (``pbbench.models.plugins``),
    kept as its entry-point name."""
    model_configs: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    """Per-model config overrides, e.g. {"pilebelief": {"recursive": True}}; keys as in ``models``."""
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
    ddp_world_size: int = 1
    """Processes of a DistributedDataParallel run (``torchrun``, pbbench.train.ddp), each holding its
    own shard of the training records and its members of every batch; 1: one process. The weights equal a one-process run's up to float
    summation order, not bit for bit, so a value above 1 enters the cache keys."""
    cache: bool = True
    """Reuse frozen-prior outputs and parameter-free reads across epochs (same results, faster)."""
    log_every: int = 0
    """Print a line every this many epochs (0: quiet)."""

    def __post_init__(self) -> None:
        names = tuple(canonical_name(m) for m in self.models)  # built-in names map to themselves
        if names != tuple(self.models):
            object.__setattr__(self, "models", names)
        if len(set(names)) != len(names):
            raise ConfigError(f"models: each model once, got {list(names)}")
        try:
            configs = {canonical_name(k): v for k, v in self.model_configs.items()}
        except ConfigError as e:
            raise ConfigError(f"model_configs keys must be model names: {e}") from None
        if set(configs) != set(self.model_configs):
            object.__setattr__(self, "model_configs", configs)
        if self.outcome_norm not in OUTCOME_NORMS:
            raise ConfigError(f"outcome_norm must be one of {OUTCOME_NORMS}, got {self.outcome_norm!r}")
        for name in ("local_epochs", "residual_epochs", "rollout_epochs", "num_threads", "log_every"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("batch_size", "groups_per_update", "ddp_world_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if len(self.outcome_scales) != 4 or not all(c > 0 for c in self.outcome_scales):
            raise ConfigError(f"outcome_scales must be 4 positive scales, got {self.outcome_scales}")
        for name in ("local_lr", "residual_lr", "rollout_lr", "grad_clip", "epoch_scale", "smooth_l1_beta",
                     "height_loss_scale_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.matched_weight < 0:
            raise ConfigError(f"weight_decay and matched_weight must be >= 0, got {self.weight_decay}, {self.matched_weight}")

    def epochs(self, stage: str) -> int:
        """Epochs of stage "local" | "residual" | "rollout" after ``epoch_scale``."""
        n = getattr(self, f"{stage}_epochs")
        return 0 if n == 0 else max(1, int(round(n * self.epoch_scale)))

    def key_dict(self) -> dict[str, Any]:
        """``to_dict`` for cache keys: fields added after results were first cached are left
        out while they hold their defaults (the computation is then the one those results
        made), so growing the config does not invalidate finished checkpoints and results."""
        d = self.to_dict()
        for name in KEY_OPTIONAL_FIELDS:
            if d[name] == _DEFAULTS[name]:
                del d[name]
        plugins = {m: plugin_identity(m) for m in self.models if is_plugin(m)}
        if plugins:  # only then: the keys of built-in model sets stay the ones their caches hold
            d["plugins"] = plugins
        return d


KEY_OPTIONAL_FIELDS = ("outcome_scales", "height_loss_scale_m",  # added with the MPM protocol
                       "ddp_world_size")  # added with DDP training
_DEFAULTS = {f: TrainConfig().to_dict()[f] for f in KEY_OPTIONAL_FIELDS}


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
