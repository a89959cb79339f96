"""Config validation shared by the generators' config dataclasses (errors name field and value)."""

from __future__ import annotations

import math


def check_in(name: str, value: float, lo: float, hi: float, lo_open: bool = True, hi_open: bool = False) -> None:
    """Raise ValueError unless ``value`` lies in the interval (lo, hi] (brackets as given)."""
    ok_lo = value > lo if lo_open else value >= lo
    ok_hi = value < hi if hi_open else value <= hi
    if not (isinstance(value, (int, float)) and math.isfinite(value) and ok_lo and ok_hi):
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        raise ValueError(f"{name} must be in {lb}{lo:g}, {hi:g}{rb}, got {value!r}")


def check_range(name: str, pair: tuple[float, float], lo: float, hi: float, lo_open: bool = False) -> None:
    """Raise ValueError unless ``pair`` is (low, high) with low <= high, both in [lo, hi]."""
    if not (isinstance(pair, tuple) and len(pair) == 2):
        raise ValueError(f"{name} must be a (low, high) pair, got {pair!r}")
    check_in(f"{name}[0]", pair[0], lo, hi, lo_open=lo_open)
    check_in(f"{name}[1]", pair[1], lo, hi, lo_open=lo_open)
    if pair[0] > pair[1]:
        raise ValueError(f"{name} must have low <= high, got {pair!r}")
