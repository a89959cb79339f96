"""Resumable generation: commit whole episodes in batches; resume exactly where it stopped.

A generator is a ``Plan``: a count of work units and a deterministic function that turns a
unit number into whole episodes (a unit may hold several episodes, e.g. one matched group).
Each unit draws from its own ``np.random.default_rng([seed, unit])``, so skipping committed
units on ``--resume`` reproduces the uninterrupted run bit for bit, and the content hash of a
resumed store equals that of a store written in one go. A plan with ``unit_checkpoints``
also continues a unit killed part-way from its checkpoint; that unit then equals an
uninterrupted one only as far as its generator's checkpoint restores (MPM: same pile and rng,
cold solver warm starts; docs/mpm.md).

``run(..., time_budget_s=S)`` stops cleanly before S seconds have passed: between commits
it starts the next batch of units only when the slowest batch so far would still end in
time, and a plan with ``unit_deadline`` hands the deadline to its units, which stop at a
checkpoint of their own (``BudgetStop``) when their next piece of work would not end by
then. What was committed stays; ``mode="resume"`` continues.

``pbdata.distributed.run`` builds the same units as Ray tasks and commits them the same way.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from pbdata.schema import Episode
from pbdata.store import Store

log = logging.getLogger("pbdata.generate")


class BudgetStop(Exception):
    """A unit stopped at one of its checkpoints because its next piece of work would not end
    before the run's deadline (``run(time_budget_s=)``); resuming continues from there."""


@dataclasses.dataclass
class Plan:
    """What a generator will write."""

    generator: str
    """Generator name stored in the store's attributes, e.g. "minislope/decision"."""
    config: Mapping[str, Any]
    """Full JSON-able config (resume refuses a store made with a different one)."""
    unit_count: int
    """Number of work units; recorded in the store as its plan, so a store cut short reads as partial."""
    make_unit: Callable[..., list[Episode]]
    """Deterministic: unit number -> episodes (episode ids must increase with units); with
    ``unit_checkpoints`` it also takes ``unit_dir=``."""
    hidden_fields: Mapping[str, tuple[str, Sequence[int]]] = dataclasses.field(default_factory=dict)
    optional_fields: Sequence[str] = ()
    batch_units: int = 16
    """Units per commit; a kill loses at most this many units of work."""
    made_on: Callable[[], Mapping[str, Any]] | None = None
    """Called once per run in the writing process: what the units are made on (e.g. the GPU);
    kept with the episodes it made (``Store.append(made_on=)``), outside the content hash."""
    record_count: int | None = None
    """Records of the whole plan when every unit's size is fixed (``pbdata info``: "512 of 3,840"),
    else None."""
    unit_checkpoints: bool = False
    """make_unit(u, unit_dir) checkpoints a unit's partial work in unit_dir (``<out>.units/``) and
    continues from it, so a kill loses less than a unit (long GPU units: one MPM segment). Its
    checkpoints are files or folders named ``<kind>-<unit>``; a committed unit's are deleted."""
    unit_deadline: bool = False
    """make_unit(u, ..., deadline=) also takes the run's deadline (``time.monotonic()`` seconds, None
    without a budget) and raises ``BudgetStop`` at a checkpoint when its next piece of work would
    not end by then (MPM: a batch of segments outlasts a 10-minute GPU call)."""


def run(plan: Plan, out: str | Path, mode: str = "create", progress: bool = True, workers: int | None = None,
        time_budget_s: float | None = None) -> Store:
    """Write ``plan`` to ``out`` (mode: create | resume | overwrite); return the open store.

    ``workers`` processes (default: one per core, at most 8) build units in parallel while
    this process writes; units are committed in order, so the bytes written do not depend on
    the worker count. ``time_budget_s``: stop cleanly before this many seconds from now (see
    the module docstring); the store is then partial and ``mode="resume"`` continues it.
    """
    if time_budget_s is not None and not time_budget_s > 0:
        raise ValueError(f"time_budget_s must be > 0, got {time_budget_s}")
    deadline = None if time_budget_s is None else time.monotonic() + time_budget_s
    workers = max(1, min(os.cpu_count() or 1, 8) if workers is None else workers)
    unit_dir = unit_dir_of(out) if plan.unit_checkpoints else None
    kwargs: dict[str, Any] = {"unit_dir": unit_dir} if unit_dir else {}
    if plan.unit_deadline and deadline is not None:
        kwargs["deadline"] = deadline
    make_unit = functools.partial(plan.make_unit, **kwargs) if kwargs else plan.make_unit
    # The pool is forked before the store's lock is taken, so no worker inherits the lock.
    pool = _pool(make_unit, workers) if workers > 1 and plan.unit_count > 1 else None
    try:
        store = Store.create(out, generator=plan.generator, config=plan.config, optional_fields=plan.optional_fields,
                             hidden_fields=plan.hidden_fields, mode=mode, planned_units=plan.unit_count,
                             planned_records=plan.record_count)
    except BaseException:
        if pool is not None:
            pool.terminate()
        raise
    if mode != "resume":  # partial units (or units a Ray run built, pbdata.distributed) of the store just replaced
        shutil.rmtree(unit_dir_of(out), ignore_errors=True)
    made_on = plan.made_on() if plan.made_on else None
    done = store.units_done
    bar = progress_bar(plan.unit_count, done, plan.generator, progress)
    units = pool.imap(_make_unit, range(done, plan.unit_count)) if pool else map(make_unit, range(done, plan.unit_count))
    batch_s: list[float] = []  # wall time of each commit batch of this run
    try:
        while done < plan.unit_count:
            stop = min(done + plan.batch_units, plan.unit_count)
            if deadline is not None and batch_s and not plan.unit_deadline \
                    and time.monotonic() + max(batch_s) > deadline:
                log.info("time budget: stopping before unit %d of %d (the slowest batch took %.1f s)", done,
                         plan.unit_count, max(batch_s))
                break
            t0 = time.monotonic()
            try:
                episodes = [ep for _ in range(done, stop) for ep in next(units)]
            except BudgetStop as e:
                log.info("time budget: unit %d stopped at a checkpoint (%s)", done, e)
                break
            store.append(episodes, units_done=stop, made_on=made_on)
            batch_s.append(time.monotonic() - t0)
            if unit_dir is not None:  # committed: their checkpoints are spent
                for p in unit_dir.glob("*"):
                    if (unit := unit_of(p)) is not None and unit < stop:
                        shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
            bar.update(stop - done)
            done = stop
    finally:
        bar.close()
        store.close()
        if pool is not None:
            pool.terminate()
    if done == plan.unit_count:  # finished: no partial or built unit left to continue
        shutil.rmtree(unit_dir_of(out), ignore_errors=True)
    return Store.open(out)


def unit_dir_of(out: str | Path) -> Path:
    """Folder of a store's unit checkpoints (``Plan.unit_checkpoints``): ``<out>.units`` beside it."""
    out = Path(out)
    return out.with_name(out.name + ".units")


def unit_of(path: Path) -> int | None:
    """Unit number in a checkpoint's name (file ``<kind>-<unit>.<ext>`` or folder ``<kind>-<unit>``), or None."""
    tail = path.stem.rsplit("-", 1)[-1]
    return int(tail) if tail.isdigit() else None


_MAKE_UNIT: Callable[[int], list[Episode]] | None = None  # what a forked worker builds units with


def _make_unit(u: int) -> list[Episode]:
    return _MAKE_UNIT(u)


def _pool(make_unit: Callable[[int], list[Episode]], workers: int):
    global _MAKE_UNIT
    _MAKE_UNIT = make_unit
    return multiprocessing.get_context("fork").Pool(workers)


def progress_bar(total: int, initial: int, desc: str, enabled: bool):
    """The tqdm bar of a generate run: ``total`` units, ``initial`` of them committed before."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="unit", disable=not enabled, leave=False)
