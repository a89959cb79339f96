"""`pbbench perf train` and `perf data`: training rates, FLOP counts against the ceiling, loader rates."""

import pytest
import torch
from conftest import scene_seed_store

from pbbench.train import measure_data_speed, measure_train_speed
from pbbench.train.speed import step_flops


def test_data_speed_reports_each_read_path_and_its_ratio_to_training(tmp_path):
    """Both read paths are timed per worker count and each ratio is that rate over the fastest training stage."""
    store = scene_seed_store(tmp_path)
    out = measure_data_speed(store.path, seconds=0.2, workers=(0,), batch_size=16)
    consume = out["train_consumption_samples_per_s"]
    assert consume > 0
    for read in ("zarr", "in_memory"):
        rate = out[f"loader/{read}/workers0_samples_per_s"]
        assert rate > 0 and out[f"loader/{read}/workers0_ratio"] == rate / consume


def test_train_speed_reports_flops_per_sample_and_the_share_of_the_conv_ceiling():
    """Each stage's GFLOP/s is its FLOP per sample times its wall rate, divided by the ceiling measured in the run."""
    out = measure_train_speed(models=("pilebelief",), seconds=0.05, devices=["cpu"], batch_size=8)
    ceiling = out["cpu/ceiling/conv_gflop_per_s"]
    assert ceiling > 0 and out["cpu/ceiling/matmul_gflop_per_s"] > 0
    for key in ("cpu/local/local", "cpu/pilebelief/residual", "cpu/pilebelief/rollout"):
        assert out[f"{key}_mflop_per_sample"] > 1.0  # at least the prior's convolutions
        rate = out[f"{key}_mflop_per_sample"] * out[f"{key}_samples_per_s"] / 1e3
        assert out[f"{key}_gflop_per_s"] == pytest.approx(rate, rel=1e-12)
        assert out[f"{key}_of_conv_ceiling"] == out[f"{key}_gflop_per_s"] / ceiling


def test_step_flops_counts_a_convolution_forward_and_backward():
    """A 3x3 conv with 2 x 4 x 9 weights over 5 x 5 outputs: 2 FLOP per multiply-add, backward twice that."""
    conv = torch.nn.Conv2d(2, 4, 3, padding=1)
    x = torch.randn(1, 2, 5, 5, requires_grad=True)
    macs = 4 * 2 * 9 * 25
    assert step_flops(lambda: conv(x)) == 2 * macs
    assert step_flops(lambda: conv(x).sum().backward()) == 3 * 2 * macs
