"""Scene geometry in numpy: seeded piles, the particle lattice, scans, the active region.

World frame: x, y in [0, 30] m (the 30 m world map of pbdata.schema.CropGrid), z up, the
rigid floor at z = 0. The task region is the square of side ``task_side_m`` centred at
(15, 15) m; the pile lies inside it. Nothing here imports newton or warp.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pbdata.generators.mpm.config import SceneConfig
from pbdata.schema import CROP_SHAPE, CropGrid

WORLD_CENTRE_M = 15.0

# Particle status codes (one int8 per particle).
DYNAMIC, KINEMATIC, INACTIVE, REMOVED = 0, 1, 2, 3


def batch_offsets(count: int, pitch_m: float) -> np.ndarray:
    """World offsets of the scenes of one batch (one Newton model): (count, 3) [m].

    Scene k keeps its own 30 m world frame and is placed at ``offsets[k]`` in the shared
    model, on a square lattice of ``pitch_m`` tiles (columns ceil(sqrt(count))), scene 0 at
    the origin. With ``pitch_m`` the world side, scene k owns the tile [offset, offset +
    pitch_m) in x and y: task regions (at most 15 m, centred in their tile) stay at least
    ``pitch_m - 15`` m apart, far beyond the bucket's reach (~3 m) and any spill, so no grid
    node or collider ever sees two scenes.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    cols = math.ceil(math.sqrt(count))
    k = np.arange(count)
    return np.stack([(k % cols) * pitch_m, (k // cols) * pitch_m, np.zeros(count)], axis=1).astype(np.float64)


@dataclasses.dataclass(frozen=True)
class Heap:
    """One dumped conical heap with a flat crest."""

    x_m: float
    y_m: float
    height_m: float
    slope: float
    """Flank slope dz / dr [-]."""
    crest_m: float
    """Flat-crest radius [m]."""


def draw_heaps(rng: np.random.Generator, side_m: float, cfg: SceneConfig, repose_deg: float) -> list[Heap]:
    """Heaps whose toes stay ``edge_clear_m`` inside the task region; slopes just below repose."""
    area_scale = max(1.0, (side_m / 10.0) ** 2)
    lo, hi = cfg.heap_count
    n = int(rng.integers(lo, hi + 1) * (area_scale if side_m > 10.0 else 1.0))
    tan_r = math.tan(math.radians(repose_deg))
    half = 0.5 * side_m
    heaps = []
    for _ in range(max(n, 1)):
        h = float(rng.uniform(*cfg.heap_height_m))
        slope = float(rng.uniform(*cfg.slope_frac)) * tan_r
        crest = float(rng.uniform(*cfg.crest_flat_m))
        reach = crest + h / slope + cfg.edge_clear_m  # centre-to-toe plus clearance
        span = max(half - reach, 0.0)
        x, y = rng.uniform(-span, span, 2) if n > 1 else (0.0, 0.0)
        heaps.append(Heap(WORLD_CENTRE_M + float(x), WORLD_CENTRE_M + float(y), h, slope, crest))
    return heaps


def pile_height(heaps: list[Heap], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Surface height of the union of heaps at (x, y) [m]; same shape as x."""
    z = np.zeros(np.broadcast(x, y).shape)
    for hp in heaps:
        r = np.hypot(x - hp.x_m, y - hp.y_m)
        z = np.maximum(z, np.clip(hp.height_m - hp.slope * np.maximum(r - hp.crest_m, 0.0), 0.0, None))
    return z


def lattice(heaps: list[Heap], side_m: float, spacing_m: float) -> np.ndarray:
    """Particle centres on a cubic lattice filling the pile: (N, 3) float64 [m].

    A column at (x, y) holds the layers whose centres lie below the surface, so the
    particle cubes (side = spacing) tile the pile from the floor up.
    """
    half = 0.5 * side_m
    n = int(math.floor(side_m / spacing_m))
    axis = WORLD_CENTRE_M - half + (np.arange(n) + 0.5) * spacing_m
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    top = pile_height(heaps, gx, gy)  # (n, n)
    layers = np.floor(top / spacing_m + 0.5).astype(np.int64)  # layer k centre (k + 0.5) s below top
    cols = np.nonzero(layers > 0)
    counts = layers[cols]
    xs = np.repeat(gx[cols], counts)
    ys = np.repeat(gy[cols], counts)
    k = np.concatenate([np.arange(c) for c in counts]) if counts.size else np.zeros(0)
    zs = (k + 0.5) * spacing_m
    return np.stack([xs, ys, zs], axis=1)


def action_frame(points_xy: np.ndarray, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) -> action-frame (u along the heading, v to the left) [m]."""
    x0, y0, h = transform
    dx, dy = points_xy[:, 0] - x0, points_xy[:, 1] - y0
    c, s = math.cos(h), math.sin(h)
    return dx * c + dy * s, -dx * s + dy * c


def crop_scan(
    q: np.ndarray,
    radius_m: float,
    transform: np.ndarray,
    side_m: float,
    grid: CropGrid | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Height map on the (33, 25) action-frame crop: max of z + r of the particles per cell.

    q: (N, 3) positions of the terrain particles [m]. A cell is the du x dv rectangle
    around its sample. A cell without particles shows the bare floor (0 m) when its
    sample lies inside the task region (the floor is the support there) and is invalid
    (NaN) outside it, where nothing was simulated. Returns (height (33, 25) float32, valid).
    """
    grid = grid or CropGrid()
    na, nl = CROP_SHAPE
    u, v = action_frame(q[:, :2], transform)
    a = np.floor((u - grid.u0_m) / grid.du_m + 0.5).astype(np.int64)
    l_ = np.floor((v - grid.v0_m) / grid.dv_m + 0.5).astype(np.int64)
    keep = (a >= 0) & (a < na) & (l_ >= 0) & (l_ < nl)
    top = np.full(na * nl, -np.inf)
    np.maximum.at(top, a[keep] * nl + l_[keep], q[keep, 2] + radius_m)
    top = top.reshape(na, nl)
    au = grid.u0_m + np.arange(na) * grid.du_m
    lv = grid.v0_m + np.arange(nl) * grid.dv_m
    uu, vv = np.meshgrid(au, lv, indexing="ij")
    x0, y0, h = transform
    wx = x0 + uu * math.cos(h) - vv * math.sin(h)
    wy = y0 + uu * math.sin(h) + vv * math.cos(h)
    half = 0.5 * side_m
    inside = (np.abs(wx - WORLD_CENTRE_M) <= half) & (np.abs(wy - WORLD_CENTRE_M) <= half)
    has = np.isfinite(top)
    height = np.where(has, top, np.where(inside, 0.0, np.nan)).astype(np.float32)
    return height, has | inside


def world_scan(q: np.ndarray, radius_m: float, grid: CropGrid | None = None) -> np.ndarray:
    """Max of z + r per 0.25 m cell of the 30 m world map, 0 where empty: (120, 120) [m]; [iy, ix]."""
    grid = grid or CropGrid()
    n = grid.world_cells
    ix = np.clip((q[:, 0] / grid.world_cell_m).astype(np.int64), 0, n - 1)
    iy = np.clip((q[:, 1] / grid.world_cell_m).astype(np.int64), 0, n - 1)
    top = np.zeros(n * n)
    np.maximum.at(top, iy * n + ix, q[:, 2] + radius_m)
    return top.reshape(n, n)


def active_status(
    q: np.ndarray,
    transform: np.ndarray,
    rect_m: tuple[float, float, float, float],
    margin_m: float,
    shell_m: float,
    removed: np.ndarray,
) -> np.ndarray:
    """Status per particle for one scoop: DYNAMIC inside the grown swept rectangle, KINEMATIC in
    the ring ``shell_m`` beyond it, INACTIVE elsewhere; REMOVED stays REMOVED.

    rect_m: (u_min, u_max, v_min, v_max) of the bucket's planned swept footprint in the
    action frame [m]. The rectangle spans the full height, so a column is never split.
    """
    u, v = action_frame(q[:, :2], transform)
    u0, u1, v0, v1 = rect_m
    du = np.maximum(np.maximum(u0 - u, u - u1), 0.0)
    dv = np.maximum(np.maximum(v0 - v, v - v1), 0.0)
    dist = np.maximum(du, dv)  # Chebyshev distance to the rectangle: the grown shape stays a rectangle
    status = np.where(dist <= margin_m, DYNAMIC, np.where(dist <= margin_m + shell_m, KINEMATIC, INACTIVE))
    status = status.astype(np.int8)
    status[removed] = REMOVED
    return status
