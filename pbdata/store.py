"""Zarr v3 transition store with batch commits, crash safety and a content hash.

Layout::

    STORE.zarr/
    ├── zarr.json              root attrs["pilebelief"]: format, schema_version, generator,
    │                          config, code_version, grid, fields, hidden_fields,
    │                          planned {units, records} (what the generator set out to write;
    │                          records null when unit sizes vary; absent in older stores),
    │                          committed {records, episodes, units}, content_hash,
    │                          environment [{episodes: [first, stop), versions {python, numpy,
    │                          numba, zarr, torch, ...}, cpu, platform}] (the writing process,
    │                          per run of episodes), made_on (optional: [{episodes: [first, stop),
    │                          device, ...}], what the generator simulated them on); the last
    │                          three lie outside the hash
    │                          Other root attributes are annotations (``Store.annotate``):
    │                          derived facts such as statistics, outside the hash
    ├── records/<field>/       (N, *shape) one array per data field of pbdata.schema
    ├── hidden/<field>/        (N, ...) simulator state that models never receive
    └── episodes/
        ├── start/             (E,) int64 first record number of each episode
        └── digest/            (E, 32) uint8 sha256 of each episode's data + hidden content

Commit protocol. ``append`` takes whole episodes: it grows every array and writes the new
records, then rewrites the root ``zarr.json`` with the new committed counts and hash. Zarr's
LocalStore writes every key through a temporary file and an atomic rename, so each shard and
each metadata document is either old or new, never half-written. Readers use only the first
``committed.records`` records; a writer killed mid-batch leaves a longer, uncommitted tail that
readers ignore and ``resume`` cuts off. Each array is sharded along the record axis (1024
records a shard, 64 a chunk): a single writer process (held by a file lock) owns every shard,
as zarr's guidance on sharding requires, because a partial shard write rewrites the whole shard.

The content hash is sha256 over the schema version and the per-episode digests, so it covers
all data (not timestamps or config) and is independent of how episodes were batched.

Chunk cache. Record-number reads (``read(name, [r0, r1, ...])``, what a shuffled training batch
asks for) go through a per-Store LRU of decoded chunks along the record axis (``ChunkCache``): zarr
costs a fixed ~7-25 ms per read call whatever its size (measured on a 2-core CPU, mostly its I/O
thread), so a batch served from decoded chunks costs numpy indexing only. A chunk is read whole and
kept once a read asks again for one of its records (a streaming pass such as ``pbdata select``
asks for every record once and so keeps nothing: its memory stays at a few chunks); the cache holds at most
``chunk_cache_bytes`` (``Store.open`` keyword; default ``PBDATA_CHUNK_CACHE_MIB`` MiB from the
environment, else 256 MiB; 0 turns it off). Committed records never change (appends only grow the
arrays past them), so a chunk is keyed by its array, its index and how many of its records were
committed when it was read: a writer's growing last chunk is read again once more records are
committed. Slices are read straight from zarr.

Sources. ``Store.open`` reads a directory, a ``.zip`` of one (zarr's ZipStore; ``zip_store``
writes one) or an fsspec URL (``memory://``, ``file://``, ``s3://`` ... through zarr's
FsspecStore); zips and URLs are read-only, and every presence check is a store-level key check so
all three read alike. Writers write directories only. The writer lock is a ``filelock`` lock file
(``fcntl`` does not exist on Windows, where even reading failed to import).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import shutil
import subprocess
import sys
import threading
import uuid
import zipfile
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import zarr
from filelock import FileLock, Timeout
from zarr.codecs import ZstdCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync

from pbdata import __version__, environment, paths
from pbdata.errors import SchemaError, StoreError
from pbdata.schema import (
    FIELD_BY_NAME,
    OUTCOME_NAMES,
    REQUIRED_FIELDS,
    SCALAR_FIELDS,
    SCHEMA_VERSION,
    CropGrid,
    Episode,
    check_array,
    nan_problems,
)

FORMAT = "pilebelief-store"
RECORD_CHUNK = 64
RECORD_SHARD = 1024
_LOCK = ".writer.lock"
_MODES = ("create", "resume", "overwrite")
CHUNK_CACHE_ENV = "PBDATA_CHUNK_CACHE_MIB"
CHUNK_CACHE_DEFAULT_MIB = 256  # every read field of a paper-scale panel (~10 MB) many times over


def chunk_cache_budget(chunk_cache_bytes: int | None = None) -> int:
    """The chunk cache's byte budget: ``chunk_cache_bytes`` when given, else ``PBDATA_CHUNK_CACHE_MIB``
    MiB from the environment, else 256 MiB; 0 turns the cache off."""
    if chunk_cache_bytes is not None:
        if isinstance(chunk_cache_bytes, bool) or not isinstance(chunk_cache_bytes, (int, np.integer)) or (
                chunk_cache_bytes < 0):
            raise StoreError(f"chunk_cache_bytes must be an integer >= 0 (0 turns the chunk cache off), "
                             f"got {chunk_cache_bytes!r}")
        return int(chunk_cache_bytes)
    raw = os.environ.get(CHUNK_CACHE_ENV)
    if raw is None or not raw.strip():
        return CHUNK_CACHE_DEFAULT_MIB << 20
    try:
        mib = float(raw)
    except ValueError:
        mib = -1.0
    if not mib >= 0 or mib == float("inf"):
        raise StoreError(f"{CHUNK_CACHE_ENV}={raw!r}: expected a number of MiB >= 0 (0 turns the chunk cache off); "
                         "fix or unset it")
    return int(mib * (1 << 20))


def _held_bytes(a: np.ndarray) -> int:
    """Bytes an array holds, text included (an object array's nbytes counts only its pointers)."""
    if a.dtype == object:
        return a.nbytes + sum(sys.getsizeof(v) for v in a.ravel())
    return a.nbytes


class ChunkCache:
    """Decoded chunks along the record axis, least recently used out first, within ``max_bytes``.

    Keys are (array key, chunk index, committed stop); values are (stop - start, ...) arrays. A
    chunk is admitted when a read asks again for one of its records (``repeated`` remembers, per
    chunk, which records were asked for), so a single pass over a store, which asks for every
    record once, leaves the cache empty. ``nbytes`` is what the cached chunks hold. Kept chunks are
    read-only and never handed out (reads copy from them); a lock makes each call thread-safe."""

    _SEEN_KEYS = 1 << 16  # chunks remembered, each as one int bit mask: a few MB at most

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self._chunks: OrderedDict[tuple, tuple[np.ndarray, int]] = OrderedDict()  # key -> (chunk, bytes)
        self._seen: OrderedDict[tuple, int] = OrderedDict()  # key -> bit mask of records asked for
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._chunks)

    def get(self, key: tuple) -> np.ndarray | None:
        with self._lock:
            hit = self._chunks.get(key)
            if hit is None:
                return None
            self._chunks.move_to_end(key)
            return hit[0]

    def repeated(self, key: tuple, offsets: np.ndarray) -> bool:
        """True when a record at ``offsets`` (within the chunk) was asked for before: the chunk should
        now be read whole and kept. Else remember the offsets and return False."""
        marks = np.zeros(int(offsets.max()) + 1, bool)
        marks[offsets] = True
        mask = int.from_bytes(np.packbits(marks, bitorder="little").tobytes(), "little")
        with self._lock:
            old = self._seen.get(key, 0)
            if old & mask:
                return True
            self._seen[key] = old | mask
            self._seen.move_to_end(key)
            if len(self._seen) > self._SEEN_KEYS:
                self._seen.popitem(last=False)
            return False

    def put(self, key: tuple, a: np.ndarray) -> None:
        size = _held_bytes(a)
        a.flags.writeable = False
        with self._lock:
            if size > self.max_bytes or key in self._chunks:
                return
            while self.nbytes + size > self.max_bytes:
                _, (_, old) = self._chunks.popitem(last=False)
                self.nbytes -= old
            self._chunks[key] = (a, size)
            self._seen.pop(key, None)
            self.nbytes += size

    def clear(self) -> None:
        with self._lock:
            self._chunks.clear()
            self._seen.clear()
            self.nbytes = 0


def code_version() -> str:
    """Package version plus the git commit of the source tree when available.

    Installed from a wheel there is no tree of ours to ask: git would answer for whatever
    repository holds site-packages (a project's .venv), so the version alone is given."""
    if paths.source_tree() is None:
        return __version__
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{__version__}+g{sha}" if sha else __version__


def _extend_runs(runs: Sequence[Mapping], e0: int, e1: int, entry: Mapping) -> list[dict]:
    """``runs`` ([{"episodes": [first, stop), ...}]) with episodes [e0, e1) described by ``entry``:
    the last run grows when it ends at e0 with the same entry, else a new run is added."""
    runs = [dict(r) for r in runs]
    if "episodes" in entry:
        raise ValueError("a run entry must not hold the key 'episodes' (the store writes that range)")
    entry = json.loads(_canonical(entry))
    if runs and runs[-1]["episodes"][1] == e0 and {k: v for k, v in runs[-1].items() if k != "episodes"} == entry:
        runs[-1]["episodes"] = [runs[-1]["episodes"][0], e1]
    else:
        runs.append({"episodes": [e0, e1], **entry})
    return runs


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def episode_digest(data: Mapping[str, np.ndarray], hidden: Mapping[str, np.ndarray]) -> bytes:
    """sha256 of one episode's columns (names, dtypes, shapes and bytes), fields sorted."""
    h = hashlib.sha256()
    items = [(f"records/{n}", a) for n, a in data.items()]
    items += [(f"hidden/{n}", a) for n, a in hidden.items()]
    for name, a in sorted(items, key=lambda t: t[0]):
        h.update(name.encode())
        if a.dtype == object:
            h.update(b"str" + repr(a.shape).encode())
            for s in a.ravel():
                b = s.encode("utf-8")
                h.update(len(b).to_bytes(8, "little") + b)
        else:
            a = np.ascontiguousarray(a)
            h.update(a.dtype.str.encode() + repr(a.shape).encode())
            h.update(a.tobytes())
    return h.digest()


def content_hash(digests: Iterable[bytes], schema_version: str = SCHEMA_VERSION) -> str:
    """sha256 over the format, the schema version and the (E, 32) per-episode digests."""
    h = hashlib.sha256(f"{FORMAT}/{schema_version}".encode())
    for d in digests:
        h.update(bytes(d))
    return h.hexdigest()


def _plain(a) -> np.ndarray:
    """numpy array with text as Python str objects (zarr returns numpy StringDType)."""
    a = np.asarray(a)
    return a.astype(object) if a.dtype.kind in "TU" else a


def is_url(path: str | os.PathLike) -> bool:
    """True for an fsspec URL ("memory://s.zarr", "file:///data/s.zarr", "zip::..."), not a path."""
    return isinstance(path, str) and ("://" in path or "::" in path)


def read_only_refusal(path: str | os.PathLike) -> str | None:
    """The one-line error for a write to a zip or URL store, or None for a directory path."""
    if is_url(path) or Path(path).suffix.lower() == ".zip":
        return (f"{path}: zip and URL stores are read-only; write to a directory (--out DIR.zarr), then pack it "
                f"with `python -c \"from pbdata.store import zip_store; zip_store('DIR.zarr', 'DIR.zip')\"` "
                "or upload the directory")
    return None


def open_source(path: str | os.PathLike) -> tuple[Path | str, zarr.abc.store.Store]:
    """(location, read-only zarr store) of a directory, a .zip file or an fsspec URL; raise
    StoreError when it is missing, not a zarr v3 store, or the URL's filesystem cannot open."""
    if is_url(path):
        loc: Path | str = path
        try:
            zstore = zarr.storage.FsspecStore.from_url(path, read_only=True)
        except Exception as e:  # fsspec raises ImportError, ValueError, OSError ... by protocol
            raise StoreError(f"{path}: cannot open this URL ({type(e).__name__}: {e}); install the fsspec "
                             "filesystem for its protocol or pass a directory or .zip") from None
    else:
        loc = Path(path)
        if not loc.exists():
            raise StoreError(f"{loc}: no such store; create it with `pbdata generate ... --out {loc}`")
        if loc.is_file():
            if not zipfile.is_zipfile(loc):
                raise StoreError(f"{loc}: a file but not a zip; pass a store directory, a .zip of one or an fsspec URL")
            zstore = sync(zarr.storage.ZipStore.open(loc, mode="r"))  # opened: key checks come before zarr's
        else:
            zstore = zarr.storage.LocalStore(loc, read_only=True)
    if not _has_key(zstore, "zarr.json"):
        root = " at its root (zip from inside the store: `cd STORE && zip -r -0 ../STORE.zip .`)" if (
            isinstance(zstore, zarr.storage.ZipStore)) else ""
        raise StoreError(f"{loc}: not a zarr v3 store (no zarr.json{root}); pass a pbdata store path")
    return loc, zstore


def _has_key(zstore: zarr.abc.store.Store, key: str) -> bool:
    try:
        return bool(sync(zstore.exists(key)))
    except OSError:  # a URL store that cannot be reached reads as absent
        return False


def _missing_keys(zstore: zarr.abc.store.Store, items: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """The (name, key) items whose key ``zstore`` lacks, in order; every check runs concurrently."""
    if isinstance(zstore, zarr.storage.LocalStore):
        # What LocalStore.exists does, without its thread hop per key (10x faster: 2,450 shards of a
        # 100k-record store take 0.07 s, not 0.7 s).
        root = Path(zstore.root)
        return [item for item in items if not (root / item[1]).is_file()]

    async def check() -> list[bool]:
        return await asyncio.gather(*(zstore.exists(k) for _, k in items))

    return [item for item, ok in zip(items, sync(check()), strict=True) if not ok]


def copy_keys(zstore: zarr.abc.store.Store, dst: Path) -> None:
    """Copy every key of ``zstore`` (any source) into a new directory ``dst``, byte for byte and one
    key at a time (peak memory: one shard), leaving out lock and temporary files."""

    async def copy() -> None:
        out = await zarr.storage.LocalStore.open(dst)
        proto = default_buffer_prototype()
        async for key in zstore.list():
            if key.rsplit("/", 1)[-1] == _LOCK or key.endswith((".partial", ".tmp")):
                continue
            await out.set(key, await zstore.get(key, proto))

    dst.mkdir(parents=True)
    sync(copy())


def zip_store(src: str | os.PathLike, dst: str | os.PathLike, compression: int = zipfile.ZIP_STORED) -> Path:
    """Pack the directory store ``src`` into the zip file ``dst`` (readable by ``Store.open``).

    Entries are stored uncompressed by default (shards are zstd-compressed already; zarr's ZipStore
    also reads ``zipfile.ZIP_DEFLATED``); the lock and temporary files are left out. Equivalent to
    ``cd SRC && zip -r -0 DST . -x .writer.lock``. Written to a temporary name, then renamed.
    """
    src, dst = Path(src), Path(dst)
    store = Store.open(src)
    if not src.is_dir():
        raise StoreError(f"{src}: zip_store packs a directory store; this is a zip or URL already")
    if dst.exists():
        raise StoreError(f"{dst}: already exists; remove it or choose another zip path")
    _check_writable(dst)
    tmp = dst.with_name(f".{dst.name}.{uuid.uuid4().hex[:8]}.partial")
    try:
        with zipfile.ZipFile(tmp, "w", compression=compression, allowZip64=True) as z:
            for p in sorted(src.rglob("*")):
                if p.is_file() and p.name != _LOCK and p.suffix not in (".partial", ".tmp"):
                    z.write(p, p.relative_to(src).as_posix())
        os.rename(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    if Store.open(dst).content_hash != store.content_hash:  # cheap: reads zarr.json only
        raise StoreError(f"{dst}: the zip does not read back as {src}; remove it and retry")
    return dst


def _is_store(path: Path) -> bool:
    meta = path / "zarr.json"
    if not meta.is_file():
        return False
    try:
        doc = json.loads(meta.read_text())
    except (OSError, ValueError):
        return False
    return FORMAT == doc.get("attributes", {}).get("pilebelief", {}).get("format")


def _version_fix(path: Path | str, version: Any) -> str:
    """How to read a store of another schema version: migrate an older one, upgrade pbdata for a newer one."""
    def key(v: Any) -> tuple[int, ...] | None:
        try:
            return tuple(int(x) for x in str(v).split("."))
        except ValueError:
            return None
    have, ours = key(version), key(SCHEMA_VERSION)
    if have is not None and have < ours:
        return f"upgrade it with `pbdata migrate {path} --out NEW.zarr`"
    return "it was written by another pbdata release: read it with that release (or a newer pbdata)"


def _check_writable(path: Path) -> None:
    """Raise StoreError unless ``path`` can be created: its nearest existing ancestor must be a
    writable folder (checked first, so a bad --out leaves nothing behind)."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise StoreError(f"{path}: cannot be created, {parent} is a file and not a folder; choose another --out")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise StoreError(f"{path}: cannot be created, {parent} is not writable; choose another --out "
                         "or make that folder writable")


class Store:
    """A transition store. ``Store.open`` reads; ``Store.create`` returns a writer."""

    def __init__(self, path: Path | str, group: zarr.Group, meta: dict, writable: bool, lock=None, zstore=None,
                 chunk_cache_bytes: int | None = None):
        self.path = path  # a Path for directories and zips, the URL string for fsspec stores
        self._zstore = zstore if zstore is not None else group.store
        self._group = group
        self.meta = meta
        self.writable = writable
        self._lock = lock
        self._arrays: dict[str, zarr.Array] = {}
        self._env: dict | None = None  # this writer's environment.describe(), read once
        budget = chunk_cache_budget(chunk_cache_bytes)
        self.chunk_cache: ChunkCache | None = ChunkCache(budget) if budget > 0 else None

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, path: str | os.PathLike, *, chunk_cache_bytes: int | None = None) -> Store:
        """Open a committed store read-only; raise StoreError naming what is wrong.

        path: a store directory, a ``.zip`` of one, or an fsspec URL (``memory://s.zarr``,
        ``file:///data/s.zarr``, ``s3://bucket/s.zarr`` with s3fs installed).
        chunk_cache_bytes: budget of the decoded-chunk cache of record-number reads (module
        docstring; default ``PBDATA_CHUNK_CACHE_MIB`` MiB, else 256 MiB; 0 turns it off)."""
        budget = chunk_cache_budget(chunk_cache_bytes)
        path, group = cls._open_group(path)
        meta = dict(group.attrs.get("pilebelief") or {})
        version = meta.get("schema_version")
        if version != SCHEMA_VERSION:
            raise StoreError(f"{path}: schema version {version}, this pbdata reads {SCHEMA_VERSION}; "
                             + _version_fix(path, version))
        store = cls(path, group, meta, writable=False, chunk_cache_bytes=budget)
        store._check_structure()
        return store

    @staticmethod
    def _open_group(path: str | os.PathLike) -> tuple[Path | str, zarr.Group]:
        """(location, root group) of a pbdata store of any schema version, read-only."""
        path, zstore = open_source(path)
        try:
            group = zarr.open_group(zstore, mode="r")
        except Exception as e:  # zarr raises several types for bad metadata
            raise StoreError(f"{path}: unreadable zarr metadata ({type(e).__name__}); regenerate the store") from e
        if (group.attrs.get("pilebelief") or {}).get("format") != FORMAT:
            raise StoreError(f"{path}: a zarr store but not a pbdata store (no pilebelief attributes)")
        return path, group

    def _array(self, key: str) -> zarr.Array:
        if key not in self._arrays:
            try:
                a = self._group[key]
                # A writer stores every shard, even all-fill ones, so that a missing file means damage.
                self._arrays[key] = a.with_config({"write_empty_chunks": True}) if self.writable else a
            except KeyError as e:
                raise StoreError(f"{self.path}: array '{key}' is missing; regenerate the store") from e
            except Exception as e:
                raise StoreError(f"{self.path}: array '{key}' has unreadable metadata; regenerate the store") from e
        return self._arrays[key]

    def _check_structure(self) -> None:
        """Shapes, dtypes and chunk presence of every array over the committed range."""
        n, e = self.n_records, self.n_episodes
        expected = {f"records/{name}": self._spec(name) for name in self.meta["fields"]}
        for name, (dtype, shape) in self.meta["hidden_fields"].items():
            expected[f"hidden/{name}"] = (np.dtype(dtype), tuple(shape))
        chunks = [c for key, (dtype, shape) in expected.items() for c in self._check_array(key, dtype, shape, n)]
        chunks += self._check_array("episodes/start", np.dtype("int64"), (), e)
        chunks += self._check_array("episodes/digest", np.dtype("uint8"), (32,), e)
        # Key checks (directories, zips and URLs alike), all at once: one by one they cost a
        # round trip each (0.1-1 ms locally, far more on a remote URL).
        for key, chunk in _missing_keys(self._zstore, chunks):
            raise StoreError(
                f"{self.path}: array '{key}' is missing chunk file {chunk}; "
                "the store is damaged, regenerate it (or `pbdata generate ... --resume` from a good copy)"
            )

    def _spec(self, name: str) -> tuple[np.dtype, tuple[int, ...]]:
        f = FIELD_BY_NAME[name]
        return f.np_dtype, f.shape

    def _check_array(self, key: str, dtype: np.dtype, shape: tuple[int, ...], n: int) -> list[tuple[str, str]]:
        """Check the array's dtype and shape; return [(key, shard key)] that must exist for n records."""
        a = self._array(key)
        have_dtype = np.dtype(object) if a.dtype.kind in "OUT" else a.dtype
        if have_dtype != dtype:
            raise StoreError(f"{self.path}: array '{key}' has dtype {a.dtype}, schema says {dtype}; regenerate the store")
        if tuple(a.shape[1:]) != tuple(shape):
            raise StoreError(
                f"{self.path}: array '{key}' has record shape {tuple(a.shape[1:])}, schema says {tuple(shape)}; "
                "regenerate the store"
            )
        if a.shape[0] < n:
            raise StoreError(
                f"{self.path}: array '{key}' holds {a.shape[0]} records but {n} are committed; "
                "the store is truncated, regenerate it"
            )
        return [(key, f"{key}/{a.metadata.encode_chunk_key((shard,) + (0,) * len(shape))}")
                for shard in range(-(-n // RECORD_SHARD))]

    # ----------------------------------------------------------------- creating
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        *,
        generator: str,
        config: Mapping[str, Any],
        optional_fields: Sequence[str] = (),
        hidden_fields: Mapping[str, tuple[str, Sequence[int]]] | None = None,
        grid: CropGrid | None = None,
        mode: str = "create",
        planned_units: int | None = None,
        planned_records: int | None = None,
        provenance: Sequence[Mapping[str, Any]] | None = None,
    ) -> Store:
        """Create (or resume, or overwrite) a store and return it open for appending.

        mode: ``create`` refuses an existing path; ``resume`` reopens a store made with the
        same generator, config and fields and cuts off any uncommitted tail; ``overwrite``
        replaces an existing pbdata store (never a directory that is not one).
        planned_units / planned_records: what the writer sets out to commit (``units_done``
        counts against the first), so a store cut short reads as partial; records may be None
        when unit sizes vary.
        provenance: for a store derived from others (``pbdata.ops``, ``pbdata.migrate``), the steps
        that made it, kept as ``meta["provenance"]`` (outside the content hash).
        """
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if (refusal := read_only_refusal(path)) is not None:
            raise StoreError(refusal)
        path = Path(path)
        _check_writable(path)
        grid = grid or CropGrid()
        fields = list(REQUIRED_FIELDS) + sorted(optional_fields)
        for name in optional_fields:
            if name not in FIELD_BY_NAME or FIELD_BY_NAME[name].required:
                raise SchemaError(f"optional field '{name}' is not an optional schema field")
        hidden = {k: [np.dtype(d).str, list(s)] for k, (d, s) in sorted((hidden_fields or {}).items())}
        meta = {
            "format": FORMAT,
            "schema_version": SCHEMA_VERSION,
            "generator": generator,
            "config": json.loads(_canonical(config)),
            "code_version": code_version(),
            "grid": grid.to_dict(),
            "fields": fields,
            "hidden_fields": hidden,
            "committed": {"records": 0, "episodes": 0, "units": 0},
            "content_hash": content_hash([]),
        }
        if provenance:
            meta["provenance"] = json.loads(_canonical(list(provenance)))
        if planned_units is not None:
            meta["planned"] = {"units": int(planned_units),
                               "records": None if planned_records is None else int(planned_records)}
        if path.exists():
            if mode == "create":
                raise StoreError(f"{path}: already exists; pass --resume to continue it or --overwrite to replace it")
            if not _is_store(path):
                raise StoreError(f"{path}: exists and is not a pbdata store; refusing to touch it, choose another --out")
            if mode == "resume":
                return cls._resume(path, meta)
            lock = cls._acquire(path)
            shutil.rmtree(path)
            lock.release()
        return cls._fresh(path, meta)

    @staticmethod
    def _acquire(path: Path) -> FileLock:
        # timeout 0: a second writer fails at once; not thread-local, as the fcntl lock it replaces.
        lock = FileLock(path / _LOCK, timeout=0, thread_local=False)
        try:
            lock.acquire()
        except Timeout:
            raise StoreError(f"{path}: another process is writing this store; wait for it or stop it") from None
        return lock

    @classmethod
    def _fresh(cls, path: Path, meta: dict) -> Store:
        # Build in a sibling directory and rename: a crash during creation leaves no store.
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
        path.parent.mkdir(parents=True, exist_ok=True)
        group = zarr.open_group(zarr.storage.LocalStore(tmp), mode="w", zarr_format=3)
        for name in meta["fields"]:
            dtype, shape = FIELD_BY_NAME[name].np_dtype, FIELD_BY_NAME[name].shape
            cls._new_array(group, f"records/{name}", str if dtype.kind == "O" else dtype, shape)
        for name, (dtype, shape) in meta["hidden_fields"].items():
            cls._new_array(group, f"hidden/{name}", np.dtype(dtype), tuple(shape))
        cls._new_array(group, "episodes/start", np.dtype("int64"), ())
        cls._new_array(group, "episodes/digest", np.dtype("uint8"), (32,))
        group.attrs["pilebelief"] = meta
        os.rename(tmp, path)
        lock = cls._acquire(path)
        group = zarr.open_group(zarr.storage.LocalStore(path), mode="r+")
        return cls(path, group, meta, writable=True, lock=lock)

    @staticmethod
    def _new_array(group: zarr.Group, key: str, dtype, shape: tuple[int, ...]) -> None:
        group.create_array(
            key,
            shape=(0, *shape),
            dtype=dtype,
            chunks=(RECORD_CHUNK, *shape),
            shards=(RECORD_SHARD, *shape),
            compressors=ZstdCodec(level=3),
        )

    @classmethod
    def _resume(cls, path: Path, meta: dict) -> Store:
        lock = cls._acquire(path)
        try:
            old = cls.open(path)
        except StoreError:
            lock.release()
            raise
        for key in ("generator", "config", "fields", "hidden_fields", "grid"):
            if _canonical(old.meta[key]) != _canonical(meta[key]):
                lock.release()
                raise StoreError(
                    f"{path}: was made with a different {key}; rerun with the original flags, "
                    "or pass --overwrite to replace it"
                )
        for p in path.rglob("*.partial"):  # temp files of a write killed mid-rename
            p.unlink()
        group = zarr.open_group(zarr.storage.LocalStore(path), mode="r+")
        store = cls(path, group, old.meta, writable=True, lock=lock)
        store._truncate_tail()
        if "planned" in meta and "planned" not in store.meta:  # a store made before plans were recorded
            store.meta = dict(store.meta, planned=meta["planned"])
            group.attrs["pilebelief"] = store.meta
        return store

    def _truncate_tail(self) -> None:
        n, e = self.n_records, self.n_episodes
        for key in self._all_keys():
            a = self._array(key)
            keep = e if key.startswith("episodes/") else n
            if a.shape[0] != keep:
                a.resize((keep, *a.shape[1:]))

    def _all_keys(self) -> list[str]:
        keys = [f"records/{n}" for n in self.meta["fields"]]
        keys += [f"hidden/{n}" for n in self.meta["hidden_fields"]]
        return keys + ["episodes/start", "episodes/digest"]

    def close(self) -> None:
        if self.chunk_cache is not None:
            self.chunk_cache.clear()
        if self._lock is not None:
            self._lock.release()
            self._lock = None
        if isinstance(self._zstore, zarr.storage.ZipStore):
            self._zstore.close()
        self.writable = False

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ writing
    def append(self, episodes: Sequence[Episode], units_done: int | None = None,
               made_on: Mapping[str, Any] | None = None) -> None:
        """Write whole episodes and commit them as one batch.

        ``units_done`` records a generator's progress in the same atomic commit. ``made_on``
        (JSON-able, e.g. the GPU and library versions that simulated them) is kept per run of
        consecutive episodes in ``meta["made_on"]``: [{"episodes": [first, stop), ...}, ...];
        this process's ``pbdata.environment.describe()`` (library versions, CPU model) is kept the
        same way in ``meta["environment"]``.
        """
        if not self.writable:
            raise StoreError(f"{self.path}: opened read-only; use Store.create(..., mode='resume') to append")
        if not episodes:
            return
        data_cols, hidden_cols, digests, lengths = {}, {}, [], []
        last_id = self._last_episode_id()
        for ep in episodes:
            data, hidden = ep.columns()
            self._check_episode_fields(data, hidden)
            eid = int(data["episode_id"][0])
            if last_id is not None and eid <= last_id:
                raise SchemaError(f"field 'episode_id': expected > {last_id} (increasing, unique), got {eid}")
            last_id = eid
            digests.append(np.frombuffer(episode_digest(data, hidden), dtype=np.uint8))
            lengths.append(len(ep))
            for n, a in data.items():
                data_cols.setdefault(n, []).append(a)
            for n, a in hidden.items():
                hidden_cols.setdefault(n, []).append(a)
        n0, e0 = self.n_records, self.n_episodes
        n_new = sum(lengths)
        starts = n0 + np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        writes = {f"records/{n}": np.concatenate(v) for n, v in data_cols.items()}
        writes |= {f"hidden/{n}": np.concatenate(v) for n, v in hidden_cols.items()}
        for key, a in writes.items():
            self._write(key, n0, a)
        self._write("episodes/start", e0, starts)
        self._write("episodes/digest", e0, np.stack(digests))
        all_digests = np.concatenate([self.read_digests(), np.stack(digests)])
        meta = dict(self.meta)
        meta["committed"] = {
            "records": n0 + n_new,
            "episodes": e0 + len(episodes),
            "units": self.units_done if units_done is None else int(units_done),
        }
        meta["content_hash"] = content_hash(all_digests)
        e1 = e0 + len(episodes)
        if made_on is not None:
            meta["made_on"] = _extend_runs(meta.get("made_on", []), e0, e1, made_on)
        meta["environment"] = _extend_runs(meta.get("environment", []), e0, e1, self._environment())
        self._group.attrs["pilebelief"] = meta  # the commit point: one atomic zarr.json rename
        self.meta = meta

    def _environment(self) -> dict:
        if self._env is None:  # once per writer: /proc and package metadata cost milliseconds a commit
            self._env = environment.describe()
        return self._env

    def _check_episode_fields(self, data: Mapping, hidden: Mapping) -> None:
        if set(data) != set(self.meta["fields"]):
            extra = sorted(set(data) - set(self.meta["fields"]))
            missing = sorted(set(self.meta["fields"]) - set(data))
            raise SchemaError(f"episode fields do not match the store: missing {missing}, extra {extra}")
        declared = self.meta["hidden_fields"]
        if set(hidden) != set(declared):
            raise SchemaError(f"hidden fields {sorted(hidden)} do not match the store's {sorted(declared)}")
        for n, a in hidden.items():
            dtype, shape = declared[n]
            if a.shape[1:] != tuple(shape) or a.dtype.kind != np.dtype(dtype).kind:
                raise SchemaError(
                    f"hidden field '{n}': expected {np.dtype(dtype)} {tuple(shape)}, got {a.dtype} {a.shape[1:]}"
                )
            hidden[n] = a.astype(np.dtype(dtype), copy=False)

    def _write(self, key: str, start: int, values: np.ndarray) -> None:
        a = self._array(key)
        stop = start + len(values)
        if a.shape[0] != start:
            a.resize((start, *a.shape[1:]))
        a.resize((stop, *a.shape[1:]))
        a[start:stop] = values

    def _last_episode_id(self) -> int | None:
        e = self.n_episodes
        if e == 0:
            return None
        first = int(self._array("episodes/start")[e - 1])
        return int(self._array("records/episode_id")[first])

    # ------------------------------------------------------------------ reading
    @property
    def n_records(self) -> int:
        return int(self.meta["committed"]["records"])

    @property
    def n_episodes(self) -> int:
        return int(self.meta["committed"]["episodes"])

    @property
    def units_done(self) -> int:
        """Generator work units committed so far (see pbdata.generate)."""
        return int(self.meta["committed"].get("units", 0))

    @property
    def planned_units(self) -> int | None:
        """Units the writer set out to commit; None for a store made before plans were recorded."""
        planned = self.meta.get("planned")
        return None if planned is None else int(planned["units"])

    @property
    def planned_records(self) -> int | None:
        """Records of the whole plan; None when unknown (unit sizes vary, or no plan recorded)."""
        planned = self.meta.get("planned") or {}
        return None if planned.get("records") is None else int(planned["records"])

    @property
    def complete(self) -> bool | None:
        """True when every planned unit is committed, False for a partial store, None when unknown."""
        planned = self.planned_units
        return None if planned is None else self.units_done >= planned

    def partial_problem(self) -> str | None:
        """One line saying that the store is partial and how to finish it, or None."""
        if self.complete is not False:
            return None
        of = f" of {self.planned_records:,}" if self.planned_records is not None else ""
        cfg = self.config
        made = ", ".join(f"{k} {cfg[k]}" for k in ("scale", "seed") if k in cfg)
        return (f"{self.path}: partial store: {self.n_records:,}{of} records, {self.units_done:,} of "
                f"{self.planned_units:,} units ({self.meta['generator']}{', ' + made if made else ''}); "
                "finish it by rerunning its `pbdata generate` command with --resume")

    @property
    def content_hash(self) -> str:
        return self.meta["content_hash"]

    @property
    def config(self) -> dict:
        return self.meta["config"]

    @property
    def fields(self) -> list[str]:
        return list(self.meta["fields"])

    @property
    def hidden_fields(self) -> list[str]:
        return list(self.meta["hidden_fields"])

    @property
    def grid(self) -> CropGrid:
        return CropGrid.from_dict(self.meta["grid"])

    # ------------------------------------------------------------- annotations
    def annotation(self, name: str) -> Any | None:
        """The root attribute ``name`` that ``annotate`` wrote (None when absent), read fresh
        from the store so another process's annotation is seen."""
        self._check_annotation_name(name)
        try:
            group = zarr.open_group(self._zstore, mode="r")
        except Exception:  # a URL that went away: nothing to read
            return None
        return group.attrs.get(name)

    def annotate(self, name: str, value: Any) -> None:
        """Write the JSON value ``value`` as root attribute ``name`` beside the store's
        ``pilebelief`` attributes: a derived fact (e.g. statistics) that leaves the records and the
        content hash unchanged. Holds the writer lock while writing; zip and URL stores are
        read-only (StoreError), and so is a store whose writer is running."""
        self._check_annotation_name(name)
        if (refusal := read_only_refusal(self.path)) is not None:
            raise StoreError(refusal)
        if self.writable:  # through the writer's own group, so its next commit keeps the annotation
            self._group.attrs[name] = value
            return
        lock = self._acquire(Path(self.path))
        try:
            zarr.open_group(zarr.storage.LocalStore(self.path), mode="r+").attrs[name] = value
        finally:
            lock.release()

    @staticmethod
    def _check_annotation_name(name: str) -> None:
        if name == "pilebelief" or not name:
            raise StoreError(f"annotation name {name!r}: reserved for the store's own attributes; "
                             "use a name of your own, e.g. 'pilebelief_stats'")

    def read(self, name: str, sel: slice | Sequence[int] | np.ndarray = slice(None)) -> np.ndarray:
        """Read committed records of data field ``name``; ``sel`` is a slice or record numbers."""
        if name not in self.meta["fields"]:
            raise StoreError(f"{self.path}: no data field '{name}'; fields: {', '.join(self.meta['fields'])}")
        return self._read(f"records/{name}", sel, self.n_records)

    def read_hidden(self, name: str, sel: slice | Sequence[int] | np.ndarray = slice(None)) -> np.ndarray:
        """Read simulator state models never receive (kept apart in ``hidden/``)."""
        if name not in self.meta["hidden_fields"]:
            raise StoreError(f"{self.path}: no hidden field '{name}'; hidden: {', '.join(self.meta['hidden_fields'])}")
        return self._read(f"hidden/{name}", sel, self.n_records)

    def read_digests(self) -> np.ndarray:
        return self._read("episodes/digest", slice(None), self.n_episodes)

    def episode_starts(self) -> np.ndarray:
        """(E + 1,) record numbers where episodes start, with n_records appended."""
        return np.append(self._read("episodes/start", slice(None), self.n_episodes), self.n_records)

    def _read(self, key: str, sel, n: int) -> np.ndarray:
        a = self._array(key)
        try:
            if isinstance(sel, slice):
                start, stop, step = sel.indices(n)
                if step > 0:
                    return _plain(a[start:stop:step])
                sel = np.arange(start, stop, step)  # zarr slices step forward only
            idx = np.asarray(sel, dtype=np.int64)
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise StoreError(f"{self.path}: record numbers must be in [0, {n}), got {idx.min()}..{idx.max()}")
            if idx.size == 0:
                return _plain(a[0:0])
            if self.chunk_cache is not None:
                return self._read_cached(key, a, idx, n)
            return _plain(a.get_orthogonal_selection((idx,) + (slice(None),) * (a.ndim - 1)))
        except StoreError:
            raise
        except Exception as e:
            raise StoreError(
                f"{self.path}: array '{key}' could not be decoded ({type(e).__name__}: {e}); "
                "a chunk is truncated or corrupt, regenerate the store"
            ) from e

    def _read_cached(self, key: str, a: zarr.Array, idx: np.ndarray, n: int) -> np.ndarray:
        """``a``'s records ``idx`` (all in [0, n)) as ``get_orthogonal_selection`` returns them, from
        the chunk cache where it holds them and else with one zarr read: whole chunks where a record
        is asked for again (then kept), only the asked-for records of the others."""
        cache, size = self.chunk_cache, int(a.chunks[0])
        cids = idx // size
        order = np.argsort(cids, kind="stable")
        uniq, first = np.unique(cids[order], return_index=True)
        bounds = np.append(first, len(idx))
        row_bytes = a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64))
        have: dict[int, np.ndarray] = {}  # chunk -> its decoded records from its start
        whole: list[tuple[int, tuple]] = []  # (chunk, cache key) to read whole and keep
        wanted: dict[int, np.ndarray] = {}  # chunk -> the sorted records to read of it, uncached
        room = cache.max_bytes
        for j, c in enumerate(uniq.tolist()):
            ck = (key, c, min((c + 1) * size, n))
            hit = cache.get(ck)
            if hit is not None:
                have[c] = hit
                continue
            rows = np.unique(idx[order[bounds[j]:bounds[j + 1]]])
            if cache.repeated(ck, rows - c * size) and (ck[2] - c * size) * row_bytes <= room:
                whole.append((c, ck))
                room -= (ck[2] - c * size) * row_bytes
            else:
                wanted[c] = rows
        parts = [np.arange(c * size, ck[2]) for c, ck in whole] + list(wanted.values())
        picked: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # chunk -> (records, values), uncached
        if parts:
            rows = np.sort(np.concatenate(parts))  # disjoint chunks: unique already
            if rows[-1] - rows[0] + 1 == len(rows):
                block = _plain(a[int(rows[0]):int(rows[-1]) + 1])
            else:
                block = _plain(a.get_orthogonal_selection((rows,) + (slice(None),) * (a.ndim - 1)))
            for c, ck in whole:
                lo = int(np.searchsorted(rows, c * size))
                chunk = block[lo:lo + ck[2] - c * size]
                if len(chunk) < len(block):  # a copy: a kept chunk must not pin the whole block
                    chunk = chunk.copy()
                cache.put(ck, chunk)
                have[c] = chunk
            for c, r in wanted.items():
                lo = int(np.searchsorted(rows, r[0]))
                picked[c] = (r, block[lo:lo + len(r)])
        sample = next(iter(have.values())) if have else next(iter(picked.values()))[1]
        out = np.empty((len(idx), *sample.shape[1:]), dtype=sample.dtype)
        for j, c in enumerate(uniq.tolist()):
            pos = order[bounds[j]:bounds[j + 1]]
            if c in have:
                out[pos] = have[c][idx[pos] - c * size]
            else:
                r, values = picked[c]
                out[pos] = values[np.searchsorted(r, idx[pos])]
        return out

    def index(self) -> pd.DataFrame:
        """Scalar fields and outcome components of all committed records, one row each."""
        cols = {n: self.read(n) for n in SCALAR_FIELDS if n in self.meta["fields"]}
        outcome = self.read("outcome")
        for j, n in enumerate(OUTCOME_NAMES):
            cols[n] = outcome[:, j]
        df = pd.DataFrame(cols)
        df.index.name = "record"
        return df

    # --------------------------------------------------------------- validation
    def validate(self) -> list[str]:
        """Full check: decode everything, schema, NaN policies, episode structure, hashes."""
        problems: list[str] = []
        n = self.n_records
        cols: dict[str, np.ndarray] = {}
        for name in self.meta["fields"]:
            try:
                cols[name] = check_array(FIELD_BY_NAME[name], self.read(name), (n,))
            except (StoreError, SchemaError) as e:
                problems.append(str(e))
        hidden: dict[str, np.ndarray] = {}
        for name in self.meta["hidden_fields"]:
            try:
                hidden[name] = self.read_hidden(name)
            except StoreError as e:
                problems.append(str(e))
        try:
            starts = self.episode_starts()
            stored = self.read_digests()
        except StoreError as e:
            return problems + [str(e)]
        if problems:
            return problems
        problems += nan_problems(cols)
        if np.any(np.diff(starts) <= 0) or starts[0] != 0:
            return problems + [f"{self.path}: episodes/start is not increasing from 0; regenerate the store"]
        for e in range(self.n_episodes):
            lo, hi = starts[e], starts[e + 1]
            eid = int(cols["episode_id"][lo])
            if not np.array_equal(cols["scoop_index"][lo:hi], np.arange(1, hi - lo + 1)):
                problems.append(f"episode {eid}: scoop_index is not 1..{hi - lo}")
            if np.any(cols["episode_id"][lo:hi] != eid):
                problems.append(f"episode {eid}: records {lo}..{hi - 1} carry several episode ids")
            d = episode_digest({k: v[lo:hi] for k, v in cols.items()}, {k: v[lo:hi] for k, v in hidden.items()})
            if d != bytes(stored[e]):
                problems.append(f"episode {eid}: content does not match its digest (records {lo}..{hi - 1} changed)")
        if content_hash(stored) != self.content_hash:
            problems.append(f"{self.path}: content_hash attribute does not match the episode digests")
        return problems
