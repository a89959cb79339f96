"""Analytic surfaces sampled as scans, and scan folders with a manifest, for the loader tests."""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pbdata.loaders.scans import write_points
from pbdata.loaders.scans.manifest import REQUIRED_COLUMNS

SITE_X_M, SITE_Y_M = 500.0, 1200.0  # the site frame's offset from the world map of every test segment
Surface = Callable[[np.ndarray, np.ndarray], np.ndarray]


def plane(x, y):
    """A tilted plane, 1 m high at the site's world origin [m]."""
    return 1.0 + 0.05 * (x - SITE_X_M) + 0.02 * (y - SITE_Y_M)


def cone(x, y, cx=SITE_X_M + 15.0, cy=SITE_Y_M + 15.0):
    """A 3 m cone with 26.6° flanks on a 0.5 m floor [m]."""
    return np.maximum(0.5, 3.0 - 0.5 * np.hypot(x - cx, y - cy))


def trench(x, y, cx=SITE_X_M + 16.5, cy=SITE_Y_M + 15.0, half_length_m=1.25, half_width_m=0.6, depth_m=0.5):
    """The cone with a trench along x dug into its flank: 45° walls, flat floor ``depth_m`` deep [m]."""
    inside = np.minimum(half_length_m - np.abs(x - cx), half_width_m - np.abs(y - cy))  # distance inside the rim
    return cone(x, y) - np.clip(inside, 0.0, depth_m)


def trench_volume_m3(half_length_m=1.25, half_width_m=0.6, depth_m=0.5) -> float:
    """Exact volume of ``trench``'s pit: a frustum with 45° walls [m3]."""
    a, b = 2 * half_length_m, 2 * half_width_m
    return depth_m * (a * b - depth_m * (a + b) + 4 / 3 * depth_m**2)


def sample(surface: Surface, rng: np.random.Generator, count: int = 60_000, half_m: float = 6.0,
           cx: float = SITE_X_M + 15.0, cy: float = SITE_Y_M + 15.0, noise_m: float = 0.0) -> np.ndarray:
    """(count, 3) site-frame points drawn uniformly over a square of side 2 * half_m around (cx, cy)."""
    x = rng.uniform(cx - half_m, cx + half_m, count)
    y = rng.uniform(cy - half_m, cy + half_m, count)
    z = surface(x, y) + (rng.normal(0.0, noise_m, count) if noise_m else 0.0)
    return np.stack([x, y, z], axis=1)


def write_manifest(folder: Path, rows: list[dict], columns: list[str] | None = None) -> Path:
    """Write ``folder/manifest.csv`` with the required columns first, then any others the rows hold."""
    columns = columns or [*REQUIRED_COLUMNS, *sorted({k for r in rows for k in r} - set(REQUIRED_COLUMNS))]
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return folder / "manifest.csv"


def row(segment: str, t: int, pre: str, post: str, volume_m3: float = 1.2, date: str = "2024-05-02",
        entry=(SITE_X_M + 15.0, SITE_Y_M + 15.0), heading_rad: float = 0.0, **extra) -> dict:
    return {"segment_id": segment, "scoop_index": t, "pre_scan": pre, "post_scan": post,
            "bucket_volume_m3": volume_m3, "acquisition_date": date, "entry_x_m": entry[0], "entry_y_m": entry[1],
            "heading_rad": heading_rad, **extra}


def example_folder(folder: Path, segments: int = 3, scoops: int = 2, fmt: str = "ply", seed: int = 0,
                   count: int = 20_000) -> Path:
    """A small scan folder (docs/scans.md): ``segments`` x ``scoops`` rows; each post scan is its pre scan
    with the trench dug. Returns the folder."""
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(segments):
        for t in range(1, scoops + 1):
            pre, post = f"scans/seg{s}/{t:02d}_pre.{fmt}", f"scans/seg{s}/{t:02d}_post.{fmt}"
            write_points(folder / pre, sample(cone, rng, count, noise_m=0.003))
            write_points(folder / post, sample(trench, rng, count, noise_m=0.003))
            rows.append(row(f"S{s}", t, pre, post, volume_m3=round(1.0 + 0.1 * t, 3),
                            date=f"2024-05-0{1 + s // 2}", heading_rad=0.1 * s, operator=f"op{s % 2}"))
    write_manifest(folder, rows)
    return folder


def heading_unit(h: float) -> np.ndarray:
    return np.array([math.cos(h), math.sin(h)])
