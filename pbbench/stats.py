"""Uncertainty of a reported mean and of a paired difference.

Leaderboard rows hold one value per independent unit (a training seed, or a material for the
MPM tables). Their interval is Student's t over those units: with n = 3 a percentile bootstrap
of the mean can only return [min, max] (an all-minimum resample has probability 1/27 > 2.5 %),
which is a range, not a 95 % interval. t needs n >= 2 and is honest about small n through its
n - 1 degrees of freedom (t_0.975 = 2.78 at n = 5).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import stats as sps

from pbbench.errors import DataError

LEVEL = 0.95


@dataclasses.dataclass(frozen=True)
class Interval:
    """A mean with its two-sided interval; low and high are NaN when n < 2."""

    mean: float
    low: float
    high: float
    n: int
    method: str
    """What was resampled or assumed, e.g. "t over 5 seeds (df 4)"."""

    def excludes_zero(self) -> int:
        """+1 when the interval lies above zero, -1 below, 0 when it holds zero or is undefined."""
        if not (np.isfinite(self.low) and np.isfinite(self.high)):
            return 0
        return 1 if self.low > 0.0 else -1 if self.high < 0.0 else 0


def _values(values, what: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise DataError(f"{what}: no values")
    return v


def t_interval(values, unit: str = "seed", level: float = LEVEL) -> Interval:
    """Student-t interval of the mean of ``values`` (n,), one value per independent ``unit``.

    NaN values (a quantity a run did not produce) give a NaN mean and interval."""
    v = _values(values, "t_interval")
    n = v.size
    method = f"t over {n} {unit}{'s' if n != 1 else ''} (df {n - 1})"
    mean = float(v.mean())
    if n < 2 or not np.isfinite(v).all():
        return Interval(mean, float("nan"), float("nan"), n, method)
    sem = float(v.std(ddof=1)) / np.sqrt(n)
    half = float(sps.t.ppf(0.5 + level / 2.0, n - 1)) * sem
    return Interval(mean, mean - half, mean + half, n, method)


def t_test_p(values) -> float:
    """Two-sided p of the one-sample t test of mean(values) = 0; NaN when n < 2 or a value is NaN."""
    v = _values(values, "t_test_p")
    if v.size < 2 or not np.isfinite(v).all():
        return float("nan")
    sem = float(v.std(ddof=1)) / np.sqrt(v.size)
    if sem == 0.0:  # every unit agrees exactly
        return 1.0 if v[0] == 0.0 else 0.0
    return float(2.0 * sps.t.sf(abs(float(v.mean()) / sem), v.size - 1))


def paired_t_interval(a, b, unit: str = "seed", level: float = LEVEL) -> Interval:
    """t interval of mean(a - b) over paired units: a[i] and b[i] share seed i and targets."""
    a, b = _values(a, "paired_t_interval"), _values(b, "paired_t_interval")
    if a.shape != b.shape:
        raise DataError(f"paired_t_interval: {a.size} values against {b.size}; pairs need equal counts")
    return t_interval(a - b, unit=unit, level=level)


def bootstrap_ci(values, replicates: int = 10_000, level: float = LEVEL, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high): BCa bootstrap interval of the mean of ``values`` (n,) (scipy.stats.bootstrap).

    For resampling units that are many (groups, materials); with n < 2 the interval is NaN."""
    v = _values(values, "bootstrap_ci")
    if v.size < 2:
        return float(v[0]), float("nan"), float("nan")
    if np.ptp(v) <= 1e-12 * max(1.0, float(np.abs(v).max())):  # BCa is undefined without spread
        return float(v.mean()), float(v.min()), float(v.max())
    res = sps.bootstrap((v,), np.mean, n_resamples=replicates, confidence_level=level, method="BCa",
                        rng=np.random.default_rng(seed))
    return float(v.mean()), float(res.confidence_interval.low), float(res.confidence_interval.high)


def paired_bootstrap_ci(a, b, replicates: int = 10_000, level: float = LEVEL, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high) of mean(a - b), resampling the pairs (paper App. C.4: over materials)."""
    return bootstrap_ci(np.asarray(a, np.float64) - np.asarray(b, np.float64), replicates, level, seed)
