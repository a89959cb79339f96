"""A simulated terrestrial scanner: stored records into scan files and a manifest (``pbdata render-scans``).

Each record's pre- and post-action crops (MiniSlope or MPM, any pbdata store) are the surfaces:
the crop samples, bilinear between them, in the record's world frame (``action_to_world``); an
invalid sample is a hole that rays pass through. A scanner stands ``sensor_back_m`` behind the
entry, ``sensor_height_m`` above the crop's median height (MiniSlope's sensing pose, App. A.1),
and casts rays on a regular azimuth x elevation grid (``angular_step_deg``) over the angles the
surface subtends. Each ray is marched against the height field in ``march_step_m`` steps and the
first crossing refined by bisection, so the nearest surface occludes what lies behind it. Then,
from the scan's own ``np.random.default_rng([seed, record, 0 | 1])``:

- range noise: Gaussian along the ray, ``range_noise_m``;
- dropout: each return lost with probability ``dropout`` (dark or wet spots, grazing returns);
- registration error: the whole scan moved by a rigid error, Gaussian translation
  ``registration_error_m`` per axis and yaw ``registration_yaw_deg`` about the scanner, as when a
  scan is registered to the site by targets a few cm off.

The files are PLY (binary), LAS, LAZ, E57, XYZ or CSV, cycling over ``formats`` record by record,
in a site frame: world x, y plus ``SITE_OFFSET_M`` (z unchanged), which exercises the loader's
origin handling. The manifest carries the logged bucket volume (the store's V where measured),
entries and headings in the site frame, an acquisition date shared by ``SEGMENTS_PER_DATE``
consecutive segments, the store's failure reason for invalid records, and extra columns
(``source_record``, ``source_store``, ``scanner``). Everything is deterministic in ``seed``.

``render_worlds`` scans fresh MiniSlope worlds instead (``pbdata render-scans --minislope-worlds N``):
each segment is a world with nearby scoops simulated by MiniSlope, and each scan sees the whole
surface within ``view_radius_m`` of the entry, so occlusion comes from the full pile and the ground
outside the crop is there for ICP; the bucket log is MiniSlope's measured V.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import math
import shutil
from pathlib import Path

import numpy as np

from pbdata.generators.minislope import MiniSlopeConfig, make_world, sample_action, scoop
from pbdata.loaders.scans.errors import ScanError
from pbdata.loaders.scans.formats import write_points
from pbdata.loaders.scans.grid import DEFAULT_GRID
from pbdata.loaders.scans.manifest import MANIFEST, REQUIRED_COLUMNS
from pbdata.paths import njit_cached
from pbdata.schema import CropGrid
from pbdata.store import Store

SITE_OFFSET_M = (1000.0, 2000.0)
"""World (0, 0) of every segment in the rendered site frame [m]."""
SEGMENTS_PER_DATE = 4
"""Consecutive segments that share one acquisition date."""
FIRST_DATE = datetime.date(2024, 6, 3)
FORMATS = ("las", "ply", "e57", "laz", "xyz", "csv")


@dataclasses.dataclass(frozen=True)
class ScannerConfig:
    """The simulated scanner (module docstring)."""

    sensor_back_m: float = 3.0
    """Scanner distance behind the entry along -heading [m]."""
    sensor_height_m: float = 3.0
    """Scanner height above the crop's median height [m]."""
    angular_step_deg: float = 0.3
    """Azimuth and elevation step between rays [deg]."""
    march_step_m: float = 0.05
    """Ray-march step before bisection [m]."""
    max_range_m: float = 40.0
    """Longest range returned [m]."""
    range_noise_m: float = 0.005
    """Standard deviation of the range noise [m]."""
    dropout: float = 0.05
    """Probability that a return is lost [-]."""
    registration_error_m: float = 0.02
    """Standard deviation of the scan's registration error per axis [m]."""
    registration_yaw_deg: float = 0.05
    """Standard deviation of the scan's registration yaw error [deg]."""

    def __post_init__(self) -> None:
        for name in ("angular_step_deg", "march_step_m", "max_range_m", "sensor_height_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("sensor_back_m", "range_noise_m", "registration_error_m", "registration_yaw_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")


@dataclasses.dataclass
class HeightField:
    """Heights on a regular grid of world points: sample (i, j) at ``origin + i * e0 + j * e1``."""

    height_m: np.ndarray
    """(n0, n1) float64 [m], NaN for holes."""
    origin_m: np.ndarray
    """(2,) world x, y of sample (0, 0) [m]."""
    e0_m: np.ndarray
    """(2,) world step of index i [m]."""
    e1_m: np.ndarray
    """(2,) world step of index j [m]."""

    def points(self) -> np.ndarray:
        """(n0 * n1, 3) world points of the samples (NaN heights included)."""
        i, j = np.meshgrid(np.arange(self.height_m.shape[0]), np.arange(self.height_m.shape[1]), indexing="ij")
        xy = self.origin_m + i.reshape(-1, 1) * self.e0_m + j.reshape(-1, 1) * self.e1_m
        return np.concatenate([xy, self.height_m.reshape(-1, 1)], axis=1)


def crop_field(height_m: np.ndarray, transform: np.ndarray, grid: CropGrid = DEFAULT_GRID) -> HeightField:
    """A crop (A, L) [m] with its action-to-world transform (x_m, y_m, heading_rad) as a world height field."""
    x, y, h = (float(v) for v in transform)
    u_hat, v_hat = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
    origin = np.array([x, y]) + grid.u0_m * u_hat + grid.v0_m * v_hat
    return HeightField(np.asarray(height_m, np.float64), origin, grid.du_m * u_hat, grid.dv_m * v_hat)


@njit_cached()
def _height(h, inv, ox, oy, x, y):
    """Bilinear height at world (x, y); NaN off the grid or next to a hole."""
    fi = inv[0, 0] * (x - ox) + inv[0, 1] * (y - oy)
    fj = inv[1, 0] * (x - ox) + inv[1, 1] * (y - oy)
    n0, n1 = h.shape
    if not (0.0 <= fi <= n0 - 1.0 and 0.0 <= fj <= n1 - 1.0):
        return np.nan
    i = min(int(fi), n0 - 2)
    j = min(int(fj), n1 - 2)
    ti = fi - i
    tj = fj - j
    a = h[i, j] * (1.0 - tj) + h[i, j + 1] * tj
    b = h[i + 1, j] * (1.0 - tj) + h[i + 1, j + 1] * tj
    return a * (1.0 - ti) + b * ti


@njit_cached()
def _cast(h, inv, ox, oy, sx, sy, sz, dirs, zmin, zmax, step, max_range, out_t):
    """Range of each ray's first crossing of the height field into out_t (NaN: no hit)."""
    for r in range(dirs.shape[0]):
        dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        out_t[r] = np.nan
        t = 0.0
        if sz > zmax:
            if dz >= 0.0:
                continue
            t = (sz - zmax) / -dz  # nothing lies above zmax
        prev_f = np.nan
        prev_t = t
        while t <= max_range:
            z = sz + t * dz
            if z < zmin and dz <= 0.0:
                break
            f = z - _height(h, inv, ox, oy, sx + t * dx, sy + t * dy)
            if f <= 0.0 and prev_f > 0.0:
                lo, hi = prev_t, t
                for _ in range(20):  # bisection to ~step / 1e6
                    mid = 0.5 * (lo + hi)
                    fm = sz + mid * dz - _height(h, inv, ox, oy, sx + mid * dx, sy + mid * dy)
                    if fm > 0.0:
                        lo = mid
                    elif fm <= 0.0:
                        hi = mid
                    else:  # a hole inside the step: keep the crossing found
                        break
                out_t[r] = 0.5 * (lo + hi)
                break
            prev_f, prev_t = f, t
            t += step


def scan(field: HeightField, sensor_m: np.ndarray, cfg: ScannerConfig, rng: np.random.Generator) -> np.ndarray:
    """(P, 3) world points a scanner at ``sensor_m`` (3,) returns from ``field`` (module docstring)."""
    pts = field.points()
    pts = pts[np.isfinite(pts[:, 2])]
    if len(pts) == 0:
        return np.zeros((0, 3))
    rel = pts - sensor_m
    # angles through the C library's scalar functions: numpy's float64 sin, cos and arctan2 run
    # CPU-specific vector kernels (AVX2 vs AVX-512) whose last bits differ, and a ray moved by an
    # ulp changes the scan and the imported store's hash
    az = np.array([math.atan2(y, x) for x, y in rel[:, :2]])
    az0 = math.atan2(float(np.mean([math.sin(v) for v in az])), float(np.mean([math.cos(v) for v in az])))
    daz = np.remainder(az - az0 + math.pi, 2.0 * math.pi) - math.pi  # azimuth from the mean direction, in [-pi, pi)
    el = np.array([math.atan2(z, math.hypot(x, y)) for x, y, z in rel])
    step = math.radians(cfg.angular_step_deg)
    az_grid = az0 + np.arange(daz.min() - step, daz.max() + step, step)
    el_grid = np.arange(el.min() - step, min(el.max() + step, math.pi / 2), step)
    ca, sa = (np.array([f(v) for v in az_grid]) for f in (math.cos, math.sin))
    ce, se = (np.array([f(v) for v in el_grid]) for f in (math.cos, math.sin))
    dirs = np.stack(np.broadcast_arrays(ce[None, :] * ca[:, None], ce[None, :] * sa[:, None], se[None, :]),
                    axis=-1).reshape(-1, 3)  # (R, 3), azimuth-major
    (a, b), (c, d) = field.e0_m, field.e1_m  # world (dx, dy) = di e0 + dj e1: invert the 2 x 2 by hand (no LAPACK)
    det = a * d - c * b
    inv = np.array([[d / det, -c / det], [-b / det, a / det]])
    t = np.empty(len(dirs))
    hmin, hmax = float(np.nanmin(field.height_m)), float(np.nanmax(field.height_m))
    _cast(np.ascontiguousarray(field.height_m), inv, float(field.origin_m[0]), float(field.origin_m[1]),
          float(sensor_m[0]), float(sensor_m[1]), float(sensor_m[2]), dirs, hmin, hmax, cfg.march_step_m,
          cfg.max_range_m, t)
    hit = np.isfinite(t) & (rng.random(len(t)) >= cfg.dropout)
    t = t[hit] + rng.normal(0.0, cfg.range_noise_m, int(hit.sum())) if cfg.range_noise_m else t[hit]
    points = sensor_m + t[:, None] * dirs[hit]
    yaw = math.radians(rng.normal(0.0, cfg.registration_yaw_deg)) if cfg.registration_yaw_deg else 0.0
    shift = rng.normal(0.0, cfg.registration_error_m, 3) if cfg.registration_error_m else np.zeros(3)
    c, s = math.cos(yaw), math.sin(yaw)
    d = points - sensor_m  # the yaw about the scanner written out: a BLAS matmul's rounding depends on the CPU
    return np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1) + sensor_m + shift


def sensor_pose(pre_height_m: np.ndarray, transform: np.ndarray, cfg: ScannerConfig) -> np.ndarray:
    """(3,) scanner position behind the entry and above the crop's median height [m]."""
    x, y, h = (float(v) for v in transform)
    z = float(np.nanmedian(pre_height_m)) + cfg.sensor_height_m
    return np.array([x - cfg.sensor_back_m * math.cos(h), y - cfg.sensor_back_m * math.sin(h), z])


def render_store(store_path: str | Path, out: str | Path, seed: int = 0, cfg: ScannerConfig = ScannerConfig(),
                 formats: tuple[str, ...] = ("las", "ply", "e57"), max_segments: int | None = None,
                 overwrite: bool = False, progress: bool = True) -> Path:
    """Render a store's records into ``out`` (scans/ + manifest.csv); return the manifest path."""
    from tqdm import tqdm

    out = _prepare(out, formats, overwrite)
    store = Store.open(store_path)
    starts = store.episode_starts()
    n_seg = store.n_episodes if max_segments is None else min(max_segments, store.n_episodes)
    stop = int(starts[n_seg])
    read = {k: store.read(k, slice(0, stop)) for k in ("episode_id", "scoop_index", "pre_height_m", "post_height_m",
                                                        "action_to_world", "outcome", "outcome_measured", "valid",
                                                        "failure_reason")}
    grid = store.grid
    episodes = list(dict.fromkeys(int(e) for e in read["episode_id"]))
    rows = []
    offset = np.array([*SITE_OFFSET_M, 0.0])
    for r in tqdm(range(stop), desc="render-scans", unit="scoop", disable=not progress, leave=False):
        eid, t = int(read["episode_id"][r]), int(read["scoop_index"][r])
        seg = episodes.index(eid)
        fmt = formats[r % len(formats)]
        transform = read["action_to_world"][r]
        paths = {}
        pre = read["pre_height_m"][r]
        for k, which in enumerate(("pre", "post")):
            crop = read[f"{which}_height_m"][r]
            if not np.isfinite(crop).any() or not np.isfinite(pre).any():
                paths[which] = ""  # nothing to scan: the import reports the scan as missing
                continue
            rng = np.random.default_rng([seed, r, k])
            points = scan(crop_field(crop, transform, grid), sensor_pose(pre, transform, cfg), cfg, rng)
            rel = Path("scans") / f"seg{eid:04d}" / f"s{t:03d}_{which}.{fmt}"
            write_points(out / rel, points + offset, units="m")
            paths[which] = rel.as_posix()
        v_ok = bool(read["outcome_measured"][r][0]) and np.isfinite(read["outcome"][r][0])
        rows.append({
            "segment_id": f"seg{eid:04d}", "scoop_index": t, "pre_scan": paths["pre"], "post_scan": paths["post"],
            "bucket_volume_m3": f"{float(read['outcome'][r][0]):.6g}" if v_ok else "",
            "acquisition_date": (FIRST_DATE + datetime.timedelta(days=seg // SEGMENTS_PER_DATE)).isoformat(),
            "entry_x_m": f"{transform[0] + offset[0]:.4f}", "entry_y_m": f"{transform[1] + offset[1]:.4f}",
            "heading_rad": f"{transform[2]:.6f}",
            "failure_reason": "" if read["valid"][r] else read["failure_reason"][r] or "invalid_in_source",
            "source_record": r, "source_store": store.content_hash[:16], "scanner": "simulated",
        })
    return _write_manifest(out, rows)


def _prepare(out: str | Path, formats: tuple[str, ...], overwrite: bool) -> Path:
    """Check the formats and the output folder (an earlier render is replaced only with ``overwrite``)."""
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ScanError(f"--formats: unknown format {bad[0] if bad else '(none)'!r}; use some of {', '.join(FORMATS)}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ScanError(f"{out}: exists and is not empty; pass --overwrite to replace it or choose another --out")
        if not (out / MANIFEST).is_file():
            raise ScanError(f"{out}: exists and holds no {MANIFEST}; refusing to replace it, choose another --out")
        shutil.rmtree(out)
    return out


def _write_manifest(out: Path, rows: list[dict]) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    extra = [k for k in rows[0] if k not in REQUIRED_COLUMNS] if rows else []
    with open(out / MANIFEST, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[*REQUIRED_COLUMNS, *extra])
        w.writeheader()
        w.writerows(rows)
    return out / MANIFEST


def world_field(height_m: np.ndarray, cell_m: float) -> HeightField:
    """A MiniSlope world map (N, N) [row = y, col = x] with cell-centred heights as a height field."""
    return HeightField(np.asarray(height_m, np.float64), np.array([cell_m / 2, cell_m / 2]), np.array([0.0, cell_m]),
                       np.array([cell_m, 0.0]))


def render_worlds(out: str | Path, segments: int = 2, scoops: int = 5, seed: int = 0,
                  cfg: ScannerConfig = ScannerConfig(), formats: tuple[str, ...] = ("las", "ply", "e57"),
                  view_radius_m: float = 8.0, overwrite: bool = False, progress: bool = True) -> Path:
    """Simulate fresh MiniSlope worlds (``segments`` of ``scoops`` nearby scoops each) and scan the whole
    surface within ``view_radius_m`` of each entry before and after its scoop; return the manifest path.

    Unlike ``render_store`` the scanner sees the world beyond the crop (faces, deposits, the ground
    ICP holds on to), and occlusion comes from the full pile. The bucket log is MiniSlope's measured V."""
    from tqdm import tqdm

    out = _prepare(out, formats, overwrite)
    ms = MiniSlopeConfig()
    cell, n = ms.world.cell_size_m, ms.world.cell_count
    centres = (np.arange(n) + 0.5) * cell
    offset = np.array([*SITE_OFFSET_M, 0.0])
    rows = []
    bar = tqdm(total=segments * scoops, desc="render-scans", unit="scoop", disable=not progress, leave=False)
    for s in range(segments):
        rng = np.random.default_rng([seed, 1, s])
        world, near = make_world(ms, rng), None
        for t in range(1, scoops + 1):
            action = sample_action(world, ms, rng, near_xy_m=near)
            near = near or (action.entry_x_m, action.entry_y_m)
            pre = world.height_m.copy()
            result = scoop(world, action, ms, rng)
            ex, ey, h = action.entry_x_m, action.entry_y_m, action.heading_rad
            seen = np.hypot(centres[None, :] - ex, centres[:, None] - ey) <= view_radius_m  # (N, N)
            sx, sy = ex - cfg.sensor_back_m * math.cos(h), ey - cfg.sensor_back_m * math.sin(h)
            r, c = (int(np.clip(v / cell, 0, n - 1)) for v in (sy, sx))
            sensor = np.array([sx, sy, pre[r, c] + cfg.sensor_height_m])
            fmt, paths = formats[(s * scoops + t) % len(formats)], {}
            for k, (which, heights) in enumerate((("pre", pre), ("post", world.height_m))):
                field = world_field(np.where(seen, heights, np.nan), cell)
                points = scan(field, sensor, cfg, np.random.default_rng([seed, 2, s, t, k]))
                rel = Path("scans") / f"world{s:03d}" / f"s{t:03d}_{which}.{fmt}"
                write_points(out / rel, points + offset, units="m")
                paths[which] = rel.as_posix()
            rows.append({
                "segment_id": f"world{s:03d}", "scoop_index": t, "pre_scan": paths["pre"], "post_scan": paths["post"],
                "bucket_volume_m3": f"{result.bucket_volume_m3:.6g}",
                "acquisition_date": (FIRST_DATE + datetime.timedelta(days=s // SEGMENTS_PER_DATE)).isoformat(),
                "entry_x_m": f"{ex + offset[0]:.4f}", "entry_y_m": f"{ey + offset[1]:.4f}", "heading_rad": f"{h:.6f}",
                "scanner": "simulated", "world_seed": seed,
            })
            bar.update()
    bar.close()
    return _write_manifest(out, rows)
