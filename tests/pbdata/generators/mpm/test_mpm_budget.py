"""Time-budgeted generation (``pbdata generate --time-budget``): stop cleanly before the budget
runs out, at a commit or at a unit's own checkpoint, and continue with ``--resume`` (stand-in
plans, no simulator; the MPM segment stopped by its budget: test_archive.py, slow)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata import generate


class _Clock:
    """A monotonic clock that moves only when a unit "works" (``sleep``): the budget decisions are
    exact, whatever the machine's load (real commits and forks cost no simulated time)."""

    def __init__(self):
        self.t = 1000.0

    def monotonic(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


@pytest.fixture
def clock(monkeypatch):
    c = _Clock()
    monkeypatch.setattr(generate, "time", c)
    return c


def _sleepy_plan(unit_s: float, units: int = 6, clock: _Clock | None = None) -> generate.Plan:
    def make_unit(u: int):
        if clock is not None:
            clock.sleep(unit_s)
        return [make_episode(np.random.default_rng(u), u, 2)]

    return generate.Plan(generator="test/sleepy", config={"n": units}, unit_count=units, make_unit=make_unit,
                         hidden_fields=HIDDEN, batch_units=1)


def test_time_budget_stops_before_the_deadline_and_resume_completes(tmp_path, clock):
    """Commit units while the slowest so far still fits; stop in time; --resume gives the one-go store.
    Units of 0.25 s in a 1.1 s budget: four fit (1.0 s), a fifth would end at 1.25 s."""
    out = tmp_path / "s.zarr"
    t0 = clock.monotonic()
    store = generate.run(_sleepy_plan(0.25, clock=clock), out, progress=False, workers=1, time_budget_s=1.1)
    assert clock.monotonic() - t0 <= 1.1
    assert store.units_done == 4 and store.complete is False
    done = generate.run(_sleepy_plan(0.0), out, mode="resume", progress=False, workers=1)
    whole = generate.run(_sleepy_plan(0.0), tmp_path / "whole.zarr", progress=False, workers=1)
    assert done.complete and done.content_hash == whole.content_hash
    with pytest.raises(ValueError, match="time_budget_s must be > 0, got 0"):
        generate.run(_sleepy_plan(0.0), tmp_path / "x.zarr", progress=False, time_budget_s=0)


def _stepping_plan(log: list, step_s: float, clock: _Clock) -> generate.Plan:
    """Units of three steps that checkpoint into a folder ``unit-UUUU/`` and stop at the deadline."""

    def make_unit(u: int, unit_dir=None, deadline=None):
        folder = unit_dir / f"unit-{u:04d}"
        folder.mkdir(parents=True, exist_ok=True)
        for k in range(3):
            mark = folder / f"step-{k}"
            if mark.exists():
                continue
            if deadline is not None and clock.monotonic() + step_s > deadline:
                raise generate.BudgetStop(f"unit {u} before step {k}")
            clock.sleep(step_s)
            log.append((u, k))
            mark.write_text("done")
        return [make_episode(np.random.default_rng(u), u, 2)]

    return generate.Plan(generator="test/steps", config={"n": 3}, unit_count=3, make_unit=make_unit,
                         hidden_fields=HIDDEN, batch_units=1, unit_checkpoints=True, unit_deadline=True)


def test_a_unit_stops_at_its_own_checkpoint_and_resume_continues_it(tmp_path, clock):
    """A unit handed the deadline stops between its steps; resume runs only the steps left; a
    committed unit's checkpoint folder is deleted."""
    out = tmp_path / "s.zarr"
    log: list = []
    store = generate.run(_stepping_plan(log, 0.2, clock), out, progress=False, workers=1, time_budget_s=0.9)
    # Steps of 0.2 s in 0.9 s: unit 0 (0.6 s) commits, unit 1 runs one step and stops before its second.
    assert store.units_done == 1 and log == [(0, 0), (0, 1), (0, 2), (1, 0)]
    folders = sorted(p.name for p in generate.unit_dir_of(out).iterdir())
    assert folders == ["unit-0001"]  # unit 0 committed: its folder is spent
    seen = len(log)
    store = generate.run(_stepping_plan(log, 0.0, clock), out, mode="resume", progress=False, workers=1)
    assert store.complete and sorted(log[seen:] + log[:seen]) == [(u, k) for u in range(3) for k in range(3)]
    assert not generate.unit_dir_of(out).exists()


def test_mpm_time_budget_fits_only_what_ends_in_time():
    """Start work whose estimate (times the safety factor, plus the reserve) ends before the
    deadline; start anything while nothing has been timed."""
    from pbdata.generators.mpm.collect import TimeBudget

    b = TimeBudget(time.monotonic() + 100.0, safety=1.25, reserve_s=10.0)
    assert b.fits(None) and b.fits(60.0) and not b.fits(80.0)
    assert 99.0 < b.left_s() <= 100.0


def test_scoop_clock_plans_with_the_rounds_scoops_took_not_their_bound(tmp_path):
    """The clock predicts a scoop from the most rounds a finished scoop took (capped by the bound)
    and the measured round time; it keeps what it saw in the units folder for the next window,
    and another device's round time is not used."""
    from pbdata.generators.mpm.collect import ScoopClock

    c = ScoopClock(device="NVIDIA H200")
    assert c.scoop_s(4000, None) is None  # nothing timed: no estimate (the budget lets it start)
    assert c.scoop_s(4000, 0.1) == pytest.approx(400.0)  # nothing measured: the bound at the batch's round time
    c.add(1466 + 120, wall_s=100.0)
    c.add(1300 + 120)  # a resumed segment's record: steps, no wall time
    assert c.round_steps == [1586, 1420] and c.round_s == pytest.approx(100.0 / 1586)
    assert c.scoop_s(4000, 0.5) == pytest.approx(1586 * 100.0 / 1586)
    assert c.scoop_s(1000, 0.5) == pytest.approx(1000 * 100.0 / 1586)  # never more rounds than the bound
    c.save(tmp_path)
    same = ScoopClock.load(tmp_path, "NVIDIA H200")
    other = ScoopClock.load(tmp_path, "NVIDIA H100 80GB HBM3")
    assert same.to_dict() == c.to_dict()
    assert other.round_steps == c.round_steps and other.round_s is None
    assert ScoopClock.load(tmp_path / "none", "x").to_dict() == {"round_steps": [], "round_s": None, "device": "x"}
    (tmp_path / "scoop-clock.json").write_text("{not json")
    assert ScoopClock.load(tmp_path, "NVIDIA H200").round_steps == []
    for _ in range(ScoopClock.KEEP + 5):
        c.add(10, wall_s=1.0)
    assert len(c.round_steps) == ScoopClock.KEEP


def test_a_scoop_that_fits_by_its_measured_length_starts(monkeypatch):
    """With 300 s left, a scoop bounded at 4,000 rounds of 66 ms (330 s with the safety factor) would be
    refused by its bound, but scoops here took at most 1,586 rounds (131 s): it starts. One that would
    not end even at its measured length is refused."""
    import types

    from pbdata.generators.mpm import collect
    from pbdata.generators.mpm.config import config_for_scale

    now = [0.0]
    monkeypatch.setattr(collect, "time", types.SimpleNamespace(monotonic=lambda: now[0], perf_counter=time.perf_counter))
    cfg = config_for_scale("paper")
    batch = types.SimpleNamespace(step_wall_s=0.066, dt=cfg.solver.dt_s)
    bar = types.SimpleNamespace(set_postfix=lambda **kw: None, update=lambda n: None)
    clock = collect.ScoopClock(device="gpu")
    hooks = collect._hooks(cfg, 0, batch, None, None, collect.TimeBudget(300.0), clock, None, bar, {})
    assert not hooks.may_scoop(lambda: 4000)  # nothing measured: the bound decides
    clock.add(1586)
    assert hooks.may_scoop(lambda: 4000)
    now[0] = 200.0  # 100 s left: 1,586 x 66 ms x 1.25 + 10 s does not end in time
    assert not hooks.may_scoop(lambda: 4000)
    assert collect._hooks(cfg, 0, batch, None, None, None, clock, None, bar, {}).may_scoop(lambda: 10**9)
