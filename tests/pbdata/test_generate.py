"""Unit checkpoints (``Plan.unit_checkpoints``): a killed unit continues from its checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata import generate


def _plan(log: list, crash_unit: int | None) -> generate.Plan:
    """Two-step units: step 1 checkpoints; the crash unit dies between its steps on the first try."""

    def make_unit(u: int, unit_dir=None):
        ck = unit_dir / f"unit-{u:04d}.txt"
        if not ck.exists():
            log.append((u, "step1"))
            unit_dir.mkdir(parents=True, exist_ok=True)
            ck.write_text("step1 done")
            if u == crash_unit:
                raise KeyboardInterrupt  # killed between the unit's two steps
        log.append((u, "step2"))
        return [make_episode(np.random.default_rng(u), u, 3)]

    return generate.Plan(generator="test/units", config={"n": 3}, unit_count=3, make_unit=make_unit,
                         hidden_fields=HIDDEN, batch_units=1, unit_checkpoints=True)


def test_killed_unit_resumes_from_its_checkpoint_and_spent_ones_are_removed(tmp_path):
    """Resume runs only the killed unit's second step; committed units' checkpoints are deleted."""
    out = tmp_path / "s.zarr"
    log: list = []
    with pytest.raises(KeyboardInterrupt):
        generate.run(_plan(log, crash_unit=1), out, progress=False, workers=1)
    assert log == [(0, "step1"), (0, "step2"), (1, "step1")]
    units = generate.unit_dir_of(out)
    assert sorted(p.name for p in units.iterdir()) == ["unit-0001.txt"]  # unit 0 committed: spent

    log.clear()
    store = generate.run(_plan(log, crash_unit=None), out, mode="resume", progress=False, workers=1)
    assert log == [(1, "step2"), (2, "step1"), (2, "step2")]
    assert store.units_done == 3 and not units.exists()  # finished: the folder goes too

    fresh = generate.run(_plan([], crash_unit=None), tmp_path / "fresh.zarr", progress=False, workers=1)
    assert store.content_hash == fresh.content_hash


def test_a_new_store_discards_stale_checkpoints(tmp_path):
    """Overwrite (or create) never continues a checkpoint left by an earlier store at that path."""
    out = tmp_path / "s.zarr"
    with pytest.raises(KeyboardInterrupt):
        generate.run(_plan([], crash_unit=1), out, progress=False, workers=1)
    log: list = []
    generate.run(_plan(log, crash_unit=None), out, mode="overwrite", progress=False, workers=1)
    assert (1, "step1") in log


def test_made_on_is_kept_per_run_of_episodes_outside_the_hash(tmp_path):
    """A resume on another machine adds a second made_on entry; the same machine extends the entry."""
    out = tmp_path / "s.zarr"
    p = _plan([], crash_unit=1)
    p.made_on = lambda: {"gpu": "A"}
    with pytest.raises(KeyboardInterrupt):
        generate.run(p, out, progress=False, workers=1)
    p = _plan([], crash_unit=None)
    p.made_on = lambda: {"gpu": "B"}
    store = generate.run(p, out, mode="resume", progress=False, workers=1)
    assert store.meta["made_on"] == [{"episodes": [0, 1], "gpu": "A"}, {"episodes": [1, 3], "gpu": "B"}]
    same = _plan([], crash_unit=None)
    same.made_on = lambda: {"gpu": "A"}
    one = generate.run(same, tmp_path / "one.zarr", progress=False, workers=1)
    assert one.meta["made_on"] == [{"episodes": [0, 3], "gpu": "A"}]
    assert one.content_hash == store.content_hash
