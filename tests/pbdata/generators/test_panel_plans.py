"""Panel plans: the planned record count equals what generation writes; bad seeds are refused."""

from __future__ import annotations

import pytest

from pbdata import generate
from pbdata.generators.minislope import panels


@pytest.mark.parametrize("panel, split_sizes", [
    ("rollout", {"val": 2}), ("sequential", {"train": 1}), ("tiles", {"train": 4, "val": 4}),
    ("decision", {"val": 4}), ("revisit", {"val": 1}),
])
def test_planned_record_count_equals_the_records_written(tmp_path, panel, split_sizes):
    """A finished store holds exactly the plan's records and units, and reads as complete."""
    plan = panels.plan(panel, "smoke", seed=0, split_sizes=split_sizes)
    store = generate.run(plan, tmp_path / "s.zarr", progress=False, workers=1)
    assert store.n_records == plan.record_count == store.planned_records
    assert store.units_done == plan.unit_count == store.planned_units and store.complete is True


def test_revisit_training_units_leave_the_record_count_open():
    """Training revisit gaps are drawn, so the plan names units only."""
    assert panels.plan("revisit", "smoke").record_count is None


@pytest.mark.parametrize("seed", [-1, 1.5])
def test_plan_refuses_a_seed_numpy_cannot_take(seed):
    """A negative or non-integer seed is a ValueError naming it, before any unit is built."""
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        panels.plan("rollout", "smoke", seed=seed)
