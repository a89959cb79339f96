"""Plug-in world models: model classes that other installed packages register under the entry-point
group ``pilebelief.models``, trained and scored like the built-in models (docs/models.md).

A package declares, in its own pyproject.toml::

    [project.entry-points."pilebelief.models"]
    histmean = "pilebelief_example_model:HistoryMean"

and `pbbench run table1 --models local,histmean` (or ``--models local,pilebelief_example_model:HistoryMean``,
the entry point's value) trains it with the built-in history models' ``TrainConfig`` budgets and scores it
with the same protocols. The entry-point name is the model's name in configs, checkpoint folders and table
rows; the plug-in's identity (distribution, version, class, a hash of the class's module file) enters the
checkpoint and result cache keys, so two plug-ins, or two versions of one, never share a cache entry.

The interface: a ``pbbench.models.world_model.WorldModel`` subclass built as ``cls(prior, config)`` from a
frozen local prior and ``cls.config_class.from_dict(dict)``, with parameters outside the prior (what
stages two and three train). ``HistoryWindowModel`` is the short way there: its belief keeps the last
``history_events`` events as the ``hist_*`` tensors of a TransitionView batch, and a subclass writes one
method, ``evidence(batch, features)``, on a dict of tensors with the shapes below.

Shape letters: B batch, K = ``history_events`` slots, A = 33 and L = 25 crop samples.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import inspect
import re
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import torch

from pbbench.errors import ConfigError
from pbbench.models.heads import ResidualConfig
from pbbench.models.local import LocalOutput, LocalPrior
from pbbench.models.synthetic import random_batch
from pbbench.models.types import Belief, Event, ModelConfig, Obs, fifo_push
from pbbench.models.world_model import HistoryModel, WorldModel
from pbdata.schema import CROP_SHAPE

GROUP = "pilebelief.models"
"""The entry-point group plug-in models are registered under."""
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
"""Entry-point names a plug-in may use: the name becomes a checkpoint folder and a table row."""
HISTORY_KEYS = ("hist_height_m", "hist_valid", "hist_deformation_m", "hist_action", "hist_transform",
                "hist_outcome", "hist_outcome_measured")
"""Batch keys of the history tensors, in ``Event`` field order (``hist_mask`` is ``Event.present``)."""
HOW_TO_REGISTER = ('declare it in your package\'s pyproject.toml under [project.entry-points."pilebelief.models"] '
                   "and pip install the package (docs/models.md)")


@dataclasses.dataclass(frozen=True)
class Plugin:
    """One ``pilebelief.models`` entry point."""

    name: str
    """Entry-point name: the model's name in configs, checkpoints and tables."""
    target: str
    """Entry-point value, "module:Class"."""
    distribution: str
    """Name of the installed distribution that declares it."""
    version: str
    """That distribution's version."""

    def identity(self) -> dict[str, str]:
        """What the cache keys hold: distribution, version, class and the SHA-256 of the class's module file."""
        cls = load(self)
        try:
            source = hashlib.sha256(Path(inspect.getsourcefile(cls) or "").read_bytes()).hexdigest()
        except (OSError, TypeError):  # no source file (a compiled or generated module)
            source = ""
        return {"distribution": self.distribution, "version": self.version, "class": self.target,
                "module_sha256": source}


def _entry_points() -> list[metadata.EntryPoint]:
    """Every entry point of ``GROUP`` on the current sys.path, read afresh (a package installed
    since the last call is found)."""
    return list(metadata.entry_points(group=GROUP))


def _plugin(ep: metadata.EntryPoint) -> Plugin:
    dist = ep.dist
    return Plugin(ep.name, ep.value.strip(), dist.name if dist else "?", dist.version if dist else "?")


def installed() -> list[Plugin]:
    """The registered plug-ins, by name."""
    return sorted((_plugin(ep) for ep in _entry_points()), key=lambda p: p.name)


def find(spec: str, builtin: tuple[str, ...] = ()) -> Plugin:
    """The plug-in ``spec`` names: an entry-point name or value ("module:Class").

    ``builtin``: the built-in model names (for the error message and the shadowing check).
    Raises ConfigError when none, or more than one, matches, or the name is unusable.
    """
    plugins = installed()
    hits = [p for p in plugins if spec in (p.name, p.target)]
    if not hits:
        names = ", ".join(p.name for p in plugins) or "none"
        raise ConfigError(f"models: unknown model {spec!r}: neither a built-in model ({', '.join(builtin)}) nor an entry "
                          f"point of group {GROUP!r} (installed: {names}); {HOW_TO_REGISTER}")
    if len({(p.name, p.target) for p in hits}) > 1 or len({p.distribution for p in hits}) > 1:
        found = "; ".join(f"{p.name} = {p.target} ({p.distribution} {p.version})" for p in hits)
        raise ConfigError(f"models: {spec!r} matches several {GROUP} entry points ({found}); uninstall or rename one")
    plugin = hits[0]
    if plugin.name in builtin:
        raise ConfigError(f"models: entry point {plugin.name!r} of {plugin.distribution} {plugin.version} has the name "
                          f"of a built-in model; rename it in that package's pyproject.toml")
    if not NAME_PATTERN.fullmatch(plugin.name):
        raise ConfigError(f"models: entry point {plugin.name!r} of {plugin.distribution}: a model name is letters, digits, "
                          "'_', '-' and '.' (it names checkpoint folders); rename it in that package's pyproject.toml")
    return plugin


def load(plugin: Plugin) -> type[WorldModel]:
    """The plug-in's class, imported and checked against the interface (ConfigError in one line if not)."""
    return _load(plugin.name, plugin.target, plugin.distribution, plugin.version)


@functools.cache
def _load(name: str, target: str, distribution: str, version: str) -> type[WorldModel]:
    where = f"model {name!r} ({target}, {distribution} {version})"
    module, _, attr = target.partition(":")
    try:
        obj: Any = importlib.import_module(module)
        for part in attr.split(".") if attr else ():
            obj = getattr(obj, part)
    except Exception as e:  # any import-time failure of foreign code: name it in one line
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise ConfigError(f"{where}: the entry point fails to import ({type(e).__name__}: {msg}); fix or reinstall "
                          f"{distribution} (`python -c 'import {module}'` shows the traceback)") from None
    if not (isinstance(obj, type) and issubclass(obj, WorldModel)):
        raise ConfigError(f"{where}: not a pbbench.models.world_model.WorldModel subclass; subclass "
                          "pbbench.models.plugins.HistoryWindowModel (docs/models.md)")
    if not (isinstance(obj.config_class, type) and issubclass(obj.config_class, ModelConfig)):
        raise ConfigError(f"{where}: config_class must be a frozen dataclass subclassing "
                          f"pbbench.models.types.ModelConfig, got {obj.config_class!r}")
    check_interface(obj, where)
    return obj


def check_interface(cls: type[WorldModel], where: str) -> None:
    """Build ``cls`` with its default config around a fresh prior and predict a random batch of two
    rows: shapes (2, 33, 25) and (2, 4), finite, and parameters outside the prior (what training updates)."""
    try:
        model = cls(LocalPrior(), cls.config_class.from_dict(None))
        with torch.no_grad():
            pred = model.predict_batch(random_batch(2, seed=0))
    except Exception as e:  # foreign code: report the first line of whatever it raised
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise ConfigError(f"{where}: building it with its default config and predicting a batch failed "
                          f"({type(e).__name__}: {msg}); docs/models.md lists the verbs a model implements") from None
    shapes = (tuple(pred.delta_m.shape), tuple(pred.outcome.shape))
    if shapes != ((2, 33, 25), (2, 4)):
        raise ConfigError(f"{where}: predict_batch must return delta_m (B, 33, 25) and outcome (B, 4), got {shapes}")
    if not (torch.isfinite(pred.delta_m).all() and torch.isfinite(pred.outcome).all()):
        raise ConfigError(f"{where}: predict_batch returned non-finite values on a random batch")
    if not model.residual_parameters():
        raise ConfigError(f"{where}: no parameters outside the local prior; stages two and three train those, so a "
                          "plug-in needs at least one")


# --------------------------------------------------------------------------- the short way in


@dataclasses.dataclass(frozen=True)
class HistoryWindowConfig(ModelConfig):
    """Config base of ``HistoryWindowModel``; a plug-in's config subclasses it (a docstring under every field)."""

    history_events: int = 3
    """K: events the belief keeps, the latest K written (table1's batches hold up to 3)."""
    residual: ResidualConfig = dataclasses.field(default_factory=ResidualConfig)
    """Gates and bounds of the shared correction heads (the built-in history models' defaults)."""

    def __post_init__(self) -> None:
        if not 1 <= self.history_events <= 64:
            raise ConfigError(f"history_events must be in [1, 64], got {self.history_events}")


class HistoryWindowModel(HistoryModel):
    """A history model whose belief is the last K events as batch tensors; subclasses write ``evidence``.

    The prediction is the frozen local prior corrected by the shared gated, bounded residual heads
    (``pbbench.models.heads``) from the evidence, exactly as the built-in history models; an empty
    history gives the prior's prediction bit for bit. Subclasses set ``config_class`` (a subclass of
    ``HistoryWindowConfig``), call ``super().__init__(prior, config, spatial_channels, response_channels)``
    and implement ``evidence``.
    """

    config_class = HistoryWindowConfig

    def __init__(self, prior: LocalPrior, config: HistoryWindowConfig, spatial_channels: int, response_channels: int):
        super().__init__(prior, config, config.residual, spatial_channels, response_channels)

    def evidence(self, batch: Mapping[str, torch.Tensor], features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """History evidence for the query in ``batch``.

        batch: the query ``height_m`` (B, A, L) [m] (any value where not valid), ``valid`` (B, A, L) bool,
        ``transform`` (B, 3) [x_m, y_m, heading_rad], ``action`` (B, 8) (``pbdata.schema.ACTION_NAMES``), and the
        history, oldest slot first: ``hist_height_m`` / ``hist_deformation_m`` (B, K, A, L) [m] in each event's
        own crop frame, ``hist_valid`` (B, K, A, L) bool, ``hist_action`` (B, K, 8), ``hist_transform`` (B, K, 3),
        ``hist_outcome`` (B, K, 4) [V m3, F kN, q m3, R m3] (0 where unmeasured), ``hist_outcome_measured``
        (B, K, 4) bool and ``hist_mask`` (B, K) bool (slots holding an event; empty slots come first).
        features: (B, A, L, 24) the frozen prior's crop features, channels last.

        Returns the spatial evidence map (B, A, L, spatial_channels), channels last, and the response vector
        (B, response_channels). Rows without history are never corrected, whatever this returns for them.
        """
        raise NotImplementedError(f"{type(self).__name__} must implement evidence(batch, features)")

    def _init_memory(self, batch_size: int, device: torch.device) -> dict[str, torch.Tensor]:
        K, (A_, L_) = self.config.history_events, CROP_SHAPE
        B = batch_size
        f32, b8 = torch.float32, torch.bool
        return {"hist_height_m": torch.zeros(B, K, A_, L_, device=device),
                "hist_valid": torch.zeros(B, K, A_, L_, dtype=b8, device=device),
                "hist_deformation_m": torch.zeros(B, K, A_, L_, device=device),
                "hist_action": torch.zeros(B, K, 8, dtype=f32, device=device),
                "hist_transform": torch.zeros(B, K, 3, dtype=f32, device=device),
                "hist_outcome": torch.zeros(B, K, 4, dtype=f32, device=device),
                "hist_outcome_measured": torch.zeros(B, K, 4, dtype=b8, device=device),
                "hist_mask": torch.zeros(B, K, dtype=b8, device=device)}

    def _write_memory(self, memory: Mapping[str, torch.Tensor], event: Event,
                      event_count: torch.Tensor) -> dict[str, torch.Tensor]:
        p = event.present
        out = {key: fifo_push(memory[key], getattr(event, field)[:, None].to(memory[key].dtype), p)
               for key, field in zip(HISTORY_KEYS, Event._fields[:7])}
        out["hist_mask"] = fifo_push(memory["hist_mask"], p[:, None], p)
        return out

    def _evidence(self, obs: Obs, action: torch.Tensor, belief: Belief,
                  local: LocalOutput) -> tuple[torch.Tensor, torch.Tensor]:
        batch = {"height_m": obs.height_m, "valid": obs.valid, "transform": obs.transform, "action": action,
                 **belief.memory}
        return self.evidence(batch, local.features)
