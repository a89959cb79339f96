"""Editing collections: select, merge, export and per-field statistics, all streaming.

Each operation reads its inputs a batch of records at a time (``batch_records``, default one
shard of 1024 records) and writes derived stores through ``Store.create`` / ``Store.append``,
so peak memory is a few batches plus the scalar index (one row per record).

Rules:
- ``select`` keeps, of every episode with a matching record, its records 1..t_last (t_last the
  last matching scoop): earlier records stay because they are the matching records' history,
  and ``scoop_index`` stays 1..n. A ``TransitionView`` over the derived store therefore gives
  the matched records exactly the batches it gives them over the parent. Episodes kept whole
  keep their digests, so their content is provably the parent's.
- ``merge`` orders episodes by (episode_id, digest); where ids collide, the smallest digest
  keeps the id and the others get fresh ids above every input's largest, in the same order;
  an episode identical in two inputs (same digest) is kept once. The output and its content
  hash depend only on the set of input episodes, never on the argument order.
- ``merge`` joins matched groups only where the inputs share an episode of the group; unrelated
  groups that happen to carry one label are relabelled (``_matched_groups``).
- Every derived store's ``meta["provenance"]`` is a list of steps (as ``pbdata migrate`` writes):
  the operation, its arguments, each parent's location, content hash, version, generator and own
  provenance, and the code version. Its generator and config are the parents' when they share
  them (a selection reads as the data it came from), else ``pbdata.merge`` with each parent's.

Bad input raises ``OpsError`` (one line, the CLI exits 2) before anything is written.

The streaming pieces are public for other writers of derived stores (``pbdata.ops_perf.replicate``):
``read_records`` (every field of a run of records) and ``batch_groups`` (episodes into write batches).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pbdata import splits
from pbdata.errors import PbdataError
from pbdata.schema import FIELD_BY_NAME, OUTCOME_NAMES, REQUIRED_FIELDS, SCALAR_FIELDS
from pbdata.store import RECORD_SHARD, Store, code_version, is_url, read_only_refusal

STATS_ATTR = "pilebelief_stats"
QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
HIST_BINS = 4096
CROP_FIELDS = ("pre_height_m", "post_height_m", "pre_valid", "post_valid")
EXPORT_FORMATS = ("parquet", "npz")


class OpsError(PbdataError):
    """Bad input to select, merge, export or stats (the CLI prints it and exits 2)."""


class EpisodeColumns:
    """An episode as columns, for ``Store.append`` (which needs ``len`` and ``columns()``)."""

    __slots__ = ("data", "hidden")

    def __init__(self, data: dict[str, np.ndarray], hidden: dict[str, np.ndarray]):
        self.data, self.hidden = data, hidden

    def __len__(self) -> int:
        return len(self.data["episode_id"])

    def columns(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        return dict(self.data), dict(self.hidden)


def _parent(store: Store) -> dict:
    """A parent as a provenance entry names it: where it was read, its hash, version and generator,
    and its own provenance (so a derived store's history reaches the generated stores)."""
    out = {"location": str(store.path), "content_hash": store.content_hash, "generator": store.meta["generator"],
           "schema_version": store.meta["schema_version"]}
    if store.meta.get("provenance"):
        out["provenance"] = store.meta["provenance"]
    return out


def _step(operation: str, arguments: Mapping, parents: Sequence[Store], **facts) -> dict:
    """One provenance entry (``meta["provenance"]``, the same shape ``pbdata migrate`` writes)."""
    return {"operation": operation, "arguments": dict(arguments),
            "parents": sorted((_parent(p) for p in parents), key=lambda p: p["content_hash"]),
            "code_version": code_version(), **facts}


def _origin(stores: Sequence[Store]) -> tuple[str, dict]:
    """(generator, config) of a derived store: the parents' own when they share them, so tables
    and ``pbdata info`` read a selection as the data it came from; else ``pbdata.merge`` and the
    parents' configs by content hash."""
    generators = {s.meta["generator"] for s in stores}
    configs = {json.dumps(s.config, sort_keys=True) for s in stores}
    if len(generators) == 1 and len(configs) == 1:
        return stores[0].meta["generator"], stores[0].config
    ordered = sorted(stores, key=lambda s: s.content_hash)
    return "pbdata.merge", {"merged": [{"content_hash": s.content_hash, "generator": s.meta["generator"],
                                        "config": s.config} for s in ordered]}


def _check_out(out: str | os.PathLike, overwrite: bool, inputs: Sequence[Store] = (), store: bool = True) -> Path:
    """``out`` as a local path, refused (OpsError) when it is a URL, a zip store (``store``), one of
    the inputs, or an existing path without ``overwrite``: checked before anything is written."""
    if store and (refusal := read_only_refusal(out)) is not None:
        raise OpsError(refusal)
    if is_url(out):  # Path() would turn "memory://x" into a local folder "memory:/x"
        raise OpsError(f"{out}: exports are written to local files; pass a local path as --out")
    out = Path(out)
    if any(out.resolve() == Path(s.path).resolve() for s in inputs):
        raise OpsError(f"{out}: is also an input; write to another --out")
    if out.exists() and not overwrite:
        raise OpsError(f"{out}: already exists; pass --overwrite to replace it or choose another --out")
    return out


def _create_like(stores: Sequence[Store], out: Path, step: dict, overwrite: bool, records: int,
                 batches: int) -> Store:
    store = stores[0]
    optional = [n for n in store.fields if n not in REQUIRED_FIELDS]
    hidden = {n: (d, tuple(s)) for n, (d, s) in store.meta["hidden_fields"].items()}
    generator, config = _origin(stores)
    return Store.create(out, generator=generator, config=config, optional_fields=optional, hidden_fields=hidden,
                        grid=store.grid, mode="overwrite" if overwrite else "create", planned_units=batches,
                        planned_records=records, provenance=[step])


def read_records(store: Store, rows: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(data, hidden): every data and hidden field of record numbers ``rows`` (increasing, non-empty),
    (len(rows), ...) each; one slice read per field when ``rows`` are consecutive. The streaming read
    of every operation here and of ``pbdata.ops_perf.replicate``."""
    lo, hi = int(rows[0]), int(rows[-1]) + 1
    sel: slice | np.ndarray = slice(lo, hi) if hi - lo == len(rows) else rows
    data = {n: store.read(n, sel) for n in store.fields}
    hidden = {n: store.read_hidden(n, sel) for n in store.hidden_fields}
    return data, hidden


def batch_groups(lengths: Sequence[int], batch_records: int) -> list[list[int]]:
    """Positions 0..len(lengths)-1 of consecutive items (e.g. episodes of ``lengths`` records) grouped so each
    group holds <= ``batch_records`` records, or one item where a single item holds more: the write batches
    of every operation here and of ``pbdata.ops_perf.replicate``."""
    out, cur, n = [], [], 0
    for i, k in enumerate(lengths):
        if cur and n + k > batch_records:
            out.append(cur)
            cur, n = [], 0
        cur.append(i)
        n += k
    return out + ([cur] if cur else [])


# ----------------------------------------------------------------------------- select
def _values(index: pd.DataFrame, column: str, wanted: Sequence, flag: str) -> np.ndarray:
    have = index[column].to_numpy()
    known = sorted(set(have.tolist()))
    unknown = [w for w in wanted if w not in set(known)]
    if unknown:
        raise OpsError(f"{flag} {unknown[0]}: not in this store; it holds {', '.join(map(str, known))}")
    return np.isin(have, list(wanted))


def record_split(store: Store, index: pd.DataFrame, seed: int = 0) -> np.ndarray:
    """(N,) split name per record: the store's named split (field ``split``) when it has one,
    else ``splits.segment_split(index, seed)``."""
    return splits.named_split(index) if "split" in index else splits.segment_split(index, seed)


def select(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    material_group: Sequence[int] = (),
    source: Sequence[str] = (),
    scenario: Sequence[str] = (),
    collection: Sequence[str] = (),
    valid: bool | None = None,
    scoop_min: int | None = None,
    scoop_max: int | None = None,
    episode: Sequence[int] = (),
    split: Sequence[str] = (),
    split_seed: int = 0,
    overwrite: bool = False,
    batch_records: int = RECORD_SHARD,
) -> Store:
    """Write the records of ``src`` matching every given filter (and their history) to ``out``."""
    store = Store.open(src)
    out = _check_out(out, overwrite, [store])
    index = store.index()
    mask = np.ones(len(index), dtype=bool)
    for column, wanted, flag in (("material_group", material_group, "--material-group"), ("source", source, "--source"),
                                 ("scenario", scenario, "--scenario"), ("collection", collection, "--collection"),
                                 ("episode_id", episode, "--episode")):
        if wanted:
            mask &= _values(index, column, wanted, flag)
    if split:
        names = record_split(store, index, split_seed)
        mask &= _values(pd.DataFrame({"split": names}), "split", split, "--split")
    if valid is not None:
        mask &= index["valid"].to_numpy().astype(bool) == valid
    t = index["scoop_index"].to_numpy()
    if scoop_min is not None:
        mask &= t >= scoop_min
    if scoop_max is not None:
        mask &= t <= scoop_max
    matched = np.flatnonzero(mask)
    if not matched.size:
        raise OpsError(f"select: no record of {store.path} matches these filters; `pbdata info {store.path}` "
                       "lists its groups, sources and scenarios")
    starts = store.episode_starts()
    ep_of = np.searchsorted(starts, matched, side="right") - 1
    last = pd.Series(matched).groupby(ep_of).max()  # episode -> its last matching record
    ranges = [(int(starts[e]), int(r) + 1) for e, r in last.items()]  # records 1..t_last of each episode
    total = sum(hi - lo for lo, hi in ranges)
    groups = batch_groups([hi - lo for lo, hi in ranges], batch_records)
    args = {"material_group": list(material_group), "source": list(source), "scenario": list(scenario),
            "collection": list(collection), "valid": valid, "scoop_min": scoop_min, "scoop_max": scoop_max,
            "episode": list(episode), "split": list(split), "split_seed": split_seed}
    step = _step("select", args, [store],
                 records={"matched": int(matched.size), "history_context": total - int(matched.size)})
    with _create_like([store], out, step, overwrite, total, len(groups)) as dst:
        for u, group in enumerate(groups, start=1):
            rows = np.concatenate([np.arange(*ranges[i]) for i in group])
            data, hidden = read_records(store, rows)
            eps, pos = [], 0
            for i in group:
                k = ranges[i][1] - ranges[i][0]
                eps.append(EpisodeColumns({n: a[pos:pos + k] for n, a in data.items()},
                                    {n: a[pos:pos + k] for n, a in hidden.items()}))
                pos += k
            dst.append(eps, units_done=u)
    return Store.open(out)


# ------------------------------------------------------------------------------ merge
def schema_version_of(path: str | os.PathLike) -> str | None:
    """The schema version a store's zarr.json declares, without opening it (None if unreadable)."""
    try:
        doc = json.loads((Path(path) / "zarr.json").read_text())
    except (OSError, ValueError):
        return None
    return doc.get("attributes", {}).get("pilebelief", {}).get("schema_version")


def merge(inputs: Sequence[str | os.PathLike], out: str | os.PathLike, *, overwrite: bool = False,
          batch_records: int = RECORD_SHARD) -> Store:
    """Write every episode of ``inputs`` to ``out``, ids unique, order-independent (module docstring)."""
    if len(inputs) < 2:
        raise OpsError("merge: give at least two stores, e.g. `pbdata merge A B --out C`")
    versions = {str(p): schema_version_of(p) for p in inputs}
    if len(set(versions.values())) > 1:
        listed = ", ".join(f"{p} is {v}" for p, v in versions.items())
        raise OpsError(f"merge: stores of several schema versions ({listed}); migrate the older ones first "
                       "with `pbdata migrate STORE --out NEW`")
    stores = [Store.open(p) for p in inputs]
    out = _check_out(out, overwrite, stores)
    first = stores[0]
    for s in stores[1:]:
        for what, a, b in (("fields", first.fields, s.fields), ("hidden fields", first.meta["hidden_fields"],
                           s.meta["hidden_fields"]), ("crop grid", first.meta["grid"], s.meta["grid"])):
            if a != b:
                raise OpsError(f"merge: {s.path} has other {what} than {first.path}; merge stores of one kind "
                               "(e.g. MiniSlope with MiniSlope)")
    entries = {}  # (episode_id, digest hex) -> (store number, episode number, length); duplicates kept once
    for i, s in enumerate(stores):
        starts = s.episode_starts()
        ids = s.read("episode_id", starts[:-1])
        for e, (eid, d) in enumerate(zip(ids, s.read_digests())):
            entries.setdefault((int(eid), bytes(d).hex()), (i, e, int(starts[e + 1] - starts[e])))
    keys = sorted(entries)
    next_id = max(k[0] for k in keys) + 1
    new_id, renamed, seen = {}, [], set()
    for key in keys:  # sorted by (id, digest): the first of each id keeps it
        if key[0] in seen:
            new_id[key] = next_id
            s = stores[entries[key][0]]
            renamed.append({"parent": s.content_hash, "episode_id": key[0], "new_episode_id": next_id})
            next_id += 1
        else:
            new_id[key] = key[0]
            seen.add(key[0])
    order = sorted(keys, key=lambda k: new_id[k])
    total = sum(entries[k][2] for k in order)
    groups = batch_groups([entries[k][2] for k in order], batch_records)
    relabel, regrouped = _matched_groups(stores)
    step = _step("merge", {"inputs": len(stores)}, stores, renamed=renamed, regrouped=regrouped,
                 duplicates_dropped=sum(s.n_episodes for s in stores) - len(keys))
    with _create_like(stores, out, step, overwrite, total, len(groups)) as dst:
        for u, group in enumerate(groups, start=1):
            dst.append(_merge_batch(stores, [order[j] for j in group], entries, new_id, relabel), units_done=u)
    return Store.open(out)


def _matched_groups(stores: Sequence[Store]) -> tuple[list[dict[int, int]], list[dict]]:
    """Per input, {matched_group label -> new label} for labels that must change, and the record of it.

    A label of two inputs names one group when the two share an episode (same digest: one
    parent's group, selected or copied twice); otherwise the groups are unrelated and must not
    join. Of the unrelated groups under one label, the one whose smallest episode digest is
    smallest keeps it and the others get fresh labels above every input's largest, in that order,
    so the result does not depend on the order of the inputs."""
    members: dict[int, list[tuple[int, set[bytes]]]] = {}  # label -> [(input, digests of its episodes)]
    top = -1
    for i, s in enumerate(stores):
        starts = s.episode_starts()
        group = s.read("matched_group")
        digests = [bytes(d) for d in s.read_digests()]
        ep = np.searchsorted(starts, np.arange(s.n_records), side="right") - 1
        by_label: dict[int, set[bytes]] = {}
        for label, e in set(zip(group[group >= 0].tolist(), ep[group >= 0].tolist())):
            by_label.setdefault(label, set()).add(digests[e])
        for label, ds in by_label.items():
            members.setdefault(label, []).append((i, ds))
        top = max(top, int(group.max(initial=-1)))
    relabel: list[dict[int, int]] = [{} for _ in stores]
    regrouped, fresh = [], top + 1
    for label in sorted(members):
        clusters: list[tuple[set[int], set[bytes]]] = []  # inputs and digests of one real group
        for i, ds in members[label]:
            hit = [c for c in clusters if c[1] & ds]
            merged = ({i}.union(*(c[0] for c in hit)), ds.union(*(c[1] for c in hit)))
            clusters = [c for c in clusters if not any(c is h for h in hit)] + [merged]
        clusters.sort(key=lambda c: min(c[1]))
        for inputs, _ in clusters[1:]:
            for i in sorted(inputs):
                relabel[i][label] = fresh
                regrouped.append({"parent": stores[i].content_hash, "matched_group": label, "new_matched_group": fresh})
            fresh += 1
    return relabel, sorted(regrouped, key=lambda r: (r["new_matched_group"], r["parent"]))


def _merge_batch(stores, keys, entries, new_id, relabel) -> list[EpisodeColumns]:
    """The episodes ``keys`` as columns, read with one call per field and input store."""
    by_store: dict[int, list] = {}
    for key in keys:
        by_store.setdefault(entries[key][0], []).append(key)
    columns = {}
    for i, ks in by_store.items():
        s = stores[i]
        starts = s.episode_starts()
        ks = sorted(ks, key=lambda k: entries[k][1])
        rows = np.concatenate([np.arange(starts[entries[k][1]], starts[entries[k][1] + 1]) for k in ks])
        data, hidden = read_records(s, rows)
        pos = 0
        for k in ks:
            n = entries[k][2]
            d = {f: a[pos:pos + n] for f, a in data.items()}
            if new_id[k] != k[0]:
                d["episode_id"] = np.full(n, new_id[k], dtype=d["episode_id"].dtype)
            if relabel[i]:
                g = d["matched_group"]
                d["matched_group"] = np.array([relabel[i].get(int(x), int(x)) for x in g], dtype=g.dtype)
            columns[k] = EpisodeColumns(d, {f: a[pos:pos + n] for f, a in hidden.items()})
            pos += n
    return [columns[k] for k in keys]


# ----------------------------------------------------------------------------- export
def _table_columns(store: Store) -> list[tuple[str, str, int | None]]:
    """(column, field, component or None): scalars, then vector fields one column a component."""
    cols = [(n, n, None) for n in SCALAR_FIELDS if n in store.fields]
    cols += [(c, "outcome", j) for j, c in enumerate(OUTCOME_NAMES)]  # bare names, as in Store.index()
    for name in ("outcome_measured", "action", "action_to_world"):
        cols += [(f"{name}_{c}", name, j) for j, c in enumerate(FIELD_BY_NAME[name].components)]
    return cols


def _chunks(n: int, batch_records: int) -> Iterator[slice]:
    for lo in range(0, n, batch_records):
        yield slice(lo, min(n, lo + batch_records))


class _NpzWriter:
    """Writes an .npz one array at a time, each from chunks, without holding the array."""

    def __init__(self, path: Path):
        self.zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1, allowZip64=True)

    def array(self, name: str, dtype: np.dtype, shape: tuple[int, ...], chunks: Iterator[np.ndarray]) -> None:
        with self.zip.open(f"{name}.npy", "w", force_zip64=True) as f:
            header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
            np.lib.format.write_array_header_2_0(f, header)
            for c in chunks:
                f.write(np.ascontiguousarray(c, dtype=dtype).tobytes())

    def close(self) -> None:
        self.zip.close()


def _column(store: Store, field: str, j: int | None, sl: slice) -> np.ndarray:
    a = store.read(field, sl)
    return a if j is None else a[:, j]


def export(src: str | os.PathLike, out: str | os.PathLike, fmt: str, *, overwrite: bool = False,
           batch_records: int = RECORD_SHARD) -> list[Path]:
    """Write the table (scalars, outcomes, actions, transforms) and the crops of ``src``.

    ``parquet``: OUT (one row group per batch) and the crops in OUT with suffix ``.crops.npz``;
    ``npz``: one OUT.npz holding the table columns and the crops ``(N, 33, 25)`` with ``record``.
    """
    if fmt not in EXPORT_FORMATS:
        raise OpsError(f"--format {fmt}: expected one of {', '.join(EXPORT_FORMATS)}")
    if fmt == "parquet":
        try:
            import pyarrow  # noqa: F401  (optional: the export extra)
        except ImportError:
            raise OpsError("--format parquet needs pyarrow: pip install 'pilebelief[export]' (or pyarrow); "
                           "--format npz needs nothing more") from None
    store = Store.open(src)
    out = _check_out(out, overwrite, store=False)
    paths = [out, _check_out(out.with_suffix(".crops.npz"), overwrite, store=False)] if fmt == "parquet" else [out]
    n = store.n_records
    cols = _table_columns(store)
    tmp = [p.with_name(f".{p.name}.partial") for p in paths]  # renamed at the end: a failure leaves nothing
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        if fmt == "parquet":
            _write_parquet(store, cols, tmp[0], batch_records)
            crops = _NpzWriter(tmp[1])
        else:
            crops = _NpzWriter(tmp[0])
            for name, field, j in cols:
                dtype = FIELD_BY_NAME[field].np_dtype
                if dtype.kind == "O":
                    width = max([1] + [len(s) for s in store.read(field)])
                    dtype = np.dtype(f"<U{width}")
                crops.array(name, dtype, (n,), (_column(store, field, j, sl) for sl in _chunks(n, batch_records)))
        crops.array("record", np.dtype("int64"), (n,), (np.arange(sl.start, sl.stop) for sl in _chunks(n, batch_records)))
        for name in CROP_FIELDS:
            f = FIELD_BY_NAME[name]
            crops.array(name, f.np_dtype, (n, *f.shape), (store.read(name, sl) for sl in _chunks(n, batch_records)))
        crops.close()
        for t, p in zip(tmp, paths):
            os.replace(t, p)
    finally:
        for t in tmp:
            t.unlink(missing_ok=True)
    return paths


def _write_parquet(store: Store, cols, path: Path, batch_records: int) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    writer = None
    meta = {"pilebelief": json.dumps({"source_store": _parent(store)})}
    try:
        for sl in _chunks(store.n_records, batch_records):
            read = {}
            table = {}
            for name, field, j in cols:
                if field not in read:
                    read[field] = store.read(field, sl)
                table[name] = read[field] if j is None else read[field][:, j]
            t = pa.table({k: pa.array(v.tolist() if v.dtype == object else v) for k, v in table.items()})
            if writer is None:
                writer = pq.ParquetWriter(path, t.schema.with_metadata(meta))
            writer.write_table(t)
    finally:
        if writer is not None:
            writer.close()


# ------------------------------------------------------------------------------ stats
class _Moments:
    """Per-component count, mean, M2 (Chan et al.'s parallel update), min, max, and a histogram
    whose range doubles as values arrive outside it (bins merged pairwise), so one pass suffices.
    A quantile read from it is off by at most one final bin width (``quantile_error``)."""

    def __init__(self, components: int):
        c = components
        self.n = np.zeros(c)
        self.mean = np.zeros(c)
        self.m2 = np.zeros(c)
        self.lo_v = np.full(c, np.inf)
        self.hi_v = np.full(c, -np.inf)
        self.h_lo = np.full(c, np.nan)  # histogram's lower edge, per component
        self.h_w = np.full(c, np.nan)  # bin width
        self.counts = np.zeros((c, HIST_BINS), dtype=np.int64)

    def update(self, x: np.ndarray) -> None:
        """x: (n, C) float64, NaN where absent."""
        for c in range(x.shape[1]):
            v = x[:, c]
            v = v[np.isfinite(v)]
            if not v.size:
                continue
            k, m = v.size, v.mean()
            d = m - self.mean[c]
            tot = self.n[c] + k
            self.m2[c] += ((v - m) ** 2).sum() + d * d * self.n[c] * k / tot
            self.mean[c] += d * k / tot
            self.n[c] = tot
            lo, hi = v.min(), v.max()
            self.lo_v[c], self.hi_v[c] = min(self.lo_v[c], lo), max(self.hi_v[c], hi)
            self._histogram(c, v, lo, hi)

    def _histogram(self, c: int, v: np.ndarray, lo: float, hi: float) -> None:
        if np.isnan(self.h_lo[c]):
            self.h_lo[c] = lo
            self.h_w[c] = max(hi - lo, abs(lo) * 1e-6, 1e-12) / (HIST_BINS - 1)
        half = HIST_BINS // 2
        while lo < self.h_lo[c] or hi >= self.h_lo[c] + HIST_BINS * self.h_w[c]:
            merged = self.counts[c].reshape(half, 2).sum(axis=1)
            if lo < self.h_lo[c]:  # grow downwards
                self.counts[c] = np.concatenate([np.zeros(half, dtype=np.int64), merged])
                self.h_lo[c] -= HIST_BINS * self.h_w[c]
            else:
                self.counts[c] = np.concatenate([merged, np.zeros(half, dtype=np.int64)])
            self.h_w[c] *= 2
        b = np.minimum(((v - self.h_lo[c]) / self.h_w[c]).astype(np.int64), HIST_BINS - 1)
        self.counts[c] += np.bincount(b, minlength=HIST_BINS)

    def result(self) -> dict[str, Any]:
        q = {}
        for p in QUANTILES:
            vals = []
            for c in range(len(self.n)):
                if not self.n[c]:
                    vals.append(None)
                    continue
                cum = np.cumsum(self.counts[c])
                target = p * cum[-1]
                b = int(np.searchsorted(cum, target))
                before = cum[b - 1] if b else 0
                frac = (target - before) / max(self.counts[c, b], 1)
                est = self.h_lo[c] + (b + frac) * self.h_w[c]
                vals.append(float(np.clip(est, self.lo_v[c], self.hi_v[c])))
            q[str(p)] = vals
        ok = self.n > 0
        none = lambda a: [float(x) if o else None for x, o in zip(a, ok)]  # noqa: E731
        return {"count": [int(x) for x in self.n], "mean": none(self.mean),
                "std": none(np.sqrt(self.m2 / np.maximum(self.n, 1))), "min": none(self.lo_v), "max": none(self.hi_v),
                "quantiles": q, "quantile_error": none(self.h_w)}


def stats_fields(store: Store) -> list[str]:
    """Float fields of ``store`` that statistics cover."""
    return [n for n in store.fields if FIELD_BY_NAME[n].np_dtype.kind == "f"]


def selection_rows(store: Store, split: str | None = None, split_seed: int = 0, targets_only: bool = False,
                   records: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
    """Record numbers (increasing) that statistics cover: the valid records, of ``split`` when
    given, only matched-group targets when ``targets_only`` and the store has matched groups (as the
    benchmark trains on them), and only ``records`` when given."""
    index = store.index()
    keep = index["valid"].to_numpy().astype(bool)
    if split is not None:
        names = record_split(store, index, split_seed)
        keep &= _values(pd.DataFrame({"split": names}), "split", [split], "--split")
    group = index["matched_group"].to_numpy()
    if targets_only and (group >= 0).any():
        keep &= group >= 0
    if records is not None:
        chosen = np.zeros(len(keep), dtype=bool)
        rows = np.asarray(records, dtype=np.int64)
        if rows.size and (rows.min() < 0 or rows.max() >= len(keep)):
            raise OpsError(f"records: record numbers must lie in 0..{len(keep) - 1} of {store.path}")
        chosen[rows] = True
        keep &= chosen
    return np.flatnonzero(keep)


def selection_key(rows: np.ndarray) -> str:
    """The key statistics of record numbers ``rows`` are saved under: sha256 of the numbers, so any
    two ways of naming one selection (``--split train`` or the records a training run reads) share it."""
    return "records:" + hashlib.sha256(np.asarray(rows, dtype="<i8").tobytes()).hexdigest()[:32]


def compute_stats(store: Store, rows: np.ndarray, batch_records: int = RECORD_SHARD) -> dict[str, Any]:
    """Per-field statistics over record numbers ``rows`` (``selection_rows``), one streaming pass.

    Each field gives per-component (crop fields: over all cells) count, mean, std (population),
    min, max, quantiles ``QUANTILES`` and their error bound. NaN values are left out, and so are
    values no measurement stands behind: crop cells outside their validity mask, outcome channels
    whose ``outcome_measured`` is False (exactly the targets a training loss counts).
    """
    keep = np.zeros(store.n_records, dtype=bool)
    keep[rows] = True
    fields = stats_fields(store)
    width = {n: FIELD_BY_NAME[n].shape[-1] if FIELD_BY_NAME[n].components else 1 for n in fields}
    acc = {n: _Moments(width[n]) for n in fields}
    for sl in _chunks(store.n_records, batch_records):
        sub = keep[sl]
        if not sub.any():
            continue
        for n in fields:
            a = store.read(n, sl)[sub].astype(np.float64)
            policy = FIELD_BY_NAME[n].nan
            if policy.startswith("masked:"):  # cells outside the mask hold no measurement
                a[~store.read(policy.split(":", 1)[1], sl)[sub]] = np.nan
            elif policy == "flagged":  # a channel the domain does not measure
                a[~store.read("outcome_measured", sl)[sub]] = np.nan
            acc[n].update(a.reshape(-1, width[n]))  # (records * cells, components)
    out = {"records": int(len(rows)), "histogram_bins": HIST_BINS, "fields": {}}
    for n in fields:
        r = acc[n].result()
        r["components"] = list(FIELD_BY_NAME[n].components) or [n]
        out["fields"][n] = r
    return out


def stats(store: Store | str | os.PathLike, split: str | None = None, split_seed: int = 0, *,
          targets_only: bool = False, records: Sequence[int] | np.ndarray | None = None,
          save: bool = True) -> dict[str, Any]:
    """The stored statistics of a selection of ``store`` (``selection_rows``), computed and saved
    first when absent or made for other content.

    Saved as the store annotation ``pilebelief_stats`` ({content_hash, by_selection: {key: result}}),
    keyed by ``selection_key`` of the selected records, so the content hash never changes and
    training (``pbbench.train.outcome_normalisation``) reuses what ``pbdata stats`` wrote for the
    same records. ``result["selection"]`` says how the selection was named when first saved.
    """
    store = store if isinstance(store, Store) else Store.open(store)
    rows = selection_rows(store, split, split_seed, targets_only, records)
    if not rows.size:
        raise OpsError(f"stats: no valid record of {store.path} in this selection; `pbdata info {store.path}` "
                       "lists its splits and groups")
    key = selection_key(rows)
    saved = store.annotation(STATS_ATTR) or {}
    if saved.get("content_hash") == store.content_hash and key in saved.get("by_selection", {}):
        return saved["by_selection"][key]
    result = compute_stats(store, rows)
    result["selection"] = {"split": split, "split_seed": split_seed, "targets_only": targets_only,
                           "records_given": records is not None, "key": key}
    if save:
        if saved.get("content_hash") != store.content_hash:
            saved = {"content_hash": store.content_hash, "by_selection": {}}
        saved["by_selection"] = dict(saved["by_selection"], **{key: result})
        try:
            store.annotate(STATS_ATTR, saved)
        except (OSError, PbdataError):  # a read-only copy, or a writer holds the store: return them unsaved
            pass
    return result
