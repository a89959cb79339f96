"""Compiled scoop kernels (``kernels.py``): the sums and series that reach the data give numpy's bits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbdata.generators.minislope import kernels


@pytest.mark.parametrize("n", [1, 7, 8, 9, 127, 128, 129, 255, 256, 257, 300, 1031, 9001])
def test_compiled_mean_has_numpy_bits(n):
    """The sweep's mean cohesion is summed in numpy's pairwise order, so the compiled mean and
    ``np.mean`` agree to the bit (the capacity, and so V, depends on it)."""
    rng = np.random.default_rng(n)
    a = rng.lognormal(2.0, 1.0, n)
    assert kernels._pairwise_sum(a, n) == np.sum(a)
    rows = np.arange(n).reshape(n, 1) % 40
    rows[1::3] = -1  # samples off the world are left out
    cols = (np.arange(n).reshape(n, 1) * 7) % 40
    field = rng.lognormal(2.0, 1.0, (40, 40))
    count, mean = kernels._gather_mean(field, rows, cols)
    on = rows >= 0
    assert count == on.sum() and mean == field[rows[on], cols[on]].mean()


def test_resistance_factor_equals_the_scalar_taylor_series():
    """The vectorised, shortcut resistance kernel gives the bits of the plain per-sample series
    sum_j x^j / j! (x = L log(1 - drop), 24 terms), for firm, fully loose and partly loose cells."""
    rng = np.random.default_rng(0)
    kmap = rng.uniform(60.0, 480.0, (30, 30))
    loos = rng.uniform(0.0, 1.0, (30, 30))
    loos[rng.random((30, 30)) < 0.3] = 0.0
    loos[rng.random((30, 30)) < 0.3] = 1.0
    rows, cols = rng.integers(-1, 30, (23, 11)), rng.integers(0, 30, (23, 11))
    log_keep = math.log1p(-0.6)
    want = np.zeros(rows.shape)
    for k, m in np.ndindex(rows.shape):
        if rows[k, m] >= 0:
            x, term, total = loos[rows[k, m], cols[k, m]] * log_keep, 1.0, 1.0
            for j in range(1, 25):
                term = term * x / j
                total += term
            want[k, m] = kmap[rows[k, m], cols[k, m]] * total
    got = kernels._resistance_kernel(kmap, loos, rows, cols, log_keep)
    assert np.array_equal(got, want)
