"""Batched torch relaxation (``relax_torch.py``) against the compiled kernel, on CPU and (``-m gpu``) CUDA."""

from __future__ import annotations

import numpy as np
import pytest

from pbdata.generators.minislope import (
    MiniSlopeConfig,
)
from pbdata.generators.minislope.relax import RelaxStats, relax_batch

CFG = MiniSlopeConfig()


def _torch_cases():
    rng = np.random.default_rng(11)
    h0 = rng.random((4, 24, 21)) * 2.0
    s = h0 - rng.random((4, 24, 21)) * 0.7
    boxes = np.array([[0, 24, 0, 21], [6, 14, 5, 15], [10, 12, 9, 11], [4, 4, 0, 21]])  # last: empty
    return h0, s, np.array([31.0, 34.0, 37.0, 33.0]), boxes


@pytest.mark.parametrize("gain, floor", [(1.0, 0.0), (0.6, np.array([0.0, 0.4, -0.3, 0.0]))])
def test_torch_batched_relaxation_equals_compiled_kernel(gain, floor):
    """relax_batch_torch (whole-batch tensor updates masked by the boxes) gives relax_batch's heights
    and stats bit for bit: box starts, an empty box, a partial gain and per-world floors."""
    import torch

    from pbdata.generators.minislope.relax_torch import relax_batch_torch

    h0, s, repose, boxes = _torch_cases()
    hb = h0.copy()
    ref = relax_batch(hb, s, repose, 0.25, boxes, gain, 1e-4, 100000, floor)
    ht = torch.tensor(h0)
    got = relax_batch_torch(ht, torch.tensor(s), repose, 0.25, boxes, gain, 1e-4, 100000, floor)
    assert np.array_equal(ht.numpy(), hb)
    assert got == ref
    assert got[3] == RelaxStats(0, 0, True, 0.0, (0, 0, 0, 0)) and ref[0].sweeps > 20


@pytest.mark.gpu
def test_torch_batched_relaxation_on_cuda_equals_compiled_kernel():
    """On a GPU the torch path still equals the CPU kernel bit for bit (IEEE int / float32 ops only)."""
    import torch

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    from pbdata.generators.minislope.relax_torch import relax_batch_torch

    h0, s, repose, boxes = _torch_cases()
    hb = h0.copy()
    ref = relax_batch(hb, s, repose, 0.25, boxes)
    ht = torch.tensor(h0, device="cuda")
    got = relax_batch_torch(ht, torch.tensor(s, device="cuda"), repose, 0.25, boxes)
    assert np.array_equal(ht.cpu().numpy(), hb) and got == ref
