"""World-map geometry: registered writes and crop reads (App. A.2)."""

from __future__ import annotations

import pytest
import torch
from conftest import single_thread

from pbbench.models import world_grid


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with single_thread():
        yield


def test_register_averages_same_event_collisions_and_masks_invalid():
    """Samples landing in one cell are averaged; invalid samples and samples outside the world are dropped."""
    vals = torch.arange(33 * 25, dtype=torch.float32).reshape(1, 1, 33, 25)
    valid = torch.ones(1, 33, 25, dtype=torch.bool)
    valid[0, :, :5] = False
    mean, sup = world_grid.register(vals, valid, torch.tensor([[15.0, 15.0, 0.3]]))
    flat, inside = world_grid.world_cells(torch.tensor([[15.0, 15.0, 0.3]]))
    v, f = vals.flatten()[valid.flatten()], flat[0][valid.flatten()]
    for cell in f.unique()[:50]:
        assert torch.isclose(mean.flatten()[cell], v[f == cell].mean())
    assert int(sup.sum()) == len(f.unique())
    # a crop hanging over the world edge writes only inside
    mean2, sup2 = world_grid.register(vals, torch.ones(1, 33, 25, dtype=torch.bool), torch.tensor([[0.5, 0.5, 0.0]]))
    assert 0 < int(sup2.sum()) < int(sup.sum())


def test_read_cells_matches_grid_sample_and_round_trips():
    """The stencil read equals bilinear grid_sample; a written smooth field reads back close to itself."""
    tf = torch.tensor([[10.0, 12.0, 0.4], [0.5, 29.7, 2.0], [15.0, 15.0, -1.0]])
    maps = torch.randn(3, 2, world_grid.W, world_grid.W)
    torch.testing.assert_close(world_grid.read_cells(maps, tf), world_grid.resample(maps, tf), atol=1e-4, rtol=1e-4)
    xy = world_grid.crop_world_xy_m(tf[:1])
    field = (0.1 * xy[..., 0] - 0.05 * xy[..., 1])[:, None]  # (1, 1, A, L) smooth plane
    mean, sup = world_grid.register(field, torch.ones(1, 33, 25, dtype=torch.bool), tf[:1])
    back = world_grid.read_cells(mean * sup, tf[:1])[0, 0]
    interior = back[2:-2, 2:-2]
    assert (interior - field[0, 0, 2:-2, 2:-2]).abs().max() < 0.05
