"""Information-ablation super-network: cumulative masks, disabled inputs have no effect, priors."""

import pytest
import torch

from pbbench.features import crop_uv_m, prior_channels
from pbbench.models.ablation import ARMS, MAP_CHANNELS, VECTOR_FEATURES, InfoAblationNet, arm_masks


def test_arm_masks_are_cumulative_and_always_include_the_action():
    prev_m, prev_v = torch.zeros(MAP_CHANNELS), torch.zeros(VECTOR_FEATURES)
    for arm in ARMS:
        m, v = arm_masks(arm)
        assert torch.all(m >= prev_m) and torch.all(v >= prev_v)
        assert (m.sum() + v.sum()) > (prev_m.sum() + prev_v.sum())  # every arm adds something
        assert torch.all(v[:6] == 1)
        prev_m, prev_v = m, v
    assert prev_m.sum() == MAP_CHANNELS and prev_v.sum() == VECTOR_FEATURES
    with pytest.raises(ValueError, match="arm must be one of"):
        arm_masks("everything")


@pytest.mark.parametrize("arm", ARMS)
def test_disabled_inputs_change_no_prediction_and_enabled_ones_do(arm):
    """Same capacity for every arm: perturbing a disabled input leaves the output bit-identical."""
    torch.manual_seed(0)
    net = InfoAblationNet(arm).eval()
    for p in net.parameters():  # non-trivial weights everywhere
        torch.nn.init.normal_(p, std=0.3)
    maps, vec = torch.rand(3, 33, 25, MAP_CHANNELS), torch.rand(3, VECTOR_FEATURES)
    m, v = arm_masks(arm)
    d0, o0 = net(maps, vec)
    noise_m, noise_v = torch.rand_like(maps), torch.rand_like(vec)
    d1, o1 = net(maps + noise_m * (1 - m), vec + noise_v * (1 - v))
    assert torch.equal(d0, d1) and torch.equal(o0, o1)
    d2, o2 = net(maps + noise_m * m, vec + noise_v * v)
    assert not torch.equal(d0, d2)


def test_prior_channels_gradient_of_a_plane_fill_and_inflow():
    u, v = crop_uv_m()
    h = (0.3 * u + 0.1 * v).expand(1, 33, 25).clone()  # a plane: slopes 0.3 and 0.1 m/m
    valid = torch.ones(1, 33, 25, dtype=torch.bool)
    valid[0, :, 12] = False  # one invalid column: one-sided differences beside it
    action = torch.tensor([[0.0, 1.0, 2.0, 0.4, 1.0, 20.0, 0.0, 0.0]])
    p = prior_channels(h, valid, action)[0]
    assert torch.allclose(p[0][valid[0]], torch.tensor(0.3), atol=1e-5)
    assert torch.allclose(p[1][valid[0]], torch.tensor(0.1), atol=1e-5)
    assert torch.all(p[:, ~valid[0]] == 0)
    inside = (u >= 0) & (u <= 2.0) & (v.abs() <= 0.6)
    assert torch.all(p[2][~inside.expand(33, 25) & (u < -0.2).expand(33, 25)] == 0)  # no fill behind the entry
    assert p[2][inside.expand(33, 25) & valid[0]].min() > 0
    assert p[3].max() > 0 and torch.all(p[3] >= 0)  # upslope material beside the cut can flow in
