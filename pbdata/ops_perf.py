"""Throughput and peak memory of select, merge, export and stats on a store of a given size.

``replicate`` writes a store of at least ``records`` records by copying a source store's
episodes under fresh episode ids and matched-group labels (a large MiniSlope collection without
simulating it again; the operations only move bytes, so what the records hold does not change
their cost). ``measure`` times each operation in a fresh Python process and reads that
process's peak resident memory (Linux ``VmHWM``; ``ru_maxrss`` elsewhere), beside the peak of a process that only imports
``pbdata.ops``, so a peak that does not grow with the store shows the operation streams.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pbdata.ops import EpisodeColumns, batch_groups, read_records
from pbdata.schema import REQUIRED_FIELDS
from pbdata.store import RECORD_SHARD, Store

OPERATIONS = ("select", "merge", "export_parquet", "export_npz", "stats")

# Each child runs one operation and prints {"seconds", "peak_rss_mib"}; VmHWM and ru_maxrss are in KiB.
_CHILD = """
import json, resource, sys, time
from pbdata import ops
src, out, op = sys.argv[1:4]
t0 = time.perf_counter()
if op == "select":
    ops.select(src, out, valid=True)
elif op == "merge":
    ops.merge([src, sys.argv[4]], out)
elif op == "export_parquet":
    ops.export(src, out + ".parquet", "parquet")
elif op == "export_npz":
    ops.export(src, out + ".npz", "npz")
elif op == "stats":
    ops.stats(src, save=False)
seconds = time.perf_counter() - t0
try:  # VmHWM: this process's own high-water mark (ru_maxrss keeps the forking parent's across exec)
    status = open("/proc/self/status").read()
    peak_mib = int(status.split("VmHWM:")[1].split()[0]) / 1024
except (OSError, IndexError):
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"seconds": seconds, "peak_rss_mib": peak_mib}))
"""


def replicate(src: str | os.PathLike, out: str | os.PathLike, records: int, first_copy: int = 0,
              batch_records: int = RECORD_SHARD) -> Store:
    """Write ``out``: ``src``'s episodes copied whole, in order, again and again, until at least
    ``records`` records; copy ``c`` (counted from ``first_copy``) adds ``c * (largest id + 1)`` to
    every episode id and matched-group label, so ids stay unique and groups stay apart, also
    between two replicas whose copy ranges do not overlap."""
    store = Store.open(src)
    starts = store.episode_starts()
    lengths = np.diff(starts)
    id_step = int(store.read("episode_id").max()) + 1
    group_step = int(store.read("matched_group").max(initial=-1)) + 1
    copies = -(-records // store.n_records)
    plan = [(c, e) for c in range(first_copy, first_copy + copies) for e in range(len(lengths))]
    total = int(lengths.sum()) * copies
    groups = batch_groups([int(lengths[e]) for _, e in plan], batch_records)
    optional = [n for n in store.fields if n not in REQUIRED_FIELDS]
    hidden = {n: (d, tuple(s)) for n, (d, s) in store.meta["hidden_fields"].items()}
    with Store.create(out, generator=store.meta["generator"], config=store.config, optional_fields=optional,
                      hidden_fields=hidden, grid=store.grid, mode="overwrite", planned_units=len(groups),
                      planned_records=total,
                      provenance=[{"operation": "replicate", "arguments": {"records": records, "copies": copies},
                                   "parents": [{"location": str(store.path), "content_hash": store.content_hash}]}]
                      ) as dst:
        for u, group in enumerate(groups, start=1):
            eps = []
            for c in sorted({plan[i][0] for i in group}):  # one read per copy: its episodes are consecutive
                e = [plan[i][1] for i in group if plan[i][0] == c]
                lo = int(starts[e[0]])
                data, hid = read_records(store, np.arange(lo, int(starts[e[-1] + 1])))
                data["episode_id"] = data["episode_id"] + c * id_step
                g = data["matched_group"]
                data["matched_group"] = np.where(g >= 0, g + c * group_step, g).astype(g.dtype)
                for k in e:
                    sl = slice(int(starts[k]) - lo, int(starts[k + 1]) - lo)
                    eps.append(EpisodeColumns({n: a[sl] for n, a in data.items()}, {n: a[sl] for n, a in hid.items()}))
            dst.append(eps, units_done=u)
    return Store.open(out)


def _child(*args: str) -> dict[str, float]:
    done = subprocess.run([sys.executable, "-c", _CHILD, *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"pbdata.ops {args[2]} failed in its measuring process: {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def measure(src: str | os.PathLike, records: int, folder: str | os.PathLike | None = None) -> dict[str, float]:
    """Records/s and peak RSS [MiB] of each operation on a ``records``-record copy of ``src``.

    Keys: ``ops/records``; ``ops/replicate_records_per_s`` (writing the copy, i.e. ``Store.append``);
    ``ops/<op>_records_per_s`` and ``ops/<op>_peak_rss_mib`` for ``OPERATIONS`` (merge joins the
    store and a replica an eighth its size under other ids; its rate counts the records it writes); ``ops/import_peak_rss_mib``,
    the peak of a process that only imports pbdata.ops and opens nothing."""
    with tempfile.TemporaryDirectory(dir=folder, prefix="pbdata-ops-perf-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        big = replicate(src, tmp / "a.zarr", records)
        out: dict[str, float] = {"ops/records": float(big.n_records),
                                 "ops/replicate_records_per_s": big.n_records / (time.perf_counter() - t0)}
        copies = -(-records // Store.open(src).n_records)
        # merge's second input: an eighth as large under other ids, so merge reads and writes every record of both
        other = replicate(src, tmp / "b.zarr", max(1, records // 8), first_copy=copies)
        base = _child(str(big.path), str(tmp / "none"), "none")
        out["ops/import_peak_rss_mib"] = base["peak_rss_mib"]
        for op in OPERATIONS:
            args = [str(big.path), str(tmp / f"{op}.out"), op] + ([str(other.path)] if op == "merge" else [])
            r = _child(*args)
            n = big.n_records + (other.n_records if op == "merge" else 0)
            out[f"ops/{op}_records_per_s"] = n / r["seconds"]
            out[f"ops/{op}_peak_rss_mib"] = r["peak_rss_mib"]
            for p in tmp.glob(f"{op}.out*"):  # free the disk before the next operation
                shutil.rmtree(p) if p.is_dir() else p.unlink()
    return out

