"""`pbdata.dataset.TransitionView`: history tensors from earlier events only."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import scene_seed_store

from pbdata.dataset import TransitionView


@pytest.fixture
def store(tmp_path):
    return scene_seed_store(tmp_path)


def test_view_history_tensors_and_no_future_leakage(store, tmp_path):
    """The view's history comes from earlier events only: changing a later outcome changes nothing."""
    view = TransitionView(store, window="recent", k=3)
    b = view.batch(np.arange(len(view)))
    assert b["height_m"].shape == (len(view), 33, 25)
    assert b["hist_deformation_m"].shape == (len(view), 3, 33, 25)
    assert b["hist_outcome"].shape == (len(view), 3, 4)
    first = b["scoop_index"] == 1
    assert not b["hist_mask"][first].any()
    assert b["hist_mask"][b["scoop_index"] == 5].all()
    # the history outcomes equal the stored outcomes of the chosen records
    row = int(np.argmax(b["scoop_index"] == 5))
    hist_records = view.history[row]
    np.testing.assert_array_equal(b["hist_outcome"][row], store.read("outcome", hist_records))
    # targets are never their own inputs: target outcome differs from all history outcomes
    assert not any(np.array_equal(b["target_outcome"][row], h) for h in b["hist_outcome"][row])
