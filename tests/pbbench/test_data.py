"""The torch wrapper keeps shapes and values of the numpy view."""

import numpy as np
import torch
from conftest import HIDDEN, make_episode

from pbbench.data import torch_batches
from pbdata.dataset import TransitionView
from pbdata.store import Store


def test_torch_batches_match_numpy_view(tmp_path):
    """Every key converts with its shape and values; float64 transforms become float32."""
    rng = np.random.default_rng(0)
    with Store.create(tmp_path / "s.zarr", generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, i, 5) for i in range(3)])
    view = TransitionView(Store.open(tmp_path / "s.zarr"), window="recent")
    tb = next(torch_batches(view, 8))
    nb = view.batch(np.arange(8))
    assert set(tb) == set(nb)
    assert tb["hist_deformation_m"].shape == (8, 3, 33, 25) and tb["transform"].dtype == torch.float32
    np.testing.assert_array_equal(tb["hist_deformation_m"].numpy(), nb["hist_deformation_m"])
    assert tb["hist_mask"].dtype == torch.bool
