"""Gridding: analytic surfaces come back within 1 cm, trench volume within 5 %, validity is point support."""

from __future__ import annotations

import numpy as np
import pytest
from scan_helpers import SITE_X_M, SITE_Y_M, cone, plane, sample, trench, trench_volume_m3

from pbdata.loaders.scans import GridConfig, crop, grid_points, net_volume_m3, read_points, write_points
from pbdata.schema import CropGrid

GRID = CropGrid()
ORIGIN = np.array([SITE_X_M, SITE_Y_M, 0.0])
CENTRES = (np.arange(GRID.world_cells) + 0.5) * GRID.world_cell_m  # cell centres, world frame [m]
SURFACES = {"plane": plane, "cone": cone, "trench": trench}
SUFFIX = {"ply-ascii": "ply", "ply": "ply", "las": "las", "laz": "laz", "e57": "e57", "xyz": "xyz", "csv": "csv"}


def _through_file(tmp_path, fmt: str, xyz: np.ndarray) -> np.ndarray:
    path = write_points(tmp_path / f"s.{SUFFIX[fmt]}", xyz, ascii=fmt == "ply-ascii")
    return read_points(path).xyz - ORIGIN


def _truth(surface) -> np.ndarray:
    """(N, N) mean height over each cell, from 8 x 8 sub-samples, world frame [m]."""
    sub = (np.arange(8) + 0.5) / 8 * GRID.world_cell_m - GRID.world_cell_m / 2
    x = (CENTRES[None, :, None, None] + sub[None, None, None, :]) + SITE_X_M
    y = (CENTRES[:, None, None, None] + sub[None, None, :, None]) + SITE_Y_M
    return surface(x, y).mean(axis=(2, 3))


CASES = [(n, f) for n in SURFACES for f in SUFFIX if f != "ply-ascii" or n == "trench"]  # ASCII PLY is slow


@pytest.mark.parametrize("name, fmt", CASES)
def test_analytic_surface_within_1cm(tmp_path, fmt, name):
    """Plane, cone and trench, sampled with 3 mm noise and written in each format, grid within 1 cm on
    supported cells (mean statistic, against the cell-mean truth) and crop within 1 cm of the surface."""
    surface = SURFACES[name]
    xyz = _through_file(tmp_path, fmt, sample(surface, np.random.default_rng(0), 25_000, half_m=4.0, noise_m=0.003))
    world = grid_points(xyz, GridConfig(statistic="mean"))
    ok = world.valid
    assert ok.sum() > 1000
    assert np.mean(np.abs(world.height_m - _truth(surface))[ok]) < 0.01
    h, valid = crop(world, 15.0, 15.0, 0.4)
    u = GRID.u0_m + np.arange(33)[:, None] * GRID.du_m
    v = GRID.v0_m + np.arange(25)[None, :] * GRID.dv_m
    x = 15.0 + u * np.cos(0.4) - v * np.sin(0.4) + SITE_X_M
    y = 15.0 + u * np.sin(0.4) + v * np.cos(0.4) + SITE_Y_M
    assert valid.mean() > 0.95
    assert np.mean(np.abs(h - surface(x, y))[valid]) < 0.01


@pytest.mark.parametrize("fmt", ["ply", "las", "e57", "xyz"])
def test_trench_volume_within_5_percent(tmp_path, fmt):
    """The pit between the cone and the trenched cone, from the crops and from the world map, is within 5 %."""
    rng = np.random.default_rng(1)
    pre = grid_points(_through_file(tmp_path, fmt, sample(cone, rng, 60_000, half_m=4.0, noise_m=0.003)))
    post = grid_points(_through_file(tmp_path, fmt, sample(trench, rng, 60_000, half_m=4.0, noise_m=0.003)))
    exact = trench_volume_m3()
    world = np.nansum(pre.height_m - post.height_m) * GRID.world_cell_m**2
    assert abs(world - exact) / exact < 0.05
    (a, _), (b, _) = crop(pre, 15.0, 15.0, 0.0), crop(post, 15.0, 15.0, 0.0)
    assert abs(net_volume_m3(a, b) - exact) / exact < 0.05


def test_validity_equals_point_support():
    """A cell is valid exactly when a point falls in it; empty cells are NaN, never filled."""
    rng = np.random.default_rng(2)
    cells = rng.choice(GRID.world_cells**2, 3000, replace=False)
    row, col = np.divmod(cells, GRID.world_cells)
    xyz = np.stack([(col + rng.random(3000)) * 0.25, (row + rng.random(3000)) * 0.25, rng.random(3000)], axis=1)
    xyz = np.concatenate([xyz, xyz[:500] + [0, 0, 0.001], [[-1.0, 3.0, 1.0], [31.0, 3.0, 1.0]]])  # 2 off the map
    world = grid_points(xyz)
    support = np.zeros(GRID.world_cells**2, bool)
    support[cells] = True
    assert np.array_equal(world.valid.ravel(), support)
    assert np.all(np.isnan(world.height_m.ravel()[~support]))
    assert world.point_count == 3500 and world.count.sum() == 3500


def test_crop_sample_needs_all_four_cells():
    """A crop sample is valid only where every world cell its bilinear read touches has support."""
    xyz = sample(plane, np.random.default_rng(3), 80_000) - ORIGIN
    hole = (np.abs(xyz[:, 0] - 16.0) < 0.5) & (np.abs(xyz[:, 1] - 15.0) < 0.5)
    h, valid = crop(grid_points(xyz[~hole]), 15.0, 15.0, 0.0)
    u = GRID.u0_m + np.arange(33)[:, None] * GRID.du_m + 15.0
    v = GRID.v0_m + np.arange(25)[None, :] * GRID.dv_m + 15.0 + 0 * u
    near_hole = (np.abs(u - 16.0) < 0.5 + 0.25) & (np.abs(v - 15.0) < 0.5 + 0.25)
    assert not valid[(np.abs(u - 16.0) < 0.4) & (np.abs(v - 15.0) < 0.4)].any()
    assert valid[~near_hole].all() and np.isnan(h[~valid]).all()


def test_outliers_removed_by_the_mad_rule():
    """Spikes 1 m above a noisy surface are removed; ordinary noise is kept; no cell is emptied."""
    rng = np.random.default_rng(4)
    xyz = sample(cone, rng, 100_000, noise_m=0.005) - ORIGIN
    spikes = xyz[rng.choice(len(xyz), 300, replace=False)] + [0.0, 0.0, 1.0]
    clean = grid_points(xyz)
    world = grid_points(np.concatenate([xyz, spikes]))
    assert world.outlier_count >= 290 and clean.outlier_count < 0.001 * len(xyz)
    assert np.array_equal(world.valid, clean.valid)
    assert np.nanmax(np.abs(world.height_m - clean.height_m)) < 0.01
    off = grid_points(np.concatenate([xyz, spikes]), GridConfig(outlier_k=0))
    assert off.outlier_count == 0 and np.nanmax(off.height_m - clean.height_m) > 0.03


def test_cell_statistics_order_and_match_numpy():
    """min <= p10 <= median <= mean-ish <= p90 <= max per cell; median and p90 equal numpy's per cell."""
    rng = np.random.default_rng(5)
    xyz = np.stack([rng.uniform(10, 10.5, 400), rng.uniform(10, 10.25, 400), rng.normal(1.0, 0.01, 400)], axis=1)
    stats = {s: grid_points(xyz, GridConfig(statistic=s, outlier_k=0)).height_m for s in
             ("min", "p10", "median", "p90", "max", "mean")}
    ok = np.isfinite(stats["median"])
    order = [stats[s][ok] for s in ("min", "p10", "median", "p90", "max")]
    assert all(np.all(a <= b) for a, b in zip(order, order[1:]))
    cell = np.floor(xyz[:, 1] / 0.25).astype(int) * 120 + np.floor(xyz[:, 0] / 0.25).astype(int)
    for c in np.unique(cell):
        z = xyz[cell == c, 2]
        assert np.isclose(stats["median"].ravel()[c], np.median(z))
        assert np.isclose(stats["p90"].ravel()[c], np.percentile(z, 90))
        assert np.isclose(stats["mean"].ravel()[c], z.mean())


def test_bad_statistic_names_the_field():
    with pytest.raises(ValueError, match="statistic must be"):
        GridConfig(statistic="average")
