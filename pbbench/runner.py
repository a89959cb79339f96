"""`pbbench run NAME`: run a recipe of ``pbbench.tables``, cache its work, write its leaderboard.

The runner wires parts together: it builds the ``RunContext`` (data, seeds, device), fills the
checkpoint and result caches (in ``--jobs`` processes when asked), and writes each table's rows with
provenance. What a table computes lives in its recipe.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from pbbench import claims, figures
from pbbench import leaderboard as lb
from pbbench.context import RunContext
from pbbench.errors import RunError
from pbbench.scales import run_scale
from pbbench.tables import FIGURES, MINISLOPE_NAMES, SIGNAL_PANELS, TABLES
from pbbench.train.ddp import is_writer
from pbdata.generators.minislope import signal as sig


def figure(name: str, ctx: RunContext, command: str) -> list[Path]:
    """Data figures: the ambiguity pair (Fig. 1) and a terrain transition (Fig. 5b style)."""
    out = ctx.output_dir() / "figures"
    store = ctx.store("ambiguity" if name == "fig-ambiguity" else "sequential")
    if not is_writer():  # another DDP rank: it opened the store with rank 0; rank 0 draws
        return []
    if name == "fig-ambiguity":
        return figures.ambiguity(store, out / "fig1_ambiguity", command)
    return figures.terrain_transition(store, out / "fig5b_terrain_transition", command)


def signal(ctx: RunContext, command: str, commit: str) -> Path | None:
    """The signal report of every matched panel at this scale (``pbdata.generators.minislope.signal``):
    ``signal.md`` and ``signal.json`` with provenance, beside the leaderboards (None on a DDP rank
    other than 0, which only opens the stores with rank 0)."""
    stores = {p: ctx.store(p) for p in SIGNAL_PANELS}  # on every rank: opening a store is a DDP collective
    if not is_writer():
        return None
    out = ctx.output_dir()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    reports = {p: sig.signal_report(s) for p, s in stores.items()}
    prov = lb.provenance(command, {p: s.content_hash for p, s in stores.items()}, {"scale": ctx.scale}, (),
                         "cpu", time.time() - t0, ctx.scale, title="Signal in the MiniSlope matched panels", commit=commit)
    parts = ["# Signal in the MiniSlope matched panels", "", sig.__doc__.split("\n\n", 1)[1].strip(), ""]
    parts += [sig.format_report(r, f"{p} (data seed {ctx.data_seed})", gated=p != "revisit") for p, r in reports.items()]
    parts += ["## Provenance", "", "```json", json.dumps(prov, indent=2), "```", ""]
    md = out / "signal.md"
    tmp = md.with_suffix(".md.tmp")
    tmp.write_text("\n".join(parts))
    (out / "signal.json").write_text(json.dumps({"reports": reports,
                                                 "gates": {p: sig.gates(r) for p, r in reports.items() if p != "revisit"},
                                                 "provenance": prov}, indent=1, default=float))
    tmp.replace(md)
    return md


# Independent work of `run --jobs`: each group trains its own checkpoints (no two groups share a
# checkpoint key), in dependency order within the group; the panels each group reads.
JOB_GROUPS = {  # longest first, so the last task is a short one
    "revisit": (("table3", "fig-persistence"), ("revisit", "sequential")),
    "tiles": (("table1", "table2", "fig-rollout", "fig-decision"), ("tiles", "rollout", "decision")),
    "ablation": (("table6",), ("ablation",)),
}


def _names(name: str) -> tuple[str, ...]:
    """What ``run(name)`` runs: `all` is the MiniSlope set (the MPM tables need the GPU collection and
    table5 scan data: they run by name)."""
    return ("signal",) + MINISLOPE_NAMES + FIGURES + ("claims",) if name == "all" else (name,)


def _groups(names: Sequence[str]) -> list[str]:
    """The ``JOB_GROUPS`` that train something ``names`` read."""
    return [g for g, (members, _) in JOB_GROUPS.items() if set(members) & set(names)]


# The largest resident set of `run all --scale paper --jobs 2` on the 2-core CI CPU was 2.5 GB.
WORKER_MEMORY_BYTES = 3 * 2**30


def _usable_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows): the cores alone decide
        return None


def default_jobs(name: str, scale: str, seeds: int | None = None, device: str = "cpu", ddp: bool = False) -> int:
    """``--jobs`` when the command line gives none: one process at smoke scale (seconds of work per
    task, less than spawning a torch process costs), on a GPU, under torchrun and for tables without
    (group, seed) tasks; otherwise one per usable core, at most one per task and per
    ``WORKER_MEMORY_BYTES`` of memory. Workers train with one thread each, so a one-process paper
    run leaves all cores but one idle (`all`: 3.2 h of one core on the CI CPU); the numbers do not
    depend on the count (tested)."""
    if scale == "smoke" or device != "cpu" or ddp:
        return 1
    tasks = len(_groups(_names(name))) * (seeds if seeds is not None else run_scale(scale).seeds)
    memory = _memory_bytes()
    by_memory = max(1, memory // WORKER_MEMORY_BYTES) if memory else tasks
    return max(1, min(_usable_cores(), tasks, by_memory))


def _job(task: tuple) -> tuple[str, int, float]:
    """Worker of ``run --jobs``: compute (and cache) one group's tables for one seed."""
    group, seed, spec = task
    t0 = time.time()
    ctx = RunContext(**(spec | {"seeds": (seed,), "progress": False}))
    for n in JOB_GROUPS[group][0] if ctx.models is None else ("table1",):  # `--models` is table1's only
        TABLES[n](ctx)
    return group, seed, time.time() - t0


def _parallel(names: Sequence[str], ctx: RunContext, jobs: int) -> dict:
    """Fill the result and checkpoint caches of ``names`` with ``jobs`` processes, one task per
    (group, seed); datasets are generated (or the user's opened and checked) first, here, since a
    store has one writer."""
    groups = _groups(names)
    for g in groups:
        for panel in JOB_GROUPS[g][1]:
            ctx.store(panel)
    spec = ctx.spec()
    tasks = [(g, s, spec) for g in groups for s in ctx.seeds]  # group-major: longest first
    if not tasks:  # e.g. the MPM tables: one process
        return {}
    # spawn: a forked torch process may deadlock in its thread pools
    with multiprocessing.get_context("spawn").Pool(min(jobs, len(tasks))) as pool:
        done = pool.map(_job, tasks, chunksize=1)
    return {f"{g}/seed{s}": round(t, 1) for g, s, t in done}


def run(name: str, scale: str = "smoke", seeds: int | None = None, device: str = "cpu", progress: bool = True,
        command: str | None = None, root: Path | None = None, jobs: int = 1, data_dir: Path | None = None,
        stores: Mapping[str, Path] | None = None, data_seed: int = 0,
        models: Sequence[str] | None = None, ddp: bool = False) -> list[Path]:
    """Run one table (or ``all``) and write its leaderboard; return the written paths.

    data_dir / stores: the user's stores (``RunContext.data_dir`` / ``store_paths``); with them, or a
    data seed other than 0, the tables are not the reference panels' and go under ``runs/``, never
    to ``leaderboards/``. models: table1's models (``RunContext.models``; built-in or plug-in names).

    jobs > 1 trains and evaluates the (group, seed) tasks of ``JOB_GROUPS`` in that many
    processes first; the tables are then assembled from the caches, and their provenance
    gives the workers' wall times and the whole invocation's.

    ddp: this process is one rank of a torchrun launch (``RunContext.ddp``): the models train with
    DistributedDataParallel; every rank runs every recipe, rank 0 alone writes (and returns paths).
    """
    if ddp and jobs > 1:
        raise RunError("--ddp and --jobs both start processes; pass one (torchrun --nproc-per-node N sets DDP's)")
    names = _names(name)
    if models is not None and name != "table1":
        raise RunError(f"--models applies to table1 only (the other tables score fixed models); drop it for {name}")
    n_seeds = seeds if seeds is not None else run_scale(scale).seeds
    kw = {"root": root} if root is not None else {}
    ctx = RunContext(scale=scale, seeds=tuple(range(n_seeds)), device=device, progress=progress, data_dir=data_dir,
                     store_paths=dict(stores or {}), data_seed=data_seed, models=models, ddp=ddp, **kw)
    commit = lb.git_commit()  # the code that does the work, not whatever HEAD is when it ends
    t_start = time.time()
    workers = _parallel(names, ctx, jobs) if jobs > 1 else None
    paths = []
    writer = is_writer()  # every process but DDP ranks other than 0
    for n in names:
        if n == "signal":
            if (path := signal(ctx, command or f"pbbench run signal --scale {scale}", commit)) is not None:
                paths.append(path)
            continue
        if n == "claims":  # from the leaderboards just written (or committed) at this scale
            if writer:
                paths.append(claims.write(ctx.output_dir(), command or f"pbbench run claims --scale {scale}"))
            continue
        if n in FIGURES:
            paths += figure(n, ctx, command or f"pbbench run {n} --scale {scale}")
            continue
        t0 = time.time()
        rows, meta = TABLES[n](ctx)
        if not writer:  # it trained and evaluated with rank 0; rank 0 writes the table
            continue
        prov = lb.provenance(command or f"pbbench run {n} --scale {scale} --seeds {n_seeds} --device {device}",
                             meta["datasets"], meta.get("config", {"train": ctx.train_config(0).to_dict(), "scale": scale}),
                             ctx.seeds, device, time.time() - t0, scale, title=meta["title"], commit=commit)
        prov["invocation_wall_time_s"] = round(time.time() - t_start, 2)
        for extra in ("mpm_collection", "real_data", "plugins"):
            if extra in meta:
                prov[extra] = meta[extra]
        if workers is not None:
            prov["jobs"] = jobs
            prov["worker_wall_time_s"] = {k: v for k, v in workers.items() if n in JOB_GROUPS[k.split("/")[0]][0]}
        prov["data"] = ctx.data_provenance()
        out_dir = ctx.output_dir()
        if meta.get("mpm_collection", {}).get("partial") and root is None:
            out_dir = lb.RUNS / scale  # a partial MPM collection is never a leaderboard
        paths.append(lb.write(n, rows, prov, scale, out_dir))
        if "figure" in meta:  # figures drawn from the leaderboard rows just written
            stem, draw = meta["figure"]
            fig_dir = out_dir / "figures"
            paths += getattr(figures, draw)(rows, fig_dir / stem, prov["command"])
    return paths
