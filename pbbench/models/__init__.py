"""World models by name: "local", "pilebelief", "convgru", "transformer".

All four share the verbs of ``pbbench.models.world_model.WorldModel`` (``init_belief``,
``write``, ``predict``, ``imagine``, ``predict_batch``) and one local prior class. The
baselines live in ``baselines/`` and are imported lazily, so ``pbbench.models`` never imports
them at module load (``baselines`` imports this package's shared parts).

    model = build_model("pilebelief", prior=trained_prior, config={"topk_tiles": 12})

Modules, each importing only those above it::

    world_grid    world-map geometry: registered writes, crop reads, tile scores
    types         Obs, Event, Prediction, Belief, ModelConfig and the batch converters
    layers        channels-last helpers and the convolutional GRU cell
    local         the local prior (LocalPrior) every model wraps
    heads         gated residual correction heads of the history models
    world_model   WorldModel verbs, LocalModel, HistoryModel, rollout
    pilebelief    PileBelief; ablation: the information-ablation super-network
    synthetic     random tensor batches with TransitionView's keys (timing and tests)
    plugins       models of other installed packages (entry-point group ``pilebelief.models``)

Names outside ``MODELS`` are looked up among the plug-ins (``plugins.find``): an entry-point name or
value; ``canonical_name`` turns either into the entry-point name every config, checkpoint and table uses.
"""

from __future__ import annotations

import copy
import importlib
from collections.abc import Mapping
from typing import Any

from pbbench.errors import ConfigError
from pbbench.models import plugins
from pbbench.models.local import LocalConfig, LocalOutput, LocalPrior
from pbbench.models.types import Belief, Event, Obs, Prediction, events_from_batch, obs_from_batch
from pbbench.models.world_model import LocalModel, WorldModel, rollout

MODELS: dict[str, str] = {
    "local": "pbbench.models.world_model:LocalModel",
    "pilebelief": "pbbench.models.pilebelief:PileBelief",
    "convgru": "baselines.convgru:ConvGRUModel",
    "transformer": "baselines.transformer:HistoryTransformer",
}
"""Model name -> "module:class"."""

HISTORY_MODELS = ("pilebelief", "convgru", "transformer")

__all__ = [
    "MODELS", "HISTORY_MODELS", "Belief", "Event", "Obs", "Prediction", "WorldModel", "LocalModel",
    "LocalConfig", "LocalOutput", "LocalPrior", "build_model", "model_class", "parameter_counts",
    "canonical_name", "is_plugin", "plugin_identity",
    "events_from_batch", "obs_from_batch", "rollout",
]  # fmt: skip


def canonical_name(spec: str) -> str:
    """``spec`` itself for a built-in model, else the entry-point name of the plug-in it names
    (its name or its "module:Class" value), imported and checked; ConfigError when it names neither,
    fails to import or does not implement the interface (``plugins.load``)."""
    if not isinstance(spec, str) or not spec:
        raise ConfigError(f"models: a model name is a non-empty string, got {spec!r}")
    if spec in MODELS:
        return spec
    plugin = plugins.find(spec, tuple(MODELS))
    plugins.load(plugin)  # import and check it now, before any data or training
    return plugin.name


def is_plugin(name: str) -> bool:
    """Whether ``name`` is not a built-in model (then a plug-in, once ``canonical_name`` accepted it)."""
    return name not in MODELS


def plugin_identity(name: str) -> dict[str, str]:
    """Distribution, version, class and module hash of plug-in ``name`` (what its cache keys hold)."""
    return plugins.find(name, tuple(MODELS)).identity()


def model_class(name: str) -> type[WorldModel]:
    """The class registered under ``name``: a built-in model, else a plug-in (imported and checked)."""
    if name not in MODELS:
        return plugins.load(plugins.find(name, tuple(MODELS)))
    module, cls = MODELS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def build_model(name: str, prior: LocalPrior | None = None, config: Mapping[str, Any] | None = None,
                copy_prior: bool = True) -> WorldModel:
    """A model by name around ``prior`` (a fresh LocalPrior if None; deep-copied unless told).

    ``config`` is a dict of the model's config fields (unknown keys are errors); for
    "local" it configures the prior when no prior is given.
    """
    cls = model_class(name)
    cfg = cls.config_class.from_dict(config)
    if prior is None:
        prior = LocalPrior(cfg if isinstance(cfg, LocalConfig) else None)
    elif copy_prior:
        prior = copy.deepcopy(prior)
    model = cls(prior, cfg)
    if is_plugin(name):  # checkpoints and tables name a plug-in by its entry point, whatever its class says
        model.name = plugins.find(name, tuple(MODELS)).name
    return model


def parameter_counts(names: tuple[str, ...] = tuple(MODELS)) -> dict[str, dict[str, int]]:
    """{name: {'prior', 'history', 'total'}} parameter counts of the default configurations."""
    prior = LocalPrior()
    return {n: build_model(n, prior).parameter_counts() for n in names}
