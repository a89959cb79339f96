"""Uncertainty: percentile bootstrap of a mean, paired bootstrap of a difference."""

from __future__ import annotations

import numpy as np


def bootstrap_ci(values, replicates: int = 10_000, level: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high): percentile bootstrap interval of the mean of ``values`` (n,)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("bootstrap_ci: no values")
    if v.size == 1:
        return float(v[0]), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, (replicates, v.size))].mean(1)
    alpha = (1.0 - level) / 2.0
    return float(v.mean()), float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


def paired_bootstrap_ci(a, b, replicates: int = 10_000, level: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high) of mean(a - b), resampling the pairs (paper App. C.4: over materials)."""
    return bootstrap_ci(np.asarray(a, np.float64) - np.asarray(b, np.float64), replicates, level, seed)
