"""A ``torch.utils.data.Dataset`` over a store, safe in DataLoader worker processes.

Only users who want torch import this module; no other pbdata module imports torch. Items and
batches carry the keys, shapes and dtypes of ``pbdata.dataset.TransitionView.batch`` (module
docstring there), as tensors made with ``torch.from_numpy``: float32 stays float32, ``transform``
and ``hist_transform`` stay float64, bool stays bool, so a DataLoader batch equals
``TransitionView.batch`` of the same rows bit for bit::

    ds = TransitionDataset("data/tiles.zarr", window="recent", k=3)
    loader = DataLoader(ds, batch_size=64, shuffle=True, num_workers=2, collate_fn=collate)

(default_collate gives the same batches; ``collate`` skips splitting each batch into items.)

Worker safety. The dataset holds the store's path, not an open store, whenever it is pickled
(``spawn`` / ``forkserver`` workers): ``__getstate__`` drops the open store and keeps the view's
record numbers and history windows, so a worker reopens the store read-only and reads exactly the
rows the main process planned. A ``fork`` worker inherits the parent's open store; the dataset
notices the new process id and reopens it too, so no zarr object crosses a process boundary
(zarr reads through an event-loop thread that a forked child does not have). The reopened store
must have the content hash seen when the dataset was made, else the worker stops with a
StoreError instead of mixing two versions of the data.

Speed. ``__getitems__`` reads a whole batch with one ``TransitionView.batch`` call (one
``Store.read`` per field), which the DataLoader uses with automatic batching; ``__getitem__`` reads
one record. A zarr read costs a fixed overhead per call (measured 7-25 ms per field for a random
64-record batch of a 256-record store on a 2-core CPU, almost all of it inside zarr), which the
store's decoded-chunk cache removes (``pbdata.store`` module docstring: Chunk cache): once a batch
asks again for a record of a chunk (histories and later epochs do), reading it is numpy indexing
of cached chunks (0.1 ms a field). Each
process has its own cache (a worker reopens the store with the budget of the store the dataset was
made from), so the budget counts once per worker. ``in_memory=True`` instead reads each needed
field whole once per process and serves batches from memory: the same bytes, for stores whose read
fields fit in RAM once per worker (about 8 kB a record: a paper-scale panel takes ~10 MB, 100 k
records ~0.8 GB). ``measure`` times the loader in samples/s.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, default_collate, get_worker_info

from pbdata import splits
from pbdata.dataset import TransitionView
from pbdata.errors import SchemaError, StoreError
from pbdata.store import Store

# A worker that delivers no batch for this long is treated as hung (DataLoader ``timeout``):
# a smoke batch takes well under a second, a 64-record batch of a large store a few seconds.
WORKER_TIMEOUT_S = 120.0


class TransitionDataset(Dataset):
    """Targets of a store with their causal history windows, one item per target record.

    store: a store path (or an open Store, of which only the path is kept for workers).
    records: candidate target record numbers (default: all; invalid records are dropped, as in
    TransitionView). window: ``none | first | recent | all`` (pbdata.splits); k: history budget
    (events per item, >= 1). in_memory: each process reads every field it serves whole on first
    use and answers batches from memory (module docstring: Speed).

    ``ds[i]`` is a dict of tensors with TransitionView's keys without the batch axis, e.g.
    ``height_m (A, L)``, ``hist_deformation_m (K, A, L)``, ``record ()``.
    """

    def __init__(
        self,
        store: str | os.PathLike | Store,
        records: Sequence[int] | np.ndarray | None = None,
        window: str = "recent",
        k: int = 3,
        in_memory: bool = False,
    ):
        if window not in splits.WINDOWS:
            raise SchemaError(f"history window must be one of {', '.join(splits.WINDOWS)}, got {window!r}")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise SchemaError(f"history budget k must be an integer >= 1, got {k!r}")
        opened = store if isinstance(store, Store) else Store.open(store)
        self.path = opened.path  # a Path, or the URL string of an fsspec store (Path would mangle "file://")
        self.content_hash = opened.content_hash
        # Workers reopen the store with this process's chunk-cache budget (0: off).
        self._cache_bytes = opened.chunk_cache.max_bytes if opened.chunk_cache is not None else 0
        self.window, self.k, self.in_memory = window, int(k), bool(in_memory)
        view = TransitionView(opened, records=records, window=window, k=self.k)
        # The view without its store: what a worker needs besides a store it opens itself.
        self._plan = copy.copy(view)
        self._plan.store = None
        if self.in_memory:
            view.store = _FieldCache(opened)
        self._view: TransitionView | None = view
        self._pid = os.getpid()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_view"] = None  # never pickle an open zarr store
        return state

    @property
    def view(self) -> TransitionView:
        """This process's TransitionView, reopening the store in a new (worker) process."""
        if self._view is None or self._pid != os.getpid():
            store = Store.open(self.path, chunk_cache_bytes=self._cache_bytes)
            if store.content_hash != self.content_hash:
                raise StoreError(
                    f"{self.path}: content hash {store.content_hash[:16]} differs from "
                    f"{self.content_hash[:16]} seen when the dataset was made (the store was rewritten); "
                    "make a new TransitionDataset"
                )
            view = copy.copy(self._plan)
            view.store = _FieldCache(store) if self.in_memory else store
            self._view, self._pid = view, os.getpid()
        return self._view

    @property
    def records(self) -> np.ndarray:
        """(T,) target record numbers, in item order."""
        return self._plan.records

    @property
    def history(self) -> np.ndarray:
        """(T, K) history record numbers of each item, chronological, -1 padded."""
        return self._plan.history

    def __len__(self) -> int:
        return len(self._plan)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        n = len(self)
        if not -n <= int(i) < n:
            raise IndexError(f"item {i} out of range for a dataset of {n} items")
        return {key: t[0] for key, t in self._read([int(i) % n]).items()}

    def __getitems__(self, indices: Sequence[int]) -> Sequence[dict[str, torch.Tensor]]:
        """Items ``indices`` from one batched read; default_collate stacks them back bit for bit,
        ``collate`` hands the batch on without splitting it."""
        return _Items(self._read(indices))

    def batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, torch.Tensor]:
        """Items ``indices`` as one batch of tensors (B, ...), without a DataLoader."""
        return self._read(indices)

    def _read(self, indices) -> dict[str, torch.Tensor]:
        rows = np.asarray(indices, dtype=np.int64)
        return {key: torch.from_numpy(np.ascontiguousarray(a)) for key, a in self.view.batch(rows).items()}


class _Items(Sequence):
    """Items of one batched read: a sequence of per-item dicts (views of the batch, made on first
    access) that keeps the batch itself for ``collate``."""

    def __init__(self, batch: Mapping[str, torch.Tensor]):
        self.batch = dict(batch)
        self._rows: list[dict[str, torch.Tensor]] | None = None

    def __len__(self) -> int:
        return len(next(iter(self.batch.values())))

    def __getitem__(self, j):
        if self._rows is None:
            self._rows = [{key: t[i] for key, t in self.batch.items()} for i in range(len(self))]
        return self._rows[j]


def collate(items: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """DataLoader ``collate_fn``: the batch ``__getitems__`` read, without splitting it into items and
    stacking them back: as is in the main process (num_workers=0), copied into one shared-memory
    block in a worker (each key a view of it, so the batch crosses to the main process as one
    block, not one per key); other items go to default_collate. Equal to default_collate bit for
    bit."""
    if isinstance(items, _Items):
        return items.batch if get_worker_info() is None else _shared_batch(items.batch)
    return default_collate(items)


_ALIGN_BYTES = 64  # each key's view starts on a cache line (and on its dtype's alignment)


def _shared_batch(batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``batch`` copied into one block of shared memory, each tensor a contiguous view of it.

    default_collate in a worker puts each key in its own shared-memory block, and each block costs
    a file descriptor and a mapping in both processes: measured with a fixed 64-record batch (20
    keys, 2 MB) through 2 workers on 2 busy cores, 6,500 samples/s one block per key, 17,800 one
    block per batch."""
    offsets, total = [], 0
    for t in batch.values():
        offsets.append(total)
        total += -(-t.numel() * t.element_size() // _ALIGN_BYTES) * _ALIGN_BYTES
    block = torch.empty(0, dtype=torch.uint8).set_(torch.UntypedStorage._new_shared(max(total, 1)))
    out = {}
    for (key, t), o in zip(batch.items(), offsets, strict=True):
        view = block[o:o + t.numel() * t.element_size()].view(t.dtype).view(t.shape)
        view.copy_(t)
        out[key] = view
    return out


class _FieldCache:
    """The part of Store that TransitionView.batch reads (``read``), served from whole fields
    read once: ``read(name, rows)`` equals ``store.read(name, rows)`` element for element."""

    def __init__(self, store: Store):
        self.store = store
        self.path = store.path
        self._fields: dict[str, np.ndarray] = {}

    def read(self, name: str, sel=slice(None)) -> np.ndarray:
        if name not in self._fields:
            self._fields[name] = self.store.read(name)  # (N, ...) every committed record
        return self._fields[name][sel]


def measure(
    store_path: str | os.PathLike,
    seconds: float = 2.0,
    workers: Sequence[int] = (0, 2),
    batch_size: int = 64,
    window: str = "recent",
    k: int = 3,
    multiprocessing_context: str | None = None,
    in_memory: bool = False,
    collate_fn=collate,
) -> dict[int, float]:
    """Samples/s a shuffled DataLoader over ``store_path`` delivers, per worker count.

    Each count gets one loader (persistent workers, start-up excluded: timing starts at the first
    batch) iterated for ``seconds`` of wall clock over as many epochs as it takes. Returns
    ``{num_workers: samples_per_s}``. multiprocessing_context: ``fork | spawn | forkserver``
    (default: the platform's); in_memory: see TransitionDataset; collate_fn: ``collate`` or
    default_collate (None).
    """
    if seconds <= 0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    ds = TransitionDataset(store_path, window=window, k=k, in_memory=in_memory)
    if len(ds) == 0:
        raise StoreError(f"{store_path}: no valid records to load; generate data into the store first")
    out: dict[int, float] = {}
    for n in workers:
        extra = {} if n == 0 else dict(persistent_workers=True, timeout=WORKER_TIMEOUT_S,
                                       multiprocessing_context=multiprocessing_context)
        loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=n,
                            collate_fn=collate_fn, generator=torch.Generator().manual_seed(0), **extra)
        samples, t0 = 0, None
        while t0 is None or time.perf_counter() - t0 < seconds:
            for b in loader:
                if t0 is None:  # the first batch pays for worker start-up and opening the store
                    t0 = time.perf_counter()
                    continue
                samples += len(b["record"])
                if time.perf_counter() - t0 >= seconds:
                    break
        out[int(n)] = samples / (time.perf_counter() - t0)
        del loader  # stops persistent workers before the next count starts its own
    return out
