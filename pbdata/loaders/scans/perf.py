"""Scan-loader throughput against a numpy ceiling measured in the same run (``pbbench perf scans``).

``measure()`` reports, from one run on this machine:

- gridding of a 1 M-point LAS scan (a 30 x 30 m pile, 5 mm noise, in a site frame): reading it
  (``read_points``), gridding it (``grid_points``: the (cell, z) sort, support, the MAD outlier
  rule, the mean) and the two together, in seconds and points/s, best of the rounds run within
  ``seconds`` (other load on the machine only slows a run down); target: read + grid <= 2 s;
- the ceiling: ``np.bincount`` of the same points' cell numbers with their heights as weights
  (a per-cell sum, the least work any gridding does), points/s, timed in the same interleaved
  rounds; ``grid_fraction_of_bincount`` is the median per-round ratio;
- a 100-scoop folder (10 segments of 10 scoops, LAS scans of ``scan_points`` points each, a
  cone with a trench dug in the post scans) imported by ``import_scans`` with the default workers
  (one per core): wall seconds (target <= 60 s), scoops/s and points/s; and the optional ICP
  refinement of one of its scoops (``icp_s_per_scoop``, best of three), which ``--icp`` adds per scoop.

``load_average_1min`` shows how busy the machine was.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pbdata.loaders.scans.formats import read_points, write_points
from pbdata.loaders.scans.grid import DEFAULT_GRID, cell_index, grid_points
from pbdata.loaders.scans.icp import IcpConfig, align
from pbdata.loaders.scans.importer import ImportConfig, import_scans
from pbdata.loaders.scans.manifest import REQUIRED_COLUMNS

SITE_M = np.array([4000.0, 7000.0, 0.0])  # the benchmark scans' site frame offset [m]


def _pile(x: np.ndarray, y: np.ndarray, trench: bool = False) -> np.ndarray:
    """A 3 m cone round (15, 15) of the world frame, optionally with a 2.5 x 1.2 x 0.5 m trench [m]."""
    z = np.maximum(0.3, 3.0 - 0.45 * np.hypot(x - 15.0, y - 15.0))
    if trench:
        z = z - np.clip(np.minimum(1.25 - np.abs(x - 16.5), 0.6 - np.abs(y - 15.0)), 0.0, 0.5)
    return z


def _points(rng: np.random.Generator, count: int, trench: bool = False, half_m: float = 15.0) -> np.ndarray:
    """(count, 3) site-frame points of ``_pile`` over a square of side 2 * half_m round the world centre."""
    x = rng.uniform(15.0 - half_m, 15.0 + half_m, count)
    y = rng.uniform(15.0 - half_m, 15.0 + half_m, count)
    z = _pile(x, y, trench) + rng.normal(0.0, 0.005, count)
    return np.stack([x, y, z], axis=1) + SITE_M


def _grid_rounds(path: Path, budget_s: float) -> dict[str, list[float]]:
    """Interleaved rounds of read, grid and the bincount ceiling: seconds per round for each."""
    out: dict[str, list[float]] = {"read_s": [], "grid_s": [], "bincount_s": []}
    start = time.perf_counter()
    while len(out["read_s"]) < 3 or time.perf_counter() - start < budget_s:
        t0 = time.perf_counter()
        xyz = read_points(path).xyz - SITE_M
        t1 = time.perf_counter()
        grid_points(xyz)
        t2 = time.perf_counter()
        out["read_s"].append(t1 - t0)
        out["grid_s"].append(t2 - t1)
        flat = cell_index(xyz, DEFAULT_GRID)
        t3 = time.perf_counter()
        np.bincount(flat[flat >= 0], weights=xyz[flat >= 0, 2], minlength=DEFAULT_GRID.world_cells**2)
        out["bincount_s"].append(time.perf_counter() - t3)
    return out


def _folder(folder: Path, rng: np.random.Generator, segments: int, scoops: int, scan_points: int) -> Path:
    """A scan folder of segments x scoops rows with LAS scans (benchmark input)."""
    import csv

    rows = []
    for s in range(segments):
        for t in range(1, scoops + 1):
            pre, post = f"scans/{s:02d}/{t:02d}_pre.las", f"scans/{s:02d}/{t:02d}_post.las"
            write_points(folder / pre, _points(rng, scan_points, half_m=6.0))
            write_points(folder / post, _points(rng, scan_points, trench=True, half_m=6.0))
            rows.append({"segment_id": f"S{s:02d}", "scoop_index": t, "pre_scan": pre, "post_scan": post,
                         "bucket_volume_m3": 0.7, "acquisition_date": f"2024-05-{1 + s // 4:02d}",
                         "entry_x_m": 15.0 + SITE_M[0], "entry_y_m": 15.0 + SITE_M[1], "heading_rad": 0.0})
    with open(folder / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(REQUIRED_COLUMNS))
        w.writeheader()
        w.writerows(rows)
    return folder


def measure(seconds: float = 3.0, scan_points: int = 200_000, segments: int = 10, scoops: int = 10,
            icp: bool = True) -> dict[str, Any]:
    """Run the benchmarks (module docstring) and return the figures."""
    rng = np.random.default_rng(0)
    result: dict[str, Any] = {"load_average_1min": os.getloadavg()[0], "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="pbperf-scans-") as tmp:
        tmp = Path(tmp)
        las = write_points(tmp / "one_million.las", _points(rng, 1_000_000))
        grid_points(read_points(las).xyz[:1000] - SITE_M)  # warm imports before timing
        rounds = _grid_rounds(las, seconds)
        n = 1_000_000
        read_s, grid_s, bc_s = (np.asarray(rounds[k]) for k in ("read_s", "grid_s", "bincount_s"))
        total = read_s + grid_s
        result |= {
            "las_points": n,
            "las_read_grid_s": float(total.min()),
            "las_read_s": float(read_s.min()),
            "las_grid_s": float(grid_s.min()),
            "las_read_grid_target_s": 2.0,
            "grid_points_per_s": n / float(grid_s.min()),
            "bincount_points_per_s": n / float(bc_s.min()),
            "grid_fraction_of_bincount": float(np.median(bc_s / grid_s)),
            "grid_rounds": len(grid_s),
        }
        folder = _folder(tmp / "site", rng, segments, scoops, scan_points)
        t0 = time.perf_counter()
        store = import_scans(folder, tmp / "import.zarr", ImportConfig(), progress=False)
        wall = time.perf_counter() - t0
        result |= {"import_scoops": store.n_records, "import_scan_points": scan_points, "import_s": wall,
                   "import_target_s": 60.0, "import_scoops_per_s": store.n_records / wall,
                   "import_points_per_s": 2 * scan_points * store.n_records / wall}
        if icp:  # one scoop's refinement, best of three (the import with --icp adds this per scoop)
            pre = read_points(folder / "scans/00/01_pre.las").xyz - SITE_M
            post = read_points(folder / "scans/00/01_post.las").xyz - SITE_M
            times = []
            for k in range(3):
                t0 = time.perf_counter()
                align(pre, post, IcpConfig(enabled=True), np.random.default_rng(k))
                times.append(time.perf_counter() - t0)
            result["icp_s_per_scoop"] = min(times)
    return result
