"""Transcendental functions whose bits do not depend on the CPU.

numpy dispatches ``np.exp`` on float64 arrays to an AVX-512F kernel where the CPU has one and to
the C library's scalar ``exp`` elsewhere; the two differ by an ulp on some inputs. One ulp in a
terrain height moves a fixed-point quantum or a threshold in the scoop, and from there a whole
episode, so a generator's state may only pass through operations IEEE 754 rounds exactly
(+, -, *, /, sqrt, rint, ldexp, comparisons). Each numpy call below is one such operation on
whole arrays: numpy never fuses two ufunc calls into an FMA, so every CPU computes the same bits.
"""

from __future__ import annotations

import numpy as np

# Cody-Waite split of ln 2 (fdlibm): LN2_HI has 21 trailing zero bits, so k * LN2_HI is exact for
# |k| < 2**21 and r = x - k ln 2 is formed without cancellation error.
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00
# 1/j! for j = 13..0: on |r| <= ln2/2 the Taylor tail after degree 13 is below 4e-18 (< 0.04 ulp).
_TAYLOR = tuple(1.0 / float(np.prod(np.arange(1, j + 1, dtype=np.float64))) for j in range(13, -1, -1))
_X_MAX = 709.782712893384  # exp overflows above
_X_MIN = -745.1332191019412  # exp is 0 below


def exp(x) -> np.ndarray:
    """exp(x) elementwise, float64, identical on every IEEE 754 CPU; within 2 ulp of the true value.

    x: array-like of any shape; NaN stays NaN, +inf gives inf, -inf gives 0.
    """
    x = np.asarray(x, dtype=np.float64)
    nan = np.isnan(x)
    xc = np.where(nan, 0.0, np.clip(x, _X_MIN, _X_MAX))
    k = np.rint(xc * _INV_LN2)
    r = (xc - k * _LN2_HI) - k * _LN2_LO  # |r| <= 0.347
    p = np.full_like(r, _TAYLOR[0])
    for c in _TAYLOR[1:]:
        p = p * r + c
    # ldexp in two halves: 2**k alone under- or overflows near the ends of the range
    ki = k.astype(np.int64)
    half = ki // 2
    out = np.ldexp(np.ldexp(p, half), ki - half)
    out = np.where(x > _X_MAX, np.inf, out)
    out = np.where(x < _X_MIN, 0.0, out)
    return np.where(nan, np.nan, out)
