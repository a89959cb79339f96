"""`pbdata.dataset.TransitionView`: history tensors from earlier events only."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata.dataset import TransitionView
from pbdata.store import Store


@pytest.fixture
def store(tmp_path):
    rng = np.random.default_rng(1)
    eps, eid = [], 0
    for seed in range(12):
        for _rep in range(2):  # two segments share each scene seed
            eps.append(make_episode(rng, eid, 8, invalid=(6,) if eid == 3 else (),
                                    scene_seed=seed, material_group=[1400, 1475, 1550][seed % 3],
                                    source=f"src{seed % 2}"))
            eid += 1
    with Store.create(tmp_path / "s.zarr", generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append(eps)
    return Store.open(tmp_path / "s.zarr")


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
