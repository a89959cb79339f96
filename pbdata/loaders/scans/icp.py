"""Optional rigid refinement of a post-scan against its pre-scan outside the dig footprint.

Point-to-plane ICP (Chen and Medioni 1992; the linearised 6-DoF step of Low 2004) on scipy's
``cKDTree``. open3d would do the same, but its wheel is ~400 MB for cp311 (plus dash, plotly and
more), so the loader carries these ~100 lines instead.

Only ground the scoop did not touch may pull the alignment: cells of the world map supported in
both scans whose gridded heights differ by less than ``change_threshold_m``, and that lie at least
``footprint_margin_m`` from any cell that changed more (the cut, the spill, the dump). The
threshold sits above what a few-cm registration error makes of a slope (a 3 cm shift on a 34°
flank moves its height 2 cm) and below a scoop's cut. After a first alignment the stable cells
are found again with the aligned post-scan and ICP continues from there.

Each iteration matches every sampled post point to its nearest pre point (within
``max_correspondence_m``), with the pre point's normal from the slope of the gridded pre-scan
(central differences at 0.25 m), and solves the linearised least squares
``min sum_i (n_i . (R p_i + t - q_i))^2`` for a small rotation and a translation. A tiny ridge
term keeps directions the ground cannot constrain (a flat floor says nothing about x, y) at zero
rather than letting noise move them. The residual is the RMS point-to-plane distance of the
matched pairs, before and after.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pbdata.loaders.scans.grid import DEFAULT_GRID, DEFAULT_GRID_CONFIG, GridConfig, WorldGrid, cell_index, grid_points
from pbdata.schema import CropGrid


@dataclasses.dataclass(frozen=True)
class IcpConfig:
    """Post-to-pre scan refinement (module docstring)."""

    enabled: bool = False
    """Refine each post-scan onto its pre-scan (``--icp``)."""
    change_threshold_m: float = 0.15
    """Cells whose gridded height changed more belong to the dig footprint, spill or dump [m]."""
    footprint_margin_m: float = 0.75
    """Stable cells keep at least this distance from a changed cell [m]."""
    max_points: int = 10000
    """Post points sampled per iteration (and pre points kept in the tree: 3x this) [-]."""
    iterations: int = 30
    """Most iterations per pass (two passes) [-]."""
    max_correspondence_m: float = 0.3
    """Pairs farther apart are not matched [m]."""
    tolerance_m: float = 1e-4
    """Stop once an iteration moves the points by less than this [m], or the residual falls by less than
    1 % of it."""
    max_correction_m: float = 0.5
    """A larger correction is rejected as a failed alignment (the post-scan is kept as registered) [m]."""
    min_pairs: int = 200
    """Fewer matched stable pairs: no alignment [-]."""

    def __post_init__(self) -> None:
        for name in ("change_threshold_m", "footprint_margin_m", "max_correspondence_m", "tolerance_m",
                     "max_correction_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("max_points", "iterations", "min_pairs"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")


@dataclasses.dataclass
class IcpResult:
    """What the refinement found."""

    transform: np.ndarray
    """(4, 4) float64 rigid transform taking post points onto the pre-scan (identity when rejected)."""
    residual_m: float
    """RMS point-to-plane distance of matched stable pairs after alignment [m] (NaN: no alignment)."""
    residual_before_m: float
    """The same before alignment [m]."""
    pair_count: int
    """Matched stable pairs of the last iteration [-]."""
    status: int
    """1 aligned, 2 rejected (too few pairs or too large a correction), 0 not run."""


def apply(transform: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """(P, 3) points moved by a (4, 4) rigid transform."""
    return xyz @ transform[:3, :3].T + transform[:3, 3]


def stable_cells(pre: WorldGrid, post: WorldGrid, cfg: IcpConfig, grid: CropGrid = DEFAULT_GRID) -> np.ndarray:
    """(N, N) bool: cells supported in both scans, unchanged, and ``footprint_margin_m`` from any change."""
    both = pre.valid & post.valid
    changed = both & (np.abs(post.height_m - pre.height_m) > cfg.change_threshold_m)
    r = int(np.ceil(cfg.footprint_margin_m / grid.world_cell_m))
    near = changed.copy()
    padded = np.pad(changed, r)
    n = changed.shape[0]
    for dy in range(-r, r + 1):  # dilation by a disc of radius r cells, one shifted view per offset
        for dx in range(-r, r + 1):
            if dx * dx + dy * dy <= r * r:
                near |= padded[r + dy:r + dy + n, r + dx:r + dx + n]
    return both & ~near


def _normals(pre: WorldGrid, points: np.ndarray, grid: CropGrid) -> np.ndarray:
    """(P, 3) unit surface normals at world points from the gridded pre-scan's slope (NaN near holes)."""
    dh_dy, dh_dx = np.gradient(pre.height_m, grid.world_cell_m)  # (N, N) each; NaN beside unsupported cells
    flat = cell_index(points, grid)
    gx, gy = dh_dx.ravel()[flat], dh_dy.ravel()[flat]
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _step(p: np.ndarray, q: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(4, 4) linearised point-to-plane update for pairs p -> q with normals n, each (M, 3)."""
    a = np.concatenate([np.cross(p, n), n], axis=1)  # (M, 6): rotation (small angles), translation
    b = -np.einsum("mi,mi->m", p - q, n)
    ata = a.T @ a
    x = np.linalg.solve(ata + 1e-6 * np.trace(ata) / 6 * np.eye(6), a.T @ b)
    wx, wy, wz, tx, ty, tz = x
    # exact rotation of the small-angle vector (Rodrigues), so repeated steps stay rigid
    theta = float(np.sqrt(wx * wx + wy * wy + wz * wz))
    k = np.array([[0, -wz, wy], [wz, 0, -wx], [-wy, wx, 0]])
    rot = np.eye(3) if theta < 1e-12 else (
        np.eye(3) + np.sin(theta) / theta * k + (1 - np.cos(theta)) / theta**2 * (k @ k))
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, (tx, ty, tz)
    return t


def _pass(src: np.ndarray, dst: np.ndarray, normals: np.ndarray, cfg: IcpConfig) -> tuple[np.ndarray, float, float, int]:
    """ICP iterations from the identity: (transform, residual before, residual after, pairs)."""
    from scipy.spatial import cKDTree

    centre = dst.mean(axis=0)  # rotate about the data, not the map origin 15 m away (conditioning)
    src, dst = src - centre, dst - centre
    tree = cKDTree(dst)
    transform = np.eye(4)
    before = after = np.nan
    pairs = 0
    for it in range(cfg.iterations):
        p = apply(transform, src)
        d, j = tree.query(p, distance_upper_bound=cfg.max_correspondence_m)
        ok = np.isfinite(d)
        pairs = int(ok.sum())
        if pairs < cfg.min_pairs:
            return np.eye(4), before, np.nan, pairs
        r = np.einsum("mi,mi->m", p[ok] - dst[j[ok]], normals[j[ok]])
        previous, after = after, float(np.sqrt(np.mean(r * r)))
        if it == 0:
            before = after
        elif previous - after < cfg.tolerance_m * 1e-2:  # the residual no longer falls: converged
            break
        step = _step(p[ok], dst[j[ok]], normals[j[ok]])
        transform = step @ transform
        moved = float(np.abs(apply(step, p[ok]) - p[ok]).max())
        if moved < cfg.tolerance_m:
            break
    p = apply(transform, src)
    d, j = tree.query(p, distance_upper_bound=cfg.max_correspondence_m)
    ok = np.isfinite(d)
    if ok.sum() >= cfg.min_pairs:
        r = np.einsum("mi,mi->m", p[ok] - dst[j[ok]], normals[j[ok]])
        after = float(np.sqrt(np.mean(r * r)))
    shift, back = np.eye(4), np.eye(4)
    shift[:3, 3], back[:3, 3] = -centre, centre
    return back @ transform @ shift, before, after, int(ok.sum())


def _stable_points(xyz: np.ndarray, stable: np.ndarray, count: int, rng: np.random.Generator,
                   grid: CropGrid) -> np.ndarray:
    """Up to ``count`` points of (P, 3) ``xyz`` that lie in stable cells, drawn without replacement."""
    flat = cell_index(xyz, grid)
    keep = np.flatnonzero((flat >= 0) & stable.ravel()[np.maximum(flat, 0)])
    if len(keep) > count:
        keep = np.sort(rng.choice(keep, count, replace=False))
    return xyz[keep]


def align(pre_xyz: np.ndarray, post_xyz: np.ndarray, cfg: IcpConfig, rng: np.random.Generator,
          grid_cfg: GridConfig = DEFAULT_GRID_CONFIG, grid: CropGrid = DEFAULT_GRID,
          pre_grid: WorldGrid | None = None) -> IcpResult:
    """Rigid transform taking (P, 3) post points onto (Q, 3) pre points, both world-frame [m] (module doc)."""
    pre_grid = pre_grid or grid_points(pre_xyz, grid_cfg, grid)
    transform = np.eye(4)
    before = np.nan
    after, pairs = np.nan, 0
    for k in range(2):  # the second pass finds the stable ground again with the aligned post-scan
        post_grid = grid_points(apply(transform, post_xyz), grid_cfg, grid)
        stable = stable_cells(pre_grid, post_grid, cfg, grid)
        dst = _stable_points(pre_xyz, stable, 3 * cfg.max_points, rng, grid)
        normals = _normals(pre_grid, dst, grid)
        dst, normals = dst[np.isfinite(normals).all(axis=1)], normals[np.isfinite(normals).all(axis=1)]
        src = _stable_points(apply(transform, post_xyz), stable, cfg.max_points, rng, grid)
        if len(dst) < cfg.min_pairs or len(src) < cfg.min_pairs:
            break
        step, b, after, pairs = _pass(src, dst, normals, cfg)
        transform = step @ transform
        before = b if k == 0 else before
    centre = post_xyz.mean(axis=0, keepdims=True) if len(post_xyz) else np.zeros((1, 3))
    moved = float(np.linalg.norm(apply(transform, centre) - centre))
    if not np.isfinite(after) or pairs < cfg.min_pairs or moved > cfg.max_correction_m:
        return IcpResult(np.eye(4), np.nan, before, pairs, 2)
    return IcpResult(transform, after, before, pairs, 1)
