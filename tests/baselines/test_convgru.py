"""ConvGRU baseline: the recurrent state on its stride-2 canvas (paper App. C.1)."""

from __future__ import annotations

import torch

from baselines.convgru import HALF, ConvGRUModel, coordinate_channels
from pbbench.models import events_from_batch
from pbbench.models.synthetic import random_batch


def test_state_lives_on_the_half_resolution_canvas():
    """The state is (B, hidden, 17, 13) and starts at zero."""
    model = ConvGRUModel()
    state = model.init_belief(3, track_height=False).memory["state"]
    assert HALF == (17, 13) and state.shape == (3, model.config.hidden, 17, 13)
    assert not state.any()


def test_write_updates_only_rows_with_an_event():
    """Rows whose event is absent keep their state; the others change."""
    torch.manual_seed(0)
    model = ConvGRUModel().eval()
    event = events_from_batch(random_batch(4, k=1, seed=1))[0]
    event = event._replace(present=torch.tensor([True, False, True, False]))
    with torch.no_grad():
        state = model.write(model.init_belief(4, track_height=False), event).memory["state"]
    assert state[[0, 2]].abs().sum((1, 2, 3)).min() > 0
    assert not state[[1, 3]].any()


def test_coordinate_channels_scale_the_world_to_unit_range():
    """A crop at the world centre heading along x has coordinates in [-1, 1], x growing along the track."""
    xy = coordinate_channels(torch.tensor([[15.0, 15.0, 0.0]]))  # (1, 2, A, L)
    assert xy.shape == (1, 2, 33, 25) and xy.abs().max() <= 1
    assert torch.all(xy[0, 0, 1:] > xy[0, 0, :-1])  # x = entry + u along heading 0
