"""What one `pbbench run` shares: scale, seeds, device, datasets, trained models, a result cache.

Datasets are the user's stores when given (``data_dir``: a folder of ``<panel>.zarr``; ``store_paths``:
panel -> path), each checked against what the tables need; otherwise they are generated on first use
under ``runs/data/<scale>/<panel>-seed<data_seed>.zarr`` (resumable). Every store is identified by its
content hash; checkpoints live under ``runs/<scale>/ckpt/<key>/<model>/seed<s>/model.pt`` where the key
hashes the dataset, the training records and the training config, so a re-run reuses finished
training and evaluation and only missing work is done.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pbbench.errors import RunError
from pbbench.leaderboard import HOME, RUNS, output_dir
from pbbench.models import canonical_name
from pbbench.protocols import require_store
from pbbench.scales import run_scale
from pbbench.train import TrainConfig, key_of, load_or_train
from pbbench.train.ddp import agree, init, is_writer, rank, rank0_first, world_size
from pbdata import generate
from pbdata.dataset import TransitionView
from pbdata.errors import PbdataError, StoreError
from pbdata.generators.minislope import panels
from pbdata.loaders.scans import importer, render
from pbdata.scale import Scale
from pbdata.store import Store

NON_PANEL_STORES = ("mpm", "scans")
"""Store names besides the MiniSlope panels: the Newton/MPM collection and table5's scan store."""
STORE_NAMES = tuple(panels.PANELS) + NON_PANEL_STORES
"""Names a store can be given under (`--store NAME=PATH`, ``<data_dir>/<NAME>.zarr``)."""
STORE_READERS: dict[str, tuple[str, ...]] = {}
"""Store name -> the `pbbench run` names that read it, for the missing-store errors; filled by the table
registry (``pbbench.tables.READERS``, a module that imports this one) from its `--list` lines."""


def _readers(name: str, fallback: str) -> str:
    """The names that read store ``name`` (``STORE_READERS``) as "a, b and c", else ``fallback``."""
    names = STORE_READERS.get(name, ())
    return " and ".join(filter(None, (", ".join(names[:-1]), names[-1]))) if names else fallback


def _make_hint(name: str, scale: str, path: Path) -> str:
    """The command that makes a store of ``name`` at ``path``."""
    if name == "mpm":
        return f"`pbdata generate mpm --scale {scale} --out {path}` (paper scale on a GPU, docs/mpm.md)"
    if name == "scans":
        return f"`pbdata import-scans SCANS_DIR --out {path}` (docs/scans.md)"
    return f"`pbdata generate minislope --panel {name} --scale {scale} --out {path}`"


def _first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    """Dotted path of the first key where two JSON-like configs differ, or None when equal."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{prefix}{k}"
            if (d := _first_difference(a[k], b[k], f"{prefix}{k}.")) is not None:
                return d
        return None
    return None if a == b else prefix.rstrip(".") or "<root>"


@dataclasses.dataclass
class RunContext:
    """Shared state of one benchmark invocation."""

    scale: Scale = Scale.SMOKE
    """smoke | paper | large: data sizes (pbdata) and seeds, budgets, output folders (``RUN_SCALES``)."""
    seeds: Sequence[int] = (0,)
    """Training seeds; every table reports mean and 95 % interval over them."""
    device: str = "cpu"
    """Torch device for training and evaluation."""
    data_seed: int = 0
    """Seed of the generated MiniSlope panels (user stores keep their own)."""
    root: Path = RUNS
    """Where datasets, checkpoints and cached results go."""
    progress: bool = True
    """Show progress bars."""
    epoch_scale: float | None = None
    """Override of the training epoch scale (default: 1 at paper scale, 0.06 at smoke)."""
    data_dir: Path | None = None
    """A folder of the user's stores, ``<name>.zarr`` for each name of ``STORE_NAMES`` a table reads
    (`--data DIR`); none is generated: a missing one is an error."""
    store_paths: Mapping[str, Path] = dataclasses.field(default_factory=dict)
    """The user's stores one by one, name -> path (`--store NAME=PATH`, `--mpm-store`); before ``data_dir``."""
    models: Sequence[str] | None = None
    """table1's models (`--models`), built-in names or plug-ins (``pbbench.models.plugins``); None: the paper's
    four. Given, the tables go under ``<root>/<scale>/models/<names>/``, never to leaderboards/."""
    ddp: bool = False
    """Train with DistributedDataParallel across the processes torchrun started (`--ddp`,
    docs/training-ddp.md): every rank runs the recipes; rank 0 alone writes stores, caches and tables."""

    def __post_init__(self) -> None:
        self.scale = Scale.parse(self.scale)
        self.settings = run_scale(self.scale)
        self.root = Path(self.root)
        if self.ddp:  # join torchrun's process group; on CUDA each rank takes its LOCAL_RANK's GPU
            self.device = init(self.device)
            self.progress = self.progress and is_writer()
        self.device = device_key(self.device)  # one name per device in every cache key
        self.data_dir = Path(self.data_dir) if self.data_dir is not None else None
        unknown = sorted(set(self.store_paths) - set(STORE_NAMES))
        if unknown:
            raise RunError(f"--store {unknown[0]}=...: no table reads a store of that name; names: {', '.join(STORE_NAMES)}")
        self.store_paths = {k: Path(v) for k, v in self.store_paths.items()}
        if self.models is not None:  # entry-point names from here on (one-line error for an unknown one)
            self.models = tuple(canonical_name(m) for m in self.models)
            if not self.models or len(set(self.models)) != len(self.models):
                raise RunError(f"--models: name each model once, got {','.join(self.models) or 'none'}")
        if self.data_dir is not None and not self.data_dir.is_dir():
            raise RunError(f"--data {self.data_dir}: no such folder; pass a folder holding <panel>.zarr stores "
                           "(e.g. made by `pbdata generate minislope --panel tiles --out DIR/tiles.zarr`)")
        if self.data_dir is not None and (self.data_dir / "zarr.json").is_file():
            raise RunError(f"--data {self.data_dir}: this is one store, not a folder of stores; pass it as "
                           f"--store NAME={self.data_dir} (NAME one of {', '.join(STORE_NAMES)})")
        self._stores: dict[str, Store] = {}
        self._sources: dict[str, str] = {}

    def output_dir(self) -> Path:
        """Where this run's leaderboards, figures and reports go: leaderboards/ for a paper-scale run on the
        reference panels (data seed 0, no user store) of the paper's models, else ``<root>/<scale>/``
        (``<root>/<scale>/models/<a+b>/`` for a `--models` selection, which is never a paper table)."""
        if self.models is not None:
            return self.root / self.scale / "models" / "+".join(self.models)
        if self.root == RUNS and not self.user_data:
            return output_dir(self.scale)
        return self.root / self.scale

    def spec(self) -> dict[str, Any]:
        """The fields that rebuild this context in another process (``RunContext(**spec)``)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    # ----------------------------------------------------------------- data
    def user_path(self, name: str) -> Path | None:
        """The user's store of ``name`` (`--store`, then `--data`), or None when it is made here."""
        if name in self.store_paths:
            return self.store_paths[name]
        if self.data_dir is not None:
            return self.data_dir / f"{name}.zarr"
        return None

    @property
    def user_data(self) -> bool:
        """Whether any store of this run is the user's rather than this context's own."""
        return self.data_dir is not None or bool(self.store_paths) or self.data_seed != 0

    def _open_user(self, name: str, path: Path, generator: str, needed_by: str, whole: bool = True) -> Store:
        """Open the user's store ``path`` for ``name`` and check its generator (one-line errors)."""
        flag = f"--store {name}={path}" if name in self.store_paths else f"--data {self.data_dir}"
        if not path.exists():
            label = {"mpm": "MPM", "scans": "scan"}.get(name, f"{name!r} panel")
            raise RunError(f"{flag}: no {label} store {path} ({needed_by} reads it); make it with "
                           f"{_make_hint(name, self.scale, path)}")
        try:
            store = Store.open(path)
        except PbdataError as e:
            raise RunError(f"{flag}: {e}") from None
        require_store(store, generator, needed_by, whole=whole)
        self._sources[name] = "user"
        return store

    def _check_world(self, panel: str, store: Store) -> None:
        """MiniSlope stores of one run must share one world config: a model trained on one panel
        is scored on another, so their physics must be the same."""
        world = store.config.get("minislope")
        for other, s in self._stores.items():
            if other in NON_PANEL_STORES or s.config.get("minislope") is None:
                continue
            if (key := _first_difference(s.config["minislope"], world)) is not None:
                raise RunError(f"{store.path} ({panel}) and {s.path} ({other}) were generated with different "
                               f"MiniSlope configs (minislope.{key}); generate every panel of one run with the same "
                               "config")

    def store(self, panel: str) -> Store:
        """The MiniSlope panel store: the user's when given, else generated (or resumed) here on first use.

        Under DDP rank 0 opens or generates it first, then the other ranks open what it made (on every
        call: ranks may hold different stores open, a nested call on rank 0 opening more)."""
        rank0_first(lambda: self._open_panel(panel))
        return self._stores[panel]

    def _open_panel(self, panel: str) -> None:
        if panel not in self._stores:
            needed_by = f"panel {panel!r} of `pbbench run`"
            user = self.user_path(panel)
            if user is not None:
                store = self._open_user(panel, user, f"minislope/{panel}", needed_by)
            else:
                path = self.root / "data" / self.scale / f"{panel}-seed{self.data_seed}.zarr"
                plan = panels.plan(panel, self.scale, self.data_seed)
                try:
                    store = Store.open(path)
                    complete = store.units_done == plan.unit_count and store.config == json.loads(json.dumps(plan.config))
                except StoreError:
                    store, complete = None, False
                if store is not None:  # a foreign store here would otherwise be resumed or scored
                    require_store(store, plan.generator, needed_by, whole=False)
                if not complete:
                    self._rank0_writes(path)
                    store = generate.run(plan, path, mode="resume" if path.exists() else "create", progress=self.progress)
                require_store(store, plan.generator, needed_by)
                self._sources[panel] = "generated"
            self._check_world(panel, store)
            self._stores[panel] = store

    def _rank0_writes(self, path: Path) -> None:
        """Raise on a DDP rank other than 0 about to write ``path``: rank 0 made it, so this rank
        does not see rank 0's files."""
        if not is_writer():
            raise RunError(f"{path}: DDP rank {rank()} finds this store incomplete after rank 0 made it; every rank "
                           "needs the same filesystem (runs/ and the stores), e.g. a shared mount on every node")

    def data_provenance(self) -> dict[str, dict[str, Any]]:
        """Every store this run opened: path, content hash, made here or the user's, its scale and seed."""
        return {n: {"path": str(s.path), "content_hash": s.content_hash, "source": self._sources.get(n, "generated"),
                    "generator": s.meta.get("generator", ""), "scale": s.config.get("scale"),
                    "seed": s.config.get("seed")} for n, s in self._stores.items()}

    @property
    def decision_epochs(self) -> int | None:
        """Decision-head epochs: the head's default budget, 3 at smoke scale."""
        return self.settings.decision_epochs

    def mpm_default_path(self) -> Path:
        """data/mpm.zarr at paper scale (the GPU collection, docs/mpm.md; in the checkout, or ``leaderboard.HOME``
        when installed), else runs/data/<scale>/mpm-seed0.zarr."""
        return HOME / "data" / "mpm.zarr" if self.settings.mpm_in_repo else self.root / "data" / self.scale / "mpm-seed0.zarr"

    def mpm_store(self) -> Store:
        """The MPM store; never generated here (paper scale needs a GPU): a missing one is an error.

        A partial collection (a GPU window's, docs/mpm.md) is scored too; its tables go under
        runs/, never to leaderboards/ (``tables.run``)."""
        if "mpm" not in self._stores:
            needed_by = _readers("mpm", "the MPM tables")
            user = self.user_path("mpm")
            if user is not None:
                store = self._open_user("mpm", user, "mpm/", needed_by, whole=False)
            else:
                path = self.mpm_default_path()
                if not path.exists():
                    raise RunError(f"{path}: no MPM store ({needed_by} read it); make one with "
                                   f"{_make_hint('mpm', self.scale, path)} "
                                   "or pass --store mpm=PATH")
                store = Store.open(path)
                require_store(store, "mpm/", needed_by, whole=False)
                self._sources["mpm"] = "default"
            self._stores["mpm"] = store
        return self._stores["mpm"]

    def real_store(self) -> Store:
        """table5's store: the user's scan store if given (`pbdata import-scans`; `--store scans=PATH` or
        ``<data_dir>/scans.zarr``), else the simulated-scanner set: the first ``settings.scan_segments`` sequential
        MiniSlope episodes rendered by `pbdata render-scans` (seed ``data_seed``) and imported, under
        ``runs/data/<scale>/`` (built once, then reused); under DDP rank 0 first."""
        rank0_first(self._open_scans)
        return self._stores["scans"]

    def _open_scans(self) -> None:
        if "scans" not in self._stores:
            user = self.user_path("scans")
            if user is not None:
                store = self._open_user("scans", user, "scans", "table5")
            else:
                base = self.root / "data" / self.scale / f"scans-seed{self.data_seed}"
                path = base.with_suffix(".zarr")
                try:
                    store = Store.open(path)
                    complete = store.complete is True
                except PbdataError:
                    store, complete = None, False
                if not complete:
                    self._rank0_writes(path)
                    seq = self.store("sequential")
                    if not (base / render.MANIFEST).is_file():
                        render.render_store(seq.path, base, seed=self.data_seed, max_segments=self.settings.scan_segments,
                                            overwrite=base.exists(), progress=self.progress)
                    store = importer.import_scans(base, path, mode="resume" if path.exists() else "create",
                                                  progress=self.progress)
                require_store(store, "scans", "table5")
                self._sources["scans"] = "generated"
            self._stores["scans"] = store

    def real_description(self) -> str:
        """What table5's data are, in words, for its leaderboard title."""
        store = self.real_store()
        if self._sources["scans"] == "user":
            return f"the scan store {Path(store.path).name} (`pbdata import-scans`, hash {store.content_hash[:16]})"
        return (f"SIMULATED scans, not field data: {self.settings.scan_segments} MiniSlope sequential episodes "
                f"rendered by `pbdata render-scans` (range noise, dropout, occlusion, registration error) and "
                f"imported (hash {store.content_hash[:16]})")

    def records(self, panel: str, split: str, targets_only: bool = True) -> np.ndarray:
        """Record numbers of ``split``; for matched panels only the group targets.

        An empty selection is an error: a table scored on no targets would report nothing real."""
        store = self.store(panel)
        idx = store.index()
        if "split" not in idx:
            raise RunError(f"{store.path} ({panel}): no split column; the tables read train/val splits, so pass a "
                           f"store made by {_make_hint(panel, self.scale, store.path)}")
        keep = idx["split"] == split
        if targets_only and (idx["matched_group"] >= 0).any():
            keep &= idx["matched_group"] >= 0
        if not keep.any():
            present = sorted(set(idx["split"].astype(str)) - {""})
            raise RunError(f"{store.path} ({panel}): no {split!r} targets (splits present: {', '.join(present) or 'none'}); "
                           f"the tables need {split!r}: make the store with {_make_hint(panel, self.scale, store.path)}")
        return idx.index[keep].to_numpy()

    # ------------------------------------------------------------ training
    def train_config(self, seed: int, **overrides):
        scale = self.epoch_scale if self.epoch_scale is not None else self.settings.epoch_scale
        ddp = {"ddp_world_size": world_size()} if self.ddp else {}
        return TrainConfig(seed=seed, device=self.device, epoch_scale=scale, **ddp, **overrides)

    def trained(self, panel: str, split: str, seed: int, window: str = "all", k: int = 3,
                models: Sequence[str] = ("local", "pilebelief", "convgru", "transformer"), **overrides) -> dict:
        """Models trained on ``panel``/``split`` with ``seed``; loaded from checkpoints when cached."""
        cfg = self.train_config(seed, models=tuple(models), **overrides)
        return load_or_train(self.store(panel), self.records(panel, split), cfg, self.root / self.scale / "ckpt",
                             window, k)

    def transitions(self, panel: str, split: str, window: str = "all", k: int = 3) -> TransitionView:
        """The records of ``split`` of ``panel`` (targets only for matched panels) with their history windows."""
        return TransitionView(self.store(panel), self.records(panel, split), window=window, k=k)

    # -------------------------------------------------------------- caching
    def cached(self, name: str, parts: Sequence[Any], compute: Callable[[], dict]) -> dict:
        """JSON result of ``compute`` stored under a key of ``parts`` and the device; reused when present.

        The device is part of every key: results computed on a CPU are never reported as a GPU run's;
        so is the DDP world size when above 1 (its models differ from one process's in rounding).
        Under DDP rank 0's cached result holds on every rank, and rank 0 alone writes.
        """
        ddp = (("ddp_world_size", world_size()),) if self.ddp and world_size() > 1 else ()
        path = self.root / self.scale / "results" / f"{name}-{key_of(*parts, self.device, *ddp)}.json"
        if self.ddp:  # every rank takes rank 0's answer, so all compute (and train) together or none
            if (text := agree(path.read_text() if path.exists() else None)) is not None:
                return json.loads(text)
        elif path.exists():
            return json.loads(path.read_text())
        result = compute()
        if not is_writer():
            return result
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".partial")
        tmp.write_text(json.dumps(result, default=float))
        tmp.replace(path)
        return result


def device_key(device: str) -> str:
    """Canonical torch device name for cache keys: "cpu", "cuda:0" (for "cuda" too), ..."""
    import torch

    try:
        d = torch.device(device)
    except (RuntimeError, TypeError):
        raise RunError(f"--device {device}: not a torch device; use --device cpu, or cuda / cuda:N on a machine with "
                       "an NVIDIA GPU") from None
    return d.type if d.type == "cpu" else f"{d.type}:{d.index or 0}"


def check_device(device: str) -> str:
    """``device_key(device)`` if this machine can run on it, else RunError naming the fix.

    Checked before any data or result is written, so a run that cannot start leaves nothing behind.
    """
    import torch

    key = device_key(device)
    kind, _, index = key.partition(":")
    if kind == "cpu":
        return key
    if kind == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise RunError(f"--device {device}: this machine has no CUDA device (or torch was built without "
                           "CUDA); use --device cpu")
        if int(index) >= count:
            raise RunError(f"--device {device}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}; "
                           "pick one of those")
        return key
    if kind == "mps" and torch.backends.mps.is_available():
        return key
    raise RunError(f"--device {device}: pbbench runs on cpu or cuda[:N] (no {kind} device here); use --device cpu")
