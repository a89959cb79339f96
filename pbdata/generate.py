"""Resumable generation: commit whole episodes in batches; resume exactly where it stopped.

A generator is a ``Plan``: a count of work units and a deterministic function that turns a
unit number into whole episodes (a unit may hold several episodes, e.g. one matched group).
Each unit draws from its own ``np.random.default_rng([seed, unit])``, so skipping committed
units on ``--resume`` reproduces the uninterrupted run bit for bit, and the content hash of a
resumed store equals that of a store written in one go.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from pbdata.schema import Episode
from pbdata.store import Store


@dataclasses.dataclass
class Plan:
    """What a generator will write."""

    generator: str
    """Generator name stored in the store's attributes, e.g. "minislope/decision"."""
    config: Mapping[str, Any]
    """Full JSON-able config (resume refuses a store made with a different one)."""
    unit_count: int
    """Number of work units."""
    make_unit: Callable[[int], list[Episode]]
    """Deterministic: unit number -> episodes (episode ids must increase with units)."""
    hidden_fields: Mapping[str, tuple[str, Sequence[int]]] = dataclasses.field(default_factory=dict)
    optional_fields: Sequence[str] = ()
    batch_units: int = 16
    """Units per commit; a kill loses at most this many units of work."""


def run(plan: Plan, out: str | Path, mode: str = "create", progress: bool = True) -> Store:
    """Write ``plan`` to ``out`` (mode: create | resume | overwrite); return the open store."""
    store = Store.create(
        out,
        generator=plan.generator,
        config=plan.config,
        optional_fields=plan.optional_fields,
        hidden_fields=plan.hidden_fields,
        mode=mode,
    )
    done = store.units_done
    bar = _bar(plan.unit_count, done, plan.generator, progress)
    try:
        while done < plan.unit_count:
            stop = min(done + plan.batch_units, plan.unit_count)
            episodes = [ep for u in range(done, stop) for ep in plan.make_unit(u)]
            store.append(episodes, units_done=stop)
            bar.update(stop - done)
            done = stop
    finally:
        bar.close()
        store.close()
    return Store.open(out)


def _bar(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="unit", disable=not enabled, leave=False)
