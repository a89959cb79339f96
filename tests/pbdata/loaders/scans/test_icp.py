"""ICP: a known registration error of a few cm is recovered to < 5 mm from ground outside the dig."""

from __future__ import annotations

import math

import numpy as np
from scan_helpers import SITE_X_M, SITE_Y_M, cone, sample, trench

from pbdata.loaders.scans import IcpConfig, align, grid_points
from pbdata.loaders.scans.icp import apply, stable_cells

ORIGIN = np.array([SITE_X_M, SITE_Y_M, 0.0])


def _rough_cone(x, y):
    """The cone with metre-scale relief, so that all six degrees of freedom are constrained."""
    return cone(x, y) + 0.15 * np.sin(0.9 * x) * np.cos(0.7 * y)


def _rough_trench(x, y):
    return trench(x, y) - cone(x, y) + _rough_cone(x, y)


def _error(dx=0.03, dy=-0.025, dz=0.04, yaw_deg=0.15) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    t = np.eye(4)
    t[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    t[:3, 3] = [dx, dy, dz]
    return t


def test_known_shift_recovered_within_5mm():
    """Post scan (trench dug) moved by (3, -2.5, 4) cm and 0.15° yaw comes back within 5 mm everywhere."""
    rng = np.random.default_rng(0)
    pre = sample(_rough_cone, rng, 60_000, noise_m=0.003) - ORIGIN
    post_true = sample(_rough_trench, rng, 60_000, noise_m=0.003) - ORIGIN
    error = _error()
    post = apply(error, post_true)
    res = align(pre, post, IcpConfig(enabled=True, max_points=5000), np.random.default_rng(1))
    assert res.status == 1
    assert np.abs(apply(res.transform, post) - post_true).max() < 0.005
    assert res.residual_before_m > 0.02 and res.residual_m < 0.006


def test_dig_footprint_is_excluded():
    """Cells the scoop changed, and a margin round them, never pull the alignment."""
    rng = np.random.default_rng(2)
    pre = grid_points(sample(cone, rng, 60_000) - ORIGIN)
    post = grid_points(sample(trench, rng, 60_000) - ORIGIN)
    stable = stable_cells(pre, post, IcpConfig())
    dug = np.abs(post.height_m - pre.height_m) > 0.15
    assert dug.sum() > 10 and not (stable & dug).any()
    rows, cols = np.nonzero(stable)
    d = np.hypot(*(np.argwhere(dug)[:, None, :] - np.stack([rows, cols], 1)[None]).transpose(2, 0, 1)).min(axis=0)
    assert d.min() * 0.25 > 0.75 - 1e-9


def test_unconstrained_ground_rejects_nothing_and_moves_nothing():
    """On a flat floor ICP corrects height and keeps x, y where the ground says nothing about them."""
    rng = np.random.default_rng(3)
    flat = np.zeros((40_000, 3))
    flat[:, :2] = rng.uniform(10, 20, (40_000, 2))
    post = flat.copy()
    post[:, :2] = rng.uniform(10, 20, (40_000, 2))
    post[:, 2] += 0.03
    res = align(flat, post, IcpConfig(enabled=True, max_points=4000), np.random.default_rng(4))
    assert res.status == 1
    assert abs(res.transform[2, 3] + 0.03) < 0.002 and np.abs(res.transform[:2, 3]).max() < 0.01
