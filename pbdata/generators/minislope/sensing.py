"""MiniSlope sensing: the action-frame crop, the moving scan window and registration (paper App. A.1).

Conventions (fixed; shared with ``pbdata.schema.CropGrid``):
- World arrays are (N, N) indexed ``[row = y, col = x]``; cell (r, c) has its centre at
  x = (c + 0.5) * cell, y = (r + 0.5) * cell (cell = 0.25 m, N = 120: a 30 x 30 m world).
- Action frame: u along the heading, v to its left, entry at u = v = 0;
  world point = entry + u (cos h, sin h) + v (-sin h, cos h).
- Crop index ``[a, l]``, a = 0..A-1 along-track, l = 0..L-1 lateral, samples
  u_a = u0 + a * du and v_l = v0 + l * dv; by default (A, L) = (33, 25), u0 = -1 m,
  du = 5 / 32 m, v0 = -2.5 m, dv = 5 / 24 m (a 5 x 5 m crop, entry 1 m from its back edge).
- Crop heights are bilinear samples of the cell-centred world heights, float32, absolute
  (metres above z = 0). ``valid`` is False outside the world, outside the scan window (an
  axis-aligned rectangle of the world that moves across the pile during an episode) and
  where the sample is occluded from the scanner, a point ``sensor_back_m`` behind the entry
  and ``sensor_height_m`` above the surface there (line-of-sight march every ``los_step_m``
  against nearest-cell heights).
  Invalid samples hold ``fill_value`` (NaN by default).

For matched groups, ``crop_support_mask`` lists every world cell whose height can change
a crop (bilinear supports of the samples and of the scanner position, and the cells under
the sight lines):
overwriting exactly those cells with a base world's heights makes the crop and its
validity identical to the bit for the same scan window, entry and heading.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pbdata.generators.minislope.config import SensingConfig
from pbdata.paths import njit_cached

_DEFAULT = SensingConfig()


@dataclasses.dataclass(frozen=True)
class ScanWindow:
    """Axis-aligned rectangle of the world that the scanner currently covers [m]."""

    x_min_m: float
    """Left edge [m]."""
    y_min_m: float
    """Bottom edge [m]."""
    x_max_m: float
    """Right edge [m]."""
    y_max_m: float
    """Top edge [m]."""

    def __post_init__(self) -> None:
        if not (self.x_max_m > self.x_min_m and self.y_max_m > self.y_min_m):
            raise ValueError(f"ScanWindow must have x_max_m > x_min_m and y_max_m > y_min_m, got {self}")

    @classmethod
    def centered(cls, x_m: float, y_m: float, width_m: float, height_m: float | None = None) -> ScanWindow:
        """Window of ``width_m`` x ``height_m`` (default square) centred on (x_m, y_m)."""
        hh = 0.5 * (width_m if height_m is None else height_m)
        return cls(x_m - 0.5 * width_m, y_m - hh, x_m + 0.5 * width_m, y_m + hh)

    @classmethod
    def full(cls, world_size_m: float = 30.0) -> ScanWindow:
        """The whole world."""
        return cls(0.0, 0.0, world_size_m, world_size_m)

    def shifted(self, dx_m: float, dy_m: float) -> ScanWindow:
        """The window moved by (dx_m, dy_m)."""
        return ScanWindow(self.x_min_m + dx_m, self.y_min_m + dy_m, self.x_max_m + dx_m, self.y_max_m + dy_m)

    def contains(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Boolean array: points inside the window (edges included)."""
        return (x_m >= self.x_min_m) & (x_m <= self.x_max_m) & (y_m >= self.y_min_m) & (y_m <= self.y_max_m)

    def world_mask(self, cell_count: int = 120, cell_size_m: float = 0.25) -> np.ndarray:
        """(N, N) bool: world cells whose centres lie inside the window."""
        centres = (np.arange(cell_count) + 0.5) * cell_size_m
        inside_x = (centres >= self.x_min_m) & (centres <= self.x_max_m)
        inside_y = (centres >= self.y_min_m) & (centres <= self.y_max_m)
        return inside_y[:, None] & inside_x[None, :]


def scan_window_ahead(entry_x_m: float, entry_y_m: float, heading_rad: float, cfg: SensingConfig = _DEFAULT,
                      lead_m: float = 1.5) -> ScanWindow:
    """Square window of side ``cfg.scan_window_m`` centred ``lead_m`` ahead of the entry along the heading."""
    return ScanWindow.centered(entry_x_m + lead_m * math.cos(heading_rad), entry_y_m + lead_m * math.sin(heading_rad),
                               cfg.scan_window_m)


def action_to_world(u_m, v_m, entry_x_m: float, entry_y_m: float, heading_rad: float):
    """World (x, y) of action-frame points (u, v) [m]."""
    ch, sh = math.cos(heading_rad), math.sin(heading_rad)
    return entry_x_m + u_m * ch - v_m * sh, entry_y_m + u_m * sh + v_m * ch


def world_to_action(x_m, y_m, entry_x_m: float, entry_y_m: float, heading_rad: float):
    """Action-frame (u, v) of world points (x, y) [m]."""
    ch, sh = math.cos(heading_rad), math.sin(heading_rad)
    dx, dy = x_m - entry_x_m, y_m - entry_y_m
    return dx * ch + dy * sh, -dx * sh + dy * ch


def crop_points(entry_x_m: float, entry_y_m: float, heading_rad: float,
                cfg: SensingConfig = _DEFAULT) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of every crop sample, each (A, L) float64."""
    u = cfg.u0_m + np.arange(cfg.along_count) * cfg.du_m  # (A,)
    v = cfg.v0_m + np.arange(cfg.lateral_count) * cfg.dv_m  # (L,)
    return action_to_world(u[:, None], v[None, :], entry_x_m, entry_y_m, heading_rad)


def world_to_crop_index(x_m, y_m, entry_x_m: float, entry_y_m: float, heading_rad: float,
                        cfg: SensingConfig = _DEFAULT):
    """Fractional crop index (a, l) of world points; round to get the nearest crop sample."""
    u, v = world_to_action(x_m, y_m, entry_x_m, entry_y_m, heading_rad)
    return (u - cfg.u0_m) / cfg.du_m, (v - cfg.v0_m) / cfg.dv_m


def crop_to_world_cells(entry_x_m: float, entry_y_m: float, heading_rad: float, cfg: SensingConfig = _DEFAULT,
                        cell_size_m: float = 0.25, cell_count: int = 120) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Registration: nearest world cell of each crop sample -> (rows, cols, inside), each (A, L).

    ``rows``/``cols`` are int64 (clipped into the grid); ``inside`` is False for samples off the world."""
    x, y = crop_points(entry_x_m, entry_y_m, heading_rad, cfg)
    cols = np.floor(x / cell_size_m).astype(np.int64)
    rows = np.floor(y / cell_size_m).astype(np.int64)
    inside = (rows >= 0) & (rows < cell_count) & (cols >= 0) & (cols < cell_count)
    return np.clip(rows, 0, cell_count - 1), np.clip(cols, 0, cell_count - 1), inside


@njit_cached()
def _bilinear(h, cell, x, y):
    """Bilinear height at (x, y) from cell-centred samples, coordinates clamped into the grid."""
    n = h.shape[0]
    fx = min(max(x / cell - 0.5, 0.0), n - 1.0)
    fy = min(max(y / cell - 0.5, 0.0), n - 1.0)
    j = min(int(fx), n - 2)
    i = min(int(fy), n - 2)
    tx = fx - j
    ty = fy - i
    top = h[i, j] * (1.0 - tx) + h[i, j + 1] * tx
    bot = h[i + 1, j] * (1.0 - tx) + h[i + 1, j + 1] * tx
    return top * (1.0 - ty) + bot * ty


@njit_cached()
def _mark_support(mask, cell, x, y):
    """Mark the (up to) four cells the bilinear sample at (x, y) reads."""
    n = mask.shape[0]
    fx = min(max(x / cell - 0.5, 0.0), n - 1.0)
    fy = min(max(y / cell - 0.5, 0.0), n - 1.0)
    j = min(int(fx), n - 2)
    i = min(int(fy), n - 2)
    mask[i, j] = mask[i, j + 1] = mask[i + 1, j] = mask[i + 1, j + 1] = True


@njit_cached()
def _crop_kernel(h, cell, ex, ey, heading, u0, du, v0, dv, na, nl, wx0, wy0, wx1, wy1, back, sensor_h, step,
                 margin, fill, out_h, out_valid, support):
    """Sample the crop into out_h / out_valid; if ``support`` has a non-empty shape, mark the cells read.

    Sight lines are marched from the sample towards the scanner in ``step`` increments against
    nearest-cell heights, stopping once the line rises above the highest cell near the pose."""
    n = h.shape[0]
    size = n * cell
    ch = math.cos(heading)
    sh = math.sin(heading)
    track = support.shape[0] == n
    sx = ex - back * ch
    sy = ey - back * sh
    # highest cell of the bounding box of scanner and crop: no sight line above it is occluded
    ext = abs(u0) + abs(u0 + (na - 1) * du) + abs(v0) + abs(v0 + (nl - 1) * dv) + back + cell
    i0, i1 = max(0, int((ey - ext) / cell)), min(n, int((ey + ext) / cell) + 1)
    j0, j1 = max(0, int((ex - ext) / cell)), min(n, int((ex + ext) / cell) + 1)
    # (exact: every cell a sight line crosses lies in this box, so none beyond the cut-off can occlude)
    hmax = -np.inf
    for i in range(i0, i1):
        for j in range(j0, j1):
            hmax = max(hmax, h[i, j])
    sz = _bilinear(h, cell, sx, sy) + sensor_h
    if track:
        _mark_support(support, cell, sx, sy)
    for a in range(na):
        u = u0 + a * du
        for j in range(nl):
            v = v0 + j * dv
            x = ex + u * ch - v * sh
            y = ey + u * sh + v * ch
            if not (0.0 <= x < size and 0.0 <= y < size):
                out_h[a, j] = fill
                out_valid[a, j] = False
                continue
            z = _bilinear(h, cell, x, y)
            if track:
                _mark_support(support, cell, x, y)
            ok = wx0 <= x <= wx1 and wy0 <= y <= wy1
            if ok or track:
                dist = math.sqrt((x - sx) ** 2 + (y - sy) ** 2)
                for i in range(1, int(dist / step)):
                    t = i * step / dist  # fraction of the way from the sample back to the scanner
                    zl = z + t * (sz - z)
                    if zl > hmax + margin and not track:
                        break
                    qx = x + t * (sx - x)
                    qy = y + t * (sy - y)
                    if not (0.0 <= qx < size and 0.0 <= qy < size):
                        continue
                    r = int(qy / cell)
                    c = int(qx / cell)
                    if track:
                        support[r, c] = True
                    elif h[r, c] > zl + margin:
                        ok = False
                        break
            out_valid[a, j] = ok
            out_h[a, j] = z if ok else fill


def crop_observation(world_height_m: np.ndarray, scan_window: ScanWindow, entry_x_m: float, entry_y_m: float,
                     heading_rad: float, cfg: SensingConfig = _DEFAULT, cell_size_m: float = 0.25,
                     fill_value: float = np.nan) -> tuple[np.ndarray, np.ndarray]:
    """Observe the action-frame crop: (height (A, L) float32 [m], valid (A, L) bool); see module docstring."""
    h = np.ascontiguousarray(world_height_m, dtype=np.float64)
    out_h = np.empty(cfg.crop_shape, np.float32)
    out_valid = np.empty(cfg.crop_shape, np.bool_)
    w = scan_window
    _crop_kernel(h, cell_size_m, entry_x_m, entry_y_m, heading_rad, cfg.u0_m, cfg.du_m, cfg.v0_m, cfg.dv_m,
                 cfg.along_count, cfg.lateral_count, w.x_min_m, w.y_min_m, w.x_max_m, w.y_max_m, cfg.sensor_back_m,
                 cfg.sensor_height_m, cfg.los_step_m, cfg.los_margin_m, fill_value, out_h, out_valid,
                 np.zeros((0, 0), np.bool_))
    return out_h, out_valid


def crop_support_mask(world_height_m: np.ndarray, entry_x_m: float, entry_y_m: float, heading_rad: float,
                      cfg: SensingConfig = _DEFAULT, cell_size_m: float = 0.25) -> np.ndarray:
    """(N, N) bool: every world cell whose height can affect the crop heights or validity at this pose.

    Overwriting the marked cells of another world with these heights reproduces this crop and
    its validity bit for bit (same scan window, entry and heading)."""
    h = np.ascontiguousarray(world_height_m, dtype=np.float64)
    support = np.zeros(h.shape, np.bool_)
    out_h = np.empty(cfg.crop_shape, np.float32)
    out_valid = np.empty(cfg.crop_shape, np.bool_)
    _crop_kernel(h, cell_size_m, entry_x_m, entry_y_m, heading_rad, cfg.u0_m, cfg.du_m, cfg.v0_m, cfg.dv_m,
                 cfg.along_count, cfg.lateral_count, -np.inf, -np.inf, np.inf, np.inf, cfg.sensor_back_m,
                 cfg.sensor_height_m, cfg.los_step_m, cfg.los_margin_m, np.nan, out_h, out_valid, support)
    return support
