"""A generation plan's units as Ray tasks: ``pbdata generate ... --ray [ADDRESS]`` (docs/distributed.md).

Each task builds a run of consecutive units (``Plan.make_unit``, the same call the serial and
``--workers`` paths make) and returns their episodes through Ray's object store; tasks write
nothing into the store. This process is the store's only writer: it commits the tasks' episodes
in unit order, one ``Store.append`` per task, so the bytes and the content hash equal those of
the serial run for the same seed and scale, however the tasks were scheduled. Zarr metadata is
written by each commit (one ``zarr.json`` rename, the store's commit point), so a driver killed at
any moment leaves a store that ``--resume`` continues.

Faults:

- a worker process that dies mid-task (killed, out of memory, node lost) is retried by Ray
  (``max_retries``); only a task's returned episodes are committed, so a retried task adds no
  episode twice and leaves no gap;
- a task that still fails (or raises: a Python exception in a deterministic unit is not retried)
  is reported with its unit ids after every other task has finished: the units before it are
  committed, the built units after it are saved beside the store (``<out>.units/built-<unit>.pkl``)
  and ``--resume`` commits them without rebuilding, after building the failed units again;
- ``time_budget_s`` stops submitting tasks that would not end in time (a plan with
  ``unit_deadline`` gets the deadline and stops at a checkpoint), like ``generate.run``.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import os
import pickle
import shutil
import socket
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from pbdata.errors import PbdataError
from pbdata.generate import BudgetStop, Plan, progress_bar, unit_dir_of, unit_of
from pbdata.generate import run as run_local
from pbdata.generators.minislope import panels
from pbdata.store import Store

log = logging.getLogger("pbdata.distributed")

RAY_TESTED = "ray==2.61.0"
COMMIT_RECORDS = 4096  # most records one append commits (MiniSlope: 25 KB a record with its hidden crops, ~100 MB)
BUILT = "built"  # name of a saved, built but uncommitted task result: <out>.units/built-<first unit>.pkl


class RayError(PbdataError):
    """Ray is missing, or a Ray run could not build every unit (names the units and the fix)."""


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """How ``run`` uses Ray."""

    address: str | None = None
    """Cluster to join (``auto``, ``HOST:6379``, ``ray://HOST:10001``); None starts a local cluster."""
    workers: int | None = None
    """Local cluster: its CPU count (default: every core). With an address: most tasks at once (default: the
    cluster's slots)."""
    num_gpus: float = 0.0
    """GPUs each task asks Ray for (MPM: 1; Ray sets the task's CUDA_VISIBLE_DEVICES to its GPU)."""
    max_retries: int = 3
    """Times Ray reruns a task whose worker process died before the task is reported as failed."""
    units_per_task: int | None = None
    """Consecutive units one task builds (default: the plan's ``batch_units``, fewer when that would leave
    fewer than four tasks per slot)."""

    def __post_init__(self):
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if not self.num_gpus >= 0:
            raise ValueError(f"num_gpus must be >= 0, got {self.num_gpus}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.units_per_task is not None and self.units_per_task < 1:
            raise ValueError(f"units_per_task must be >= 1, got {self.units_per_task}")


def import_ray():
    """The ``ray`` module, or a one-line RayError naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise RayError(f"--ray needs the ray package: pip install -e '.[ray]' (tested: {RAY_TESTED})") from None
    return ray


def task_options(options: RayOptions) -> dict[str, Any]:
    """Resources and retry policy of every task (``ray.remote(...).options(**task_options(o))``)."""
    return {"num_cpus": 1, "num_gpus": options.num_gpus, "max_retries": options.max_retries,
            "retry_exceptions": False}


def remote_build(options: RayOptions):
    """The Ray remote function that builds a run of units, with ``task_options(options)`` applied."""
    ray = import_ray()
    return ray.remote(**task_options(options))(_build)


_MADE_ON: dict[str, Any] = {}  # per worker process: what its tasks are made on, asked once per run


def _build(make_unit, first: int, stop: int, deadline_unix: float | None, made_on, run_id: str) -> dict:
    """Build units [first, stop) in a Ray worker -> {"stop", "episodes", "seconds", "made_on", "budget_stop"}.

    ``deadline_unix`` (wall clock: worker nodes share no monotonic clock) is handed to the units as
    their monotonic ``deadline``; a unit that raises BudgetStop ends the task at that unit."""
    t0 = time.perf_counter()
    kwargs = {} if deadline_unix is None else {"deadline": time.monotonic() + (deadline_unix - time.time())}
    episodes: list = []
    u, budget_stop = first, None
    try:
        for u in range(first, stop):
            episodes += make_unit(u, **kwargs)
        u = stop
    except BudgetStop as e:
        budget_stop = str(e)
    if made_on is not None and run_id not in _MADE_ON:
        _MADE_ON.clear()
        _MADE_ON[run_id] = made_on()
    return {"stop": u, "episodes": episodes, "seconds": time.perf_counter() - t0,
            "made_on": _MADE_ON.get(run_id), "budget_stop": budget_stop}


def run(plan: Plan, out: str | Path, options: RayOptions = RayOptions(), mode: str = "create",
        progress: bool = True, time_budget_s: float | None = None) -> Store:
    """Write ``plan`` to ``out`` with its units built as Ray tasks; return the open store.

    Same store, content hash and modes (create | resume | overwrite) as ``generate.run``. Uses the
    Ray session of this process when there is one, else joins ``options.address`` or starts a local
    cluster (shut down again at the end). Raises RayError naming the failed units when a task
    still fails after its retries; every other unit is built first (module docstring).
    """
    if time_budget_s is not None and not time_budget_s > 0:
        raise ValueError(f"time_budget_s must be > 0, got {time_budget_s}")
    ray = import_ray()
    deadline = None if time_budget_s is None else time.monotonic() + time_budget_s
    out = Path(out).resolve()  # workers may run in another folder
    units_path = unit_dir_of(out)
    started = not ray.is_initialized()
    if started:
        _init(ray, options)
    store = None
    try:
        slots = _slots(ray, options, local=started and options.address is None)  # before anything is written
        store = Store.create(out, generator=plan.generator, config=plan.config, optional_fields=plan.optional_fields,
                             hidden_fields=plan.hidden_fields, mode=mode, planned_units=plan.unit_count,
                             planned_records=plan.record_count)
        if mode != "resume":
            shutil.rmtree(units_path, ignore_errors=True)  # partial or built units of the store just replaced
        done = _Driver(ray, plan, store, units_path, options, slots, deadline, progress).run()
    finally:
        if store is not None:
            store.close()
        if started:
            ray.shutdown()
    if done == plan.unit_count:
        shutil.rmtree(units_path, ignore_errors=True)  # finished: no partial unit left to continue
    return Store.open(out)


def _init(ray, options: RayOptions) -> None:
    if options.address is None:
        # address "local": always a new cluster of this process, never one a `ray start` left running here
        ray.init(address="local", num_cpus=options.workers or os.cpu_count() or 1, include_dashboard=False,
                 logging_level=logging.WARNING)
    else:
        _check_reachable(options.address)
        try:
            ray.init(address=options.address, logging_level=logging.WARNING)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise RayError(f"--ray {options.address}: cannot join this Ray cluster ({type(e).__name__}: {e}); "
                           "start it with `ray start --head` or pass its address (auto, HOST:6379, "
                           "ray://HOST:10001)") from None


def _check_reachable(address: str) -> None:
    """Raise RayError when a HOST:PORT address does not accept connections: ray.init would wait minutes for
    it (measured: still waiting after 120 s on a closed port); ``auto`` and ``ray://`` fail by themselves."""
    host, sep, port = address.rpartition(":")
    if "://" in address or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as e:
        raise RayError(f"--ray {address}: nothing answers there ({e.strerror or e}); start the head with "
                       "`ray start --head --port=6379` and pass its HOST:PORT, or --ray auto on a cluster node") from None


def _slots(ray, options: RayOptions, local: bool) -> int:
    """Tasks the cluster runs at once: one CPU each, and ``num_gpus`` GPUs each when asked."""
    res = ray.cluster_resources()
    slots = max(1, int(res.get("CPU", 1)))
    if options.num_gpus > 0:
        gpus = res.get("GPU", 0)
        if gpus < options.num_gpus:
            msg = (f"the Ray cluster has {gpus:g} GPUs and each task asks for {options.num_gpus:g}; add GPU nodes, "
                   "or pass --ray-gpus 0 to simulate on CPUs")
            if local:
                raise RayError(msg)
            log.warning("%s (waiting for an autoscaler to add them)", msg)
        slots = min(slots, max(1, int(gpus // options.num_gpus)))
    if options.address is not None and options.workers is not None:
        slots = min(slots, options.workers)
    return slots


class _Driver:
    """Submits tasks, commits their results in unit order, saves what it cannot commit yet."""

    def __init__(self, ray, plan: Plan, store: Store, units_path: Path, options: RayOptions, slots: int,
                 deadline: float | None, progress: bool):
        self.ray, self.plan, self.store, self.units_path = ray, plan, store, units_path
        self.slots, self.deadline = slots, deadline
        # tasks in flight: every slot busy with the next task queued (with --workers on a cluster: no more than
        # that many at once); plus results held for their turn: room for results finished ahead of a slower
        # task before the slots wait for it
        self.in_flight_cap = slots if options.address is not None and options.workers is not None else 2 * slots
        self.window = 4 * slots
        remaining = plan.unit_count - store.units_done
        self.per_task = options.units_per_task or max(1, min(plan.batch_units, math.ceil(remaining / (4 * slots))))
        kwargs: dict[str, Any] = {"unit_dir": units_path} if plan.unit_checkpoints else {}
        make_unit = functools.partial(plan.make_unit, **kwargs) if kwargs else plan.make_unit
        self.make_unit_ref = ray.put(make_unit)  # sent to the object store once, not with every task
        self.made_on_ref = ray.put(plan.made_on) if plan.made_on else None
        self.build = remote_build(options)
        self.run_id = uuid.uuid4().hex
        self.built = self._saved()  # first unit -> (stop, path) of results saved by an earlier run
        self.results: dict[int, dict] = {}  # first unit -> returned result, not yet committed
        self.failed: dict[int, tuple[int, str]] = {}  # first unit -> (stop, why)
        self.task_s: list[float] = []
        self.bar = progress_bar(plan.unit_count, store.units_done, plan.generator, progress)

    def run(self) -> int:
        """Build and commit; return the units committed. Raises RayError when a task failed."""
        plan, ray = self.plan, self.ray
        done = next_unit = self.store.units_done
        in_flight: dict[Any, tuple[int, int]] = {}
        stopping = False  # no new tasks: time budget reached
        try:
            while True:
                while not stopping and next_unit < plan.unit_count and len(in_flight) < self.in_flight_cap \
                        and len(in_flight) + len(self.results) < self.window:
                    if next_unit in self.built:
                        next_unit = self.built[next_unit][0]
                        continue
                    if self._out_of_time(len(in_flight)):
                        stopping = True
                        break
                    stop = min([next_unit + self.per_task, plan.unit_count] + [u for u in self.built if u > next_unit])
                    ref = self.build.remote(self.make_unit_ref, next_unit, stop, self._deadline_unix(),
                                            self.made_on_ref, self.run_id)
                    in_flight[ref] = (next_unit, stop)
                    next_unit = stop
                done = self._commit_ready(done)
                if not in_flight:
                    break
                ready, _ = ray.wait(list(in_flight), num_returns=1)
                for ref in ready:
                    first, stop = in_flight.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as e:
                        why = str(e).strip().splitlines()[-1] if str(e).strip() else ""
                        self.failed[first] = (stop, f"{type(e).__name__}: {why}"[:300])
                        log.warning("units %d..%d failed: %s", first, stop - 1, self.failed[first][1])
                        continue
                    self.task_s.append(result["seconds"])
                    if result["budget_stop"] is not None:
                        log.info("time budget: unit %d stopped at a checkpoint (%s)", result["stop"],
                                 result["budget_stop"])
                        stopping = True
                    self.results[first] = result
                    if self._blocked_before(first):
                        self._save(first)
        finally:
            for ref in in_flight:  # interrupted: stop the work nobody will collect
                ray.cancel(ref, force=True)
            for first in list(self.results):
                self._save(first)
            self.bar.close()
        if self.failed:
            self._raise_failed(done)
        return done

    def _commit_ready(self, done: int) -> int:
        """Commit, in unit order, every result or saved result that continues the store; consecutive ones
        go into one append (up to COMMIT_RECORDS records): an append's cost is mostly fixed (0.55 s for 10
        records, 0.76 s for 160 at load 12 on 2 cores), so the single writer keeps up only in large appends."""
        while True:
            group: list[dict] = []
            records, at = 0, done
            while records < COMMIT_RECORDS:
                if at in self.results:
                    result = self.results.pop(at)
                elif at in self.built:
                    result = self._load(at)
                else:
                    break
                if group and result["made_on"] != group[0]["made_on"]:
                    self.results[at] = result  # another machine: its own append, so made_on stays exact
                    break
                group.append(result)
                records += sum(len(ep) for ep in result["episodes"])
                if result["budget_stop"] is not None or result["stop"] == at:
                    break  # a unit stopped at a checkpoint: nothing after it continues the store
                at = result["stop"]
            if not group:
                return done
            stop = group[-1]["stop"]
            if stop > done:
                self.store.append([ep for r in group for ep in r["episodes"]], units_done=stop,
                                  made_on=group[0]["made_on"])
                self._spend(stop)
                self.bar.update(stop - done)
            if group[-1]["budget_stop"] is not None or stop == done:
                return stop
            done = stop

    def _spend(self, stop: int) -> None:
        """Delete the checkpoints and saved results of units below ``stop`` (committed)."""
        if not self.units_path.is_dir():
            return
        for p in self.units_path.iterdir():
            if (unit := unit_of(p)) is not None and unit < stop:
                shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
        self.built = {u: v for u, v in self.built.items() if u >= stop}

    def _blocked_before(self, first: int) -> bool:
        """True when a failed or budget-stopped task lies before ``first``: its result cannot commit this run."""
        return any(u < first for u in self.failed) or any(
            u < first and r["budget_stop"] is not None for u, r in self.results.items())

    def _out_of_time(self, queued: int) -> bool:
        if self.deadline is None or self.plan.unit_deadline or not self.task_s:
            return False  # unit_deadline plans stop inside their units
        rounds = 1 + queued // self.slots  # the new task waits for the ones queued before it
        return time.monotonic() + rounds * max(self.task_s) > self.deadline

    def _deadline_unix(self) -> float | None:
        if self.deadline is None or not self.plan.unit_deadline:
            return None
        return time.time() + (self.deadline - time.monotonic())

    # ------------------------------------------------------------ saved results
    def _path(self, first: int) -> Path:
        return self.units_path / f"{BUILT}-{first:06d}.pkl"

    def _save(self, first: int) -> None:
        """Keep a result this run cannot commit (after a failed unit, or interrupted) for ``--resume``."""
        result = self.results.pop(first)
        if result["budget_stop"] is not None or result["stop"] == first:
            return  # a partial task: its units continue from their checkpoints instead
        self.units_path.mkdir(parents=True, exist_ok=True)
        path = self._path(first)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
        with open(tmp, "wb") as f:
            pickle.dump({"first": first, **result}, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)  # atomic: a saved result is whole or absent
        self.built[first] = (result["stop"], path)

    def _saved(self) -> dict[int, tuple[int, Path]]:
        out: dict[int, tuple[int, Path]] = {}
        if not self.units_path.is_dir():
            return out
        for p in self.units_path.glob(f".{BUILT}-*.tmp"):  # a save killed before its rename
            p.unlink(missing_ok=True)
        for p in sorted(self.units_path.glob(f"{BUILT}-*.pkl")):
            first = unit_of(p)
            if first is None or first < self.store.units_done:
                continue
            with open(p, "rb") as f:
                stop = pickle.load(f)["stop"]
            out[first] = (stop, p)
        return out

    def _load(self, first: int) -> dict:
        stop, path = self.built.pop(first)
        with open(path, "rb") as f:
            result = pickle.load(f)
        if result["first"] != first or result["stop"] != stop:
            raise RayError(f"{path}: holds units {result['first']}..{result['stop'] - 1}, not those its name says; "
                           "delete it and rerun with --resume")
        return result

    def _raise_failed(self, done: int) -> None:
        spans = [f"{u}..{stop - 1}" if stop - 1 > u else f"{u}" for u, (stop, _) in sorted(self.failed.items())]
        first_why = self.failed[min(self.failed)][1]
        built = sum(stop - u for u, (stop, _) in self.built.items())
        raise RayError(f"units {', '.join(spans)} of {self.plan.generator} failed after their retries ({first_why}); "
                       f"{done} units committed, {built} more built and saved in {self.units_path}; rerun with "
                       "--resume to build the failed units and commit the rest")


def measure(seconds: float = 3.0, workers: int = 2, panel: str = "sequential", seed: int = 0) -> dict[str, Any]:
    """Scoops/s of one MiniSlope plan built serially, with ``workers`` forked processes and as Ray tasks on a
    local cluster of ``workers`` CPUs (``pbbench perf generate``), each written to a temporary store.

    The plan is the ``panel``'s train split, sized so that the serial run takes about ``seconds``. Keys:
    ``<how>_scoops_per_s`` (how: serial, workers, ray; wall clock of the whole ``run`` incl. commits, after
    the workers' first task: numba caches loaded), ``<how>_efficiency`` (rate / (``workers`` x serial rate)),
    ``same_content_hash``, ``ray_start_s`` (``ray.init`` of the local cluster), ``ray_warmup_s`` (the
    first tasks: worker processes start and import pbdata), ``ray_task_overhead_s`` (wall per task and
    slot of 200 empty tasks submitted at once), ``scoop_build_s`` (one process building the plan's scoops,
    no store), ``commit_fixed_s`` + ``commit_per_record_s`` x records: the cost of one ``Store.append`` into
    a new store, fitted from an append of one episode and one of all, best of 3 each (the single writer's
    ceiling), and
    ``load_average_1min``.
    """
    ray = import_ray()
    if ray.is_initialized():
        raise RayError("perf generate starts its own local Ray cluster; call it from a process without ray.init")

    def plan(units: int) -> Plan:
        return panels.plan(panel, scale="smoke", seed=seed, split_sizes={"train": units})

    out: dict[str, Any] = {"panel": panel, "workers": workers}
    with tempfile.TemporaryDirectory(prefix="pbperf-") as tmp:
        tmp_path = Path(tmp)
        run_local(plan(2), tmp_path / "warm.zarr", progress=False, workers=1)  # numba caches loaded here
        t0 = time.perf_counter()
        run_local(plan(4), tmp_path / "probe.zarr", progress=False, workers=1)
        per_unit_s = (time.perf_counter() - t0) / 4
        units = max(4 * workers, math.ceil(seconds / per_unit_s))
        hashes, rates = {}, {}
        p = plan(units)
        for how in ("serial", "workers"):
            t0 = time.perf_counter()
            s = run_local(p, tmp_path / f"{how}.zarr", progress=False, workers=1 if how == "serial" else workers)
            rates[how] = s.n_records / (time.perf_counter() - t0)
            hashes[how] = s.content_hash
        out["scoops"] = s.n_records
        t0 = time.perf_counter()
        ray.init(address="local", num_cpus=workers, include_dashboard=False, logging_level=logging.WARNING)
        try:
            out["ray_start_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            run(plan(2 * workers), tmp_path / "ray-warm.zarr", RayOptions(units_per_task=1), progress=False)
            out["ray_warmup_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            s = run(p, tmp_path / "ray.zarr", RayOptions(), progress=False)
            rates["ray"] = s.n_records / (time.perf_counter() - t0)
            hashes["ray"] = s.content_hash
            noop = ray.remote(num_cpus=1)(_noop)
            ray.get([noop.remote() for _ in range(10)])
            t0 = time.perf_counter()
            ray.get([noop.remote() for _ in range(200)])
            out["ray_task_overhead_s"] = (time.perf_counter() - t0) / 200 * workers  # per slot
        finally:
            ray.shutdown()
        t0 = time.perf_counter()
        episodes = [ep for u in range(units) for ep in p.make_unit(u)]
        out["scoop_build_s"] = (time.perf_counter() - t0) / sum(len(ep) for ep in episodes)
        sizes, append_s = [], []
        for name, eps in (("one", episodes[:1]), ("all", episodes)):  # each into a new store, best of 3
            best = math.inf
            for k in range(3):
                with Store.create(tmp_path / f"commit-{name}-{k}.zarr", generator=p.generator, config=p.config,
                                  optional_fields=p.optional_fields, hidden_fields=p.hidden_fields) as st:
                    t0 = time.perf_counter()
                    st.append(eps)
                    best = min(best, time.perf_counter() - t0)
            append_s.append(best)
            sizes.append(sum(len(ep) for ep in eps))
        out["commit_per_record_s"] = (append_s[1] - append_s[0]) / (sizes[1] - sizes[0])
        out["commit_fixed_s"] = append_s[0] - sizes[0] * out["commit_per_record_s"]
    for how, rate in rates.items():
        out[f"{how}_scoops_per_s"] = rate
        if how != "serial":
            out[f"{how}_efficiency"] = rate / (workers * rates["serial"])
    out["same_content_hash"] = len(set(hashes.values())) == 1
    out["load_average_1min"] = os.getloadavg()[0]
    return out


def _noop() -> None:
    return None
