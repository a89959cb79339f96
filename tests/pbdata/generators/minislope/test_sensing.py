"""MiniSlope sensing (``sensing.py``): the action-frame crop, registration, occlusion and its support mask."""

from __future__ import annotations

import numpy as np

from pbdata.generators.minislope import (
    MiniSlopeConfig,
    ScanWindow,
    crop_observation,
    crop_points,
    crop_support_mask,
    crop_to_world_cells,
    make_world,
    sample_action,
    world_to_crop_index,
)

CFG = MiniSlopeConfig()


def test_crop_shape_dtype_and_registration_round_trip(worlds):
    """Crop is (33, 25) float32 + bool; samples map to world cells and back to their crop index."""
    w = worlds[2]
    ex, ey, hd = 14.3, 16.1, 0.7
    h, valid = crop_observation(w.height_m, ScanWindow.full(), ex, ey, hd, CFG.sensing)
    assert h.shape == (33, 25) and h.dtype == np.float32 and valid.dtype == np.bool_
    x, y = crop_points(ex, ey, hd, CFG.sensing)
    ia, il = world_to_crop_index(x, y, ex, ey, hd, CFG.sensing)
    assert np.allclose(ia, np.arange(33)[:, None], atol=1e-9) and np.allclose(il, np.arange(25)[None, :], atol=1e-9)
    rows, cols, inside = crop_to_world_cells(ex, ey, hd, CFG.sensing)
    assert inside.all()
    cx, cy = (cols + 0.5) * 0.25, (rows + 0.5) * 0.25
    assert np.all(np.abs(cx - x) <= 0.125 + 1e-12) and np.all(np.abs(cy - y) <= 0.125 + 1e-12)
    # entry sample (u = 0, v = 0) is crop index (6.4, 12): u_a = -1 + a * 5 / 32
    assert np.isclose(x[0, 12], ex - np.cos(hd)) and np.isclose(y[0, 12], ey - np.sin(hd))
    # a flat world reads back its height exactly; the scan window masks samples outside it
    flat = np.full((120, 120), 1.25)
    hf, vf = crop_observation(flat, ScanWindow(0.0, 0.0, 15.0, 30.0), 15.0, 15.0, 0.0, CFG.sensing)
    assert np.all(hf[vf] == np.float32(1.25)) and np.all(np.isnan(hf[~vf]))
    assert vf[:6].all() and not vf[7:].any()  # u <= 0 lies inside x <= 15 m


def test_occlusion_hides_cells_behind_a_wall():
    """A wall between scanner and crop invalidates the samples in its shadow."""
    h = np.zeros((120, 120))
    h[:, 57:60] = 5.0  # 5 m wall at x = 14.25-15 m; the scanner stands 3 m behind the entry, 3 m up
    _, valid = crop_observation(h, ScanWindow.full(), 15.0, 15.0, 0.0, CFG.sensing)
    u = CFG.sensing.u0_m + np.arange(33) * CFG.sensing.du_m
    assert valid[u < -0.9].all() and not valid[u > 0.3].any()


def test_crop_support_mask_makes_views_identical(worlds):
    """Overwriting the support cells of a variant with the base heights reproduces the base crop bit for bit."""
    base, variant = worlds[0].copy(), make_world(CFG, np.random.default_rng(99), geometry=worlds[0].geometry)
    action = sample_action(base, CFG, np.random.default_rng(3))
    ex, ey, hd = action.entry_x_m, action.entry_y_m, action.heading_rad
    window = ScanWindow.centered(ex, ey, 6.0)
    mask = crop_support_mask(base.height_m, ex, ey, hd, CFG.sensing)
    variant.overwrite_heights(mask, base.height_m)
    assert np.all(variant.height_m >= variant.support_m)
    hb, vb = crop_observation(base.height_m, window, ex, ey, hd, CFG.sensing)
    hv, vv = crop_observation(variant.height_m, window, ex, ey, hd, CFG.sensing)
    assert np.array_equal(vb, vv) and np.array_equal(hb[vb], hv[vv])
    assert not np.array_equal(base.support_m, variant.support_m)
