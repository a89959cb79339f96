"""Points to the world map and the action-frame crop (paper App. A.1-A.2, SPEC §3), vectorised.

World map: (N, N) = (120, 120) cells of 0.25 m, indexed ``[row = y, col = x]`` like MiniSlope's
(cell (r, c) covers x in [c, c + 1) * cell, y in [r, r + 1) * cell, its value sits at the centre).
Points are in the world frame (the site frame minus the segment's world origin, see
``importer``); points outside the map are ignored.

One sort orders the points by (cell, z); every per-cell statistic is then index arithmetic on
that order (no per-point Python loop):

- support: ``count[cell]`` points (``np.bincount``); a cell is valid when it has at least
  ``min_points`` points after outlier removal and is NaN otherwise, never filled;
- outliers (per-cell robust z-score): in a cell of at least ``outlier_min_points`` points, a
  point is removed when ``|z - median| > max(outlier_k * 1.4826 * MAD, outlier_floor_m)``,
  MAD being the cell's median absolute deviation from its median (1.4826 MAD estimates the
  standard deviation of Gaussian noise; k = 3.5 is Iglewicz and Hoaglin's cut-off). The floor
  keeps the rule from trimming ordinary range noise in flat cells, and fewer points cannot
  outvote a stray one. At least half of a cell's points always survive, so the rule never
  empties a cell;
- the cell value: ``statistic`` max | min | mean | median | pNN (NN-th percentile, linear
  interpolation as numpy's default).

Crops use MiniSlope's own resampling, ``sensing.crop_observation`` (bilinear from the cell
centres), on the gridded map with NaN where unsupported: a crop sample is valid when all four
cells it reads have support. The scan's occlusion is already in its point support, so the
simulated line-of-sight test of MiniSlope is off (scanner at the entry, ``sensor_back_m`` = 0,
and a sight-line step of 10 m, longer than any crop sample's distance, so no line is marched).
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

from pbdata.generators.minislope.config import SensingConfig
from pbdata.generators.minislope.sensing import ScanWindow, crop_observation
from pbdata.schema import CropGrid

_STAT = re.compile(r"^(max|min|mean|median|p(\d{1,2}(?:\.\d+)?|100))$")
# the line-of-sight march of crop_observation never runs: no crop sample lies 10 m from the entry
_NO_SIGHT_LINES = SensingConfig(sensor_back_m=0.0, los_step_m=10.0)


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """How points become cell heights."""

    statistic: str = "mean"
    """Cell value of the surviving points: max | min | mean | median | pNN (e.g. p90). The mean is the
    default because sums of cell means are volumes: a median is biased in cells where the slope
    breaks (a trench's rim and floor), 12 % low on the test trench's volume."""
    min_points: int = 1
    """Points a cell needs (after outlier removal) to be valid [-]; 1 = any point support."""
    outlier_k: float = 3.5
    """Robust z-score cut-off: remove |z - median| > k * 1.4826 * MAD [-]; 0 turns outlier removal off."""
    outlier_floor_m: float = 0.05
    """Smallest deviation from the cell median ever called an outlier [m]."""
    outlier_min_points: int = 4
    """Cells with fewer points keep them all [-]."""

    def __post_init__(self) -> None:
        if not _STAT.match(self.statistic):
            raise ValueError(f"statistic must be max, min, mean, median or pNN (0..100), got {self.statistic!r}")
        if int(self.min_points) != self.min_points or self.min_points < 1:
            raise ValueError(f"min_points must be an integer >= 1, got {self.min_points!r}")
        if not (self.outlier_k >= 0 and np.isfinite(self.outlier_k)):
            raise ValueError(f"outlier_k must be >= 0, got {self.outlier_k!r}")
        if not self.outlier_floor_m >= 0:
            raise ValueError(f"outlier_floor_m must be >= 0, got {self.outlier_floor_m!r}")
        if int(self.outlier_min_points) != self.outlier_min_points or self.outlier_min_points < 2:
            raise ValueError(f"outlier_min_points must be an integer >= 2, got {self.outlier_min_points!r}")

    @property
    def quantile(self) -> float | None:
        """The statistic as a quantile in [0, 1] (median 0.5, pNN NN/100), None for max/min/mean."""
        if self.statistic == "median":
            return 0.5
        if self.statistic.startswith("p"):
            return float(self.statistic[1:]) / 100.0
        return None


DEFAULT_GRID = CropGrid()
DEFAULT_GRID_CONFIG = GridConfig()


@dataclasses.dataclass
class WorldGrid:
    """One scan on the world map."""

    height_m: np.ndarray
    """(N, N) float64 cell heights [m], NaN where unsupported."""
    count: np.ndarray
    """(N, N) int64 points per cell after outlier removal [-]."""
    point_count: int
    """Points that fell on the map [-]."""
    outlier_count: int
    """Points removed as outliers [-]."""

    @property
    def valid(self) -> np.ndarray:
        """(N, N) bool: cells with a height."""
        return np.isfinite(self.height_m)


def cell_index(xy_m: np.ndarray, grid: CropGrid = DEFAULT_GRID) -> np.ndarray:
    """(N,) int64 flat cell number ``row * N + col`` of world points (N, >= 2) [m]; -1 off the map."""
    n, c = grid.world_cells, grid.world_cell_m
    col = np.floor(xy_m[:, 0] / c)
    row = np.floor(xy_m[:, 1] / c)
    inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)  # NaN compares False: off the map
    return np.where(inside, row * n + col, -1).astype(np.int64)


def _sort_within_cells(cell: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Order sorting points by (cell, value): one argsort of cell + value scaled into [0, 1)."""
    lo, hi = float(value.min()), float(value.max())
    span = hi - lo if hi > lo else 1.0
    return np.argsort(cell + (value - lo) * ((1.0 - 1e-9) / span), kind="quicksort")


def _quantile_sorted(z: np.ndarray, start: np.ndarray, count: np.ndarray, q: float) -> np.ndarray:
    """Per-cell q-quantile of ``z`` sorted within cells (cells of ``count`` from ``start``); NaN if empty."""
    has = count > 0
    pos = q * (np.maximum(count, 1) - 1)  # linear interpolation between order statistics
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, np.maximum(count - 1, 0))
    s = np.where(has, start, 0)
    n = len(z)
    zl = z[np.minimum(s + lo, n - 1)] if n else np.zeros(len(count))
    zh = z[np.minimum(s + hi, n - 1)] if n else np.zeros(len(count))
    return np.where(has, zl + (pos - lo) * (zh - zl), np.nan)


def grid_points(xyz_m: np.ndarray, cfg: GridConfig = DEFAULT_GRID_CONFIG, grid: CropGrid = DEFAULT_GRID) -> WorldGrid:
    """Grid (P, 3) world-frame points [m] into cell heights with support and outlier removal (module doc)."""
    xyz_m = np.asarray(xyz_m, np.float64)
    n = grid.world_cells
    cells = n * n
    flat = cell_index(xyz_m, grid)
    on = (flat >= 0) & np.isfinite(xyz_m[:, 2])
    flat, z = flat[on], xyz_m[on, 2]
    if len(z) == 0:
        return WorldGrid(np.full((n, n), np.nan), np.zeros((n, n), np.int64), 0, 0)
    order = _sort_within_cells(flat, z)
    flat, z = flat[order], z[order]  # sorted by (cell, z)
    count = np.bincount(flat, minlength=cells)
    start = np.cumsum(count) - count
    outliers = 0
    if cfg.outlier_k > 0:
        median = _quantile_sorted(z, start, count, 0.5)  # (cells,)
        dev = np.abs(z - median[flat])
        dev_sorted = dev[_sort_within_cells(flat, dev)]  # flat is unchanged by sorting within cells
        mad = _quantile_sorted(dev_sorted, start, count, 0.5)
        limit = np.maximum(cfg.outlier_k * 1.4826 * mad, cfg.outlier_floor_m)
        out = (dev > limit[flat]) & (count[flat] >= cfg.outlier_min_points)
        outliers = int(out.sum())
        if outliers:
            flat, z = flat[~out], z[~out]  # still sorted by (cell, z)
            count = np.bincount(flat, minlength=cells)
            start = np.cumsum(count) - count
    q = cfg.quantile
    if q is not None:
        value = _quantile_sorted(z, start, count, q)
    elif cfg.statistic == "mean":
        with np.errstate(invalid="ignore", divide="ignore"):
            value = np.bincount(flat, weights=z, minlength=cells) / count
    else:
        first = start if cfg.statistic == "min" else start + count - 1
        value = np.where(count > 0, z[np.clip(first, 0, len(z) - 1)], np.nan)
    value = np.where(count >= cfg.min_points, value, np.nan)
    return WorldGrid(value.reshape(n, n), count.reshape(n, n), int(on.sum()), outliers)


def crop(world: WorldGrid, entry_x_m: float, entry_y_m: float, heading_rad: float,
         grid: CropGrid = DEFAULT_GRID) -> tuple[np.ndarray, np.ndarray]:
    """Action-frame crop of a gridded scan: (height (A, L) float32 [m], NaN where invalid; valid (A, L) bool).

    ``entry_*`` are in the world frame; resampled by MiniSlope's ``crop_observation`` (module doc)."""
    sensing = dataclasses.replace(_NO_SIGHT_LINES, u0_m=grid.u0_m, v0_m=grid.v0_m, length_m=grid.du_m * 32,
                                  width_m=grid.dv_m * 24)
    h, ok = crop_observation(world.height_m, ScanWindow.full(grid.world_size_m), entry_x_m, entry_y_m, heading_rad,
                             sensing, grid.world_cell_m)
    valid = ok & np.isfinite(h)
    return np.where(valid, h, np.nan).astype(np.float32), valid


def net_volume_m3(pre_m: np.ndarray, post_m: np.ndarray, grid: CropGrid = DEFAULT_GRID) -> float:
    """Volume removed between two crops, pre - post summed over samples valid in both, times du * dv [m3]."""
    both = np.isfinite(pre_m) & np.isfinite(post_m)
    return float(np.sum((pre_m - post_m)[both], dtype=np.float64) * grid.du_m * grid.dv_m)
