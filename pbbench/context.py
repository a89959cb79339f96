"""What one `pbbench run` shares: scale, seeds, device, datasets, trained models, a result cache.

Datasets are generated on first use under ``runs/data/<scale>/`` (resumable) and identified by
their content hash; checkpoints live under ``runs/<scale>/ckpt/<key>/<model>/seed<s>/model.pt``
where the key hashes the dataset, the training records and the training config, so a re-run
reuses finished training and evaluation and only missing work is done.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pbbench.leaderboard import RUNS
from pbbench.protocols import require_store
from pbbench.train import load_or_train
from pbdata.errors import PbdataError
from pbdata.store import Store

SMOKE_EPOCH_SCALE = 0.06  # smoke runs: every training stage keeps >= 1 epoch


def key_of(*parts: Any) -> str:
    """Short content key of JSON-able parts."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclasses.dataclass
class RunContext:
    """Shared state of one benchmark invocation."""

    scale: str = "smoke"
    """smoke | paper | large (data sizes and training budgets)."""
    seeds: Sequence[int] = (0,)
    """Training seeds; every table reports mean and 95 % interval over them."""
    device: str = "cpu"
    """Torch device for training and evaluation."""
    data_seed: int = 0
    """Seed of the generated MiniSlope panels."""
    root: Path = RUNS
    """Where datasets, checkpoints and cached results go."""
    progress: bool = True
    """Show progress bars."""
    epoch_scale: float | None = None
    """Override of the training epoch scale (default: 1 at paper scale, 0.06 at smoke)."""
    mpm_path: Path | None = None
    """The Newton/MPM store of the MPM tables (default: ``mpm_default_path``)."""
    real_path: Path | None = None
    """The scan-data store of table5 (`pbdata import-scans`); None: the simulated-scanner set."""

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        self.device = device_key(self.device)  # one name per device in every cache key
        self._stores: dict[str, Store] = {}

    # ----------------------------------------------------------------- data
    def store(self, panel: str) -> Store:
        """The MiniSlope panel store at this scale, generated (or resumed) on first use."""
        if panel not in self._stores:
            from pbdata import generate
            from pbdata.errors import StoreError
            from pbdata.generators.minislope import panels

            path = self.root / "data" / self.scale / f"{panel}-seed{self.data_seed}.zarr"
            plan = panels.plan(panel, self.scale, self.data_seed)
            try:
                store = Store.open(path)
                complete = store.units_done == plan.unit_count and store.config == json.loads(json.dumps(plan.config))
            except StoreError:
                store, complete = None, False
            if store is not None:  # a foreign store here would otherwise be resumed or scored
                require_store(store, plan.generator, f"panel {panel!r} of `pbbench run`", whole=False)
            if not complete:
                store = generate.run(plan, path, mode="resume" if path.exists() else "create", progress=self.progress)
            require_store(store, plan.generator, f"panel {panel!r} of `pbbench run`")
            self._stores[panel] = store
        return self._stores[panel]

    @property
    def decision_epochs(self) -> int | None:
        """Decision-head epochs: the head's default budget, 3 at smoke scale."""
        return 3 if self.scale == "smoke" else None

    def mpm_default_path(self) -> Path:
        """data/mpm.zarr at paper scale (the GPU collection, docs/mpm.md), else runs/data/<scale>/mpm-seed0.zarr."""
        from pbbench.leaderboard import REPO

        return REPO / "data" / "mpm.zarr" if self.scale == "paper" else self.root / "data" / self.scale / "mpm-seed0.zarr"

    def mpm_store(self) -> Store:
        """The MPM store; never generated here (paper scale needs a GPU): a missing one is an error.

        A partial collection (a GPU window's, docs/mpm.md) is scored too; its tables go under
        runs/, never to leaderboards/ (``tables.run``)."""
        if "mpm" not in self._stores:
            from pbdata.errors import StoreError

            path = Path(self.mpm_path) if self.mpm_path is not None else self.mpm_default_path()
            if not path.exists():
                raise StoreError(f"{path}: no MPM store; make one with `pbdata generate mpm --scale {self.scale} "
                                 f"--out {path}` (paper scale on a GPU, docs/mpm.md) or pass --mpm-store PATH")
            store = Store.open(path)
            require_store(store, "mpm/", "table4, table7, table8 and table9", whole=False)
            self._stores["mpm"] = store
        return self._stores["mpm"]

    REAL_SEGMENTS = {"smoke": 6, "paper": 60, "large": 600}
    """Segments of the simulated-scanner set per scale (paper: 60 segments, split 32 / 8 / 20 as in App. D)."""

    def real_store(self) -> Store:
        """table5's store: ``real_path`` if given (a `pbdata import-scans` store), else the simulated-scanner
        set: the first ``REAL_SEGMENTS`` sequential MiniSlope episodes rendered by `pbdata render-scans`
        (seed ``data_seed``) and imported, under ``runs/data/<scale>/`` (built once, then reused)."""
        if "real" not in self._stores:
            if self.real_path is not None:
                path = Path(self.real_path)
                if not path.exists():
                    raise PbdataError(f"--data {path}: no such store; make one with `pbdata import-scans SCANS_DIR "
                                      f"--out {path}` (docs/scans.md)")
                store = Store.open(path)
                require_store(store, "scans", "table5")
            else:
                from pbdata.loaders.scans import importer, render

                base = self.root / "data" / self.scale / f"scans-seed{self.data_seed}"
                path = base.with_suffix(".zarr")
                try:
                    store = Store.open(path)
                    complete = store.complete is True
                except PbdataError:
                    store, complete = None, False
                if not complete:
                    seq = self.store("sequential")
                    if not (base / render.MANIFEST).is_file():
                        render.render_store(seq.path, base, seed=self.data_seed, max_segments=self.REAL_SEGMENTS[self.scale],
                                            overwrite=base.exists(), progress=self.progress)
                    store = importer.import_scans(base, path, mode="resume" if path.exists() else "create",
                                                  progress=self.progress)
                require_store(store, "scans", "table5")
            self._stores["real"] = store
        return self._stores["real"]

    def real_description(self) -> str:
        """What table5's data are, in words, for its leaderboard title."""
        store = self.real_store()
        if self.real_path is not None:
            return f"the scan store {Path(self.real_path).name} (`pbdata import-scans`, hash {store.content_hash[:16]})"
        return (f"SIMULATED scans, not field data: {self.REAL_SEGMENTS[self.scale]} MiniSlope sequential episodes "
                f"rendered by `pbdata render-scans` (range noise, dropout, occlusion, registration error) and "
                f"imported (hash {store.content_hash[:16]})")

    def records(self, panel: str, split: str, targets_only: bool = True) -> np.ndarray:
        """Record numbers of ``split``; for matched panels only the group targets."""
        idx = self.store(panel).index()
        keep = idx["split"] == split
        if targets_only and (idx["matched_group"] >= 0).any():
            keep &= idx["matched_group"] >= 0
        return idx.index[keep].to_numpy()

    # ------------------------------------------------------------ training
    def train_config(self, seed: int, **overrides):
        from pbbench.train import TrainConfig

        scale = self.epoch_scale if self.epoch_scale is not None else (1.0 if self.scale != "smoke" else SMOKE_EPOCH_SCALE)
        return TrainConfig(seed=seed, device=self.device, epoch_scale=scale, **overrides)

    def trained(self, panel: str, split: str, seed: int, window: str = "all", k: int = 3,
                models: Sequence[str] = ("local", "pilebelief", "convgru", "transformer"), **overrides) -> dict:
        """Models trained on ``panel``/``split`` with ``seed``; loaded from checkpoints when cached."""
        cfg = self.train_config(seed, models=tuple(models), **overrides)
        return load_or_train(self.store(panel), self.records(panel, split), cfg, self.root / self.scale / "ckpt",
                             window, k)

    def view(self, panel: str, split: str, window: str = "all", k: int = 3):
        from pbdata.dataset import TransitionView

        return TransitionView(self.store(panel), self.records(panel, split), window=window, k=k)

    # -------------------------------------------------------------- caching
    def cached(self, name: str, parts: Sequence[Any], compute: Callable[[], dict]) -> dict:
        """JSON result of ``compute`` stored under a key of ``parts`` and the device; reused when present.

        The device is part of every key: results computed on a CPU are never reported as a GPU run's.
        """
        path = self.root / self.scale / "results" / f"{name}-{key_of(*parts, self.device)}.json"
        if path.exists():
            return json.loads(path.read_text())
        result = compute()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".partial")
        tmp.write_text(json.dumps(result, default=float))
        tmp.replace(path)
        return result


class RunError(PbdataError):
    """A run's flags cannot be honoured here (e.g. a device this machine lacks); printed as one line."""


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
