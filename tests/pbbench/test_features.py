"""Model inputs of the local prior: sweep raster, height channel, action and response features, crop grid
(paper App. A.1)."""

from __future__ import annotations

import pytest
import torch
from conftest import action_row, single_thread

from pbbench.features import GRID, action_features, anchor_height_m, crop_channels, crop_uv_m, response_features


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with single_thread():
        yield


def test_sweep_raster_covers_the_planned_footprint():
    """Sweep weight is 1 inside u in [0, travel], |v| <= 0.7 m and 0 well outside; depth / 1.5 m; progress clipped."""
    h = torch.full((1, 33, 25), 2.0)
    x = crop_channels(h, torch.ones(1, 33, 25, dtype=torch.bool), action_row(travel=2.0, depth=0.6))[0]
    u, v = crop_uv_m()
    inside = (u >= 0.1) & (u <= 1.9) & (v.abs() <= 0.55)
    outside = (u < -0.2) | (u > 2.2) | (v.abs() > 0.95)
    assert x.shape == (5, 33, 25)
    assert torch.all(x[2][inside.expand(33, 25)] == 1) and torch.all(x[2][outside.expand(33, 25)] == 0)
    torch.testing.assert_close(x[3], x[2] * 0.6 / 1.5)
    assert x[4].min() >= 0 and x[4].max() <= 1
    assert torch.all(x[4][outside.expand(33, 25)] == 0)
    row = x[4][:, 12]  # along the centre line progress rises with u
    assert torch.all(row[1:][x[2][1:, 12] > 0] >= row[:-1][x[2][1:, 12] > 0])


def test_height_channel_is_anchor_relative_and_masked():
    """Channel 0 is (height - anchor) / 3 m on valid cells and 0 elsewhere; channel 1 is validity."""
    u, _ = crop_uv_m()
    h = (5.0 + 0.3 * u).expand(33, 25)[None].clone()
    valid = torch.ones(1, 33, 25, dtype=torch.bool)
    valid[0, :, 0] = False
    x = crop_channels(h, valid, action_row())[0]
    anchor = anchor_height_m(h, valid)
    assert abs(float(anchor) - 5.0) < 0.05  # mean near the entry (u = 0)
    torch.testing.assert_close(x[0][valid[0]], ((h[0] - anchor) / 3.0)[valid[0]])
    assert torch.all(x[0][:, 0] == 0) and torch.equal(x[1], valid[0].float())


def test_action_and_response_features_use_paper_scales():
    """Action features divide by [1, 1, 5 m, 1.2 m, 2.5 m/s, 60 deg]; responses by c, unmeasured zeroed."""
    a = action_features(action_row(travel=5.0, depth=1.2, speed=2.5, curl=60.0))
    torch.testing.assert_close(a[0, 2:], torch.ones(4))
    r = response_features(torch.tensor([[1.5, 100.0, 0.5, 0.5]]), torch.tensor([[True, True, False, True]]))
    torch.testing.assert_close(r, torch.tensor([[1.0, 1.0, 0.0, 1.0]]))


def test_crop_grid_convention():
    """Crop rows start 1 m behind the entry and span 5 m; columns span 5 m left to right."""
    u, v = crop_uv_m()
    assert float(u[0]) == GRID.u0_m == -1.0 and abs(float(u[-1]) - 4.0) < 1e-6
    assert float(v[0, 0]) == -2.5 and abs(float(v[0, -1]) - 2.5) < 1e-6
