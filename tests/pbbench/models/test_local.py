"""Local prior inputs and dimensions (paper App. A.1)."""

from __future__ import annotations

import pytest
import torch
from conftest import action_row, single_thread

from pbbench.models import LocalPrior, Obs


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with single_thread():
        yield








def test_prior_dimensions_and_outputs():
    """CNN 5-24-24-24, action MLP 6-24-24, dH (B, 33, 25) and four outcomes."""
    p = LocalPrior()
    convs = [m for m in p.cnn if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [(5, 24, (3, 3)), (24, 24, (3, 3)), (24, 24, (3, 3))]
    assert (p.action_mlp[0].in_features, p.action_mlp[0].out_features, p.action_mlp[2].out_features) == (6, 24, 24)
    obs = Obs(torch.randn(3, 33, 25), torch.rand(3, 33, 25) > 0.1, torch.tensor([[10.0, 10.0, 0.0]] * 3))
    out = p(obs, action_row().repeat(3, 1))
    assert out.delta_m.shape == (3, 33, 25) and out.outcome_norm.shape == (3, 4)
    assert out.features.shape == (3, 33, 25, 24) and out.pooled.shape == (3, 48)
    torch.testing.assert_close(p.denormalise(p.normalise(torch.tensor([1.0, 50.0, 0.1, 0.2]))),
                               torch.tensor([1.0, 50.0, 0.1, 0.2]))


