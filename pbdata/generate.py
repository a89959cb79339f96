"""Resumable generation: commit whole episodes in batches; resume exactly where it stopped.

A generator is a ``Plan``: a count of work units and a deterministic function that turns a
unit number into whole episodes (a unit may hold several episodes, e.g. one matched group).
Each unit draws from its own ``np.random.default_rng([seed, unit])``, so skipping committed
units on ``--resume`` reproduces the uninterrupted run bit for bit, and the content hash of a
resumed store equals that of a store written in one go.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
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


def run(plan: Plan, out: str | Path, mode: str = "create", progress: bool = True, workers: int | None = None) -> Store:
    """Write ``plan`` to ``out`` (mode: create | resume | overwrite); return the open store.

    ``workers`` processes (default: one per core, at most 8) build units in parallel while
    this process writes; units are committed in order, so the bytes written do not depend on
    the worker count.
    """
    workers = max(1, min(os.cpu_count() or 1, 8) if workers is None else workers)
    # The pool is forked before the store's lock is taken, so no worker inherits the lock.
    pool = _pool(plan, workers) if workers > 1 and plan.unit_count > 1 else None
    try:
        store = Store.create(out, generator=plan.generator, config=plan.config, optional_fields=plan.optional_fields,
                             hidden_fields=plan.hidden_fields, mode=mode)
    except BaseException:
        if pool is not None:
            pool.terminate()
        raise
    done = store.units_done
    bar = _bar(plan.unit_count, done, plan.generator, progress)
    units = pool.imap(_make_unit, range(done, plan.unit_count)) if pool else map(plan.make_unit, range(done, plan.unit_count))
    try:
        while done < plan.unit_count:
            stop = min(done + plan.batch_units, plan.unit_count)
            episodes = [ep for _ in range(done, stop) for ep in next(units)]
            store.append(episodes, units_done=stop)
            bar.update(stop - done)
            done = stop
    finally:
        bar.close()
        store.close()
        if pool is not None:
            pool.terminate()
    return Store.open(out)


_PLAN: Plan | None = None  # the plan a forked worker builds units of


def _make_unit(u: int) -> list[Episode]:
    return _PLAN.make_unit(u)


def _pool(plan: Plan, workers: int):
    global _PLAN
    _PLAN = plan
    return multiprocessing.get_context("fork").Pool(workers)


def _bar(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="unit", disable=not enabled, leave=False)
