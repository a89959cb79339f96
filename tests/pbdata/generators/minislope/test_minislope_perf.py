"""MiniSlope benchmarks (``minislope/perf.py``) at tiny size."""

from __future__ import annotations

import numpy as np

from pbdata.generators.minislope import (
    MiniSlopeConfig,
    perf,
)

CFG = MiniSlopeConfig()


def test_perf_measure_smoke():
    """perf.measure runs at a tiny size and reports positive rates and a closed volume budget."""
    out = perf.measure(seconds=0.05, processes=1, worlds=1, scoops_per_world=3, batch=2, device="cpu", torch_batch=2)
    for key in ("relax_cell_updates_per_s", "memcpy_ceiling_cell_updates_per_s", "numpy_reference_cell_updates_per_s",
                "scoops_per_s", "scoops_per_s_with_copy", "relax_batched_cell_updates_per_s",
                "relax_torch_cell_updates_per_s"):
        assert out[key] > 0
    assert out["relax_torch_equals_compiled_kernel"] is True
    assert out["volume_budget_worst_rel_error"] < 1e-9
    assert out["relax_rounds"] >= 3
    assert 0 < out["relax_fraction_of_memcpy_ceiling"] and 0 < out["relax_batched_fraction_of_memcpy_ceiling"]


def test_perf_rounds_interleave_and_pair_the_measurements():
    """perf._rounds runs every measurement once per round (so a per-round ratio compares them on the same
    machine state) and returns per-round rates in order (measure's paired keys: test_perf_measure_smoke)."""
    calls: list[str] = []

    def fn(name, count, seconds):
        def run():
            calls.append(name)
            return count * len(calls), seconds
        return run

    r = perf._rounds(0.0, {"a": fn("a", 10, 2.0), "b": fn("b", 1, 0.5)}, min_rounds=3)
    assert calls == ["a", "b"] * 3
    assert np.array_equal(r["a"], [5.0, 15.0, 25.0]) and np.array_equal(r["b"], [4.0, 8.0, 12.0])
