"""MiniSlope throughput against the machine's limits (wired to ``pbbench perf minislope``).

``measure()`` reports, from one run on this machine:
- relaxation kernel cell-updates/s on a bulk workload (a rough 120 x 120 field relaxed to
  convergence, full-grid start) and inside scoops (the relax stage of real scoops);
- the memcpy ceiling measured in the same run: the kernel streams, per cell update, the
  cell's height and support in and its height out, so the ceiling is the rate at which
  ``np.copyto`` copies those same two (N, N) float64 arrays, in cells/s; and the kernel's
  fraction of it;
- the plain-numpy reference relaxation on the same bulk workload;
- scoops/s: sequential episodes (each scoop mutates its world), candidate evaluation
  (``World.copy()`` + scoop from one pre-action state), and sequential over several
  processes at once (aggregate over the wall time of all of them);
- sweeps per scoop (median, p90) and the worst relative volume-budget error seen.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import platform
import time
from typing import Any

import numpy as np

from pbdata.generators.minislope import physics as P
from pbdata.generators.minislope.config import MiniSlopeConfig
from pbdata.generators.minislope.world import World, make_world


def _bulk_field(cfg: MiniSlopeConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(height, support) (N, N): a 0-2 m rough field over a support 0-0.7 m below it, everywhere unstable."""
    n = cfg.world.cell_count
    rng = np.random.default_rng(seed)
    h = rng.random((n, n)) * 2.0
    return h, h - rng.random((n, n)) * 0.7


def _relax_bulk(cfg: MiniSlopeConfig, repeats: int, seed: int) -> dict[str, float]:
    h0, s = _bulk_field(cfg, seed)
    rc, cell = cfg.relax, cfg.world.cell_size_m
    P.relax(h0.copy(), s, 35.0, cell, None, rc.flux_gain, rc.tol_m, 2, cfg.world.floor_m)  # compile / load
    updates, seconds, sweeps = 0, 0.0, 0
    for _ in range(repeats):
        h = h0.copy()
        t = time.perf_counter()
        st = P.relax(h, s, 35.0, cell, None, rc.flux_gain, rc.tol_m, rc.max_sweeps, cfg.world.floor_m)
        seconds += time.perf_counter() - t
        updates += st.cell_updates
        sweeps = st.sweeps
    return {"cell_updates": updates, "seconds": seconds, "sweeps": sweeps}


def _memcpy_ceiling(cfg: MiniSlopeConfig, repeats: int) -> float:
    """Cells/s at which np.copyto copies the height and support arrays (the kernel's streamed bytes)."""
    n = cfg.world.cell_count
    src_h, src_s = np.random.default_rng(0).random((2, n, n))
    dst_h, dst_s = np.empty((n, n)), np.empty((n, n))
    best = math.inf
    for _ in range(7):
        t = time.perf_counter()
        for _ in range(repeats):
            np.copyto(dst_h, src_h)
            np.copyto(dst_s, src_s)
        best = min(best, (time.perf_counter() - t) / repeats)
    return n * n / best


def _numpy_reference(cfg: MiniSlopeConfig, seed: int, max_sweeps: int) -> float:
    h, s = _bulk_field(cfg, seed)
    t = time.perf_counter()
    st, _ = P.relax_numpy_reference(h, s, 35.0, cfg.world.cell_size_m, None, cfg.relax.flux_gain, cfg.relax.tol_m,
                                    max_sweeps, cfg.world.floor_m)
    return st.cell_updates / (time.perf_counter() - t)


def _episodes(cfg: MiniSlopeConfig, seed: int, worlds: int, per_world: int) -> list[tuple[World, list[P.Action]]]:
    """Worlds with pre-drawn action lists (drawn on a scratch copy so they follow the evolving pile)."""
    out = []
    for k in range(worlds):
        rng = np.random.default_rng([seed, k])
        w = make_world(cfg, rng)
        scratch, actions = w.copy(), []
        for _ in range(per_world):
            a = P.sample_action(scratch, cfg, rng)
            P.scoop(scratch, a, cfg, rng)
            actions.append(a)
        out.append((w, actions))
    return out


def _run_sequential(cfg: MiniSlopeConfig, episodes, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    worlds = [w.copy() for w, _ in episodes]
    sweeps, worst = [], 0.0
    t = time.perf_counter()
    count = 0
    for w, (_, actions) in zip(worlds, episodes, strict=True):
        for a in actions:
            before = w.volume_m3()
            r = P.scoop(w, a, cfg, rng)
            worst = max(worst, abs(before - w.volume_m3() - r.ledger.bucket_m3 - r.ledger.left_world_m3) / before)
            sweeps.append(r.relax.sweeps)
            count += 1
    return {"scoops": count, "seconds": time.perf_counter() - t, "sweeps": sweeps, "worst_rel_error": worst}


def _run_sequential_timed(cfg: MiniSlopeConfig, episodes, seed: int) -> tuple[int, float]:
    """Sequential episodes, timing scoops only (the volume check of ``_run_sequential`` excluded)."""
    rng = np.random.default_rng(seed)
    worlds = [w.copy() for w, _ in episodes]
    t = time.perf_counter()
    count = 0
    for w, (_, actions) in zip(worlds, episodes, strict=True):
        for a in actions:
            P.scoop(w, a, cfg, rng)
            count += 1
    return count, time.perf_counter() - t


def _run_candidates(cfg: MiniSlopeConfig, episodes, seed: int) -> tuple[int, float]:
    """Copy + scoop from each world's pre-action state (the decision-panel pattern)."""
    rng = np.random.default_rng(seed)
    t = time.perf_counter()
    count = 0
    for w, actions in episodes:
        for a in actions:
            P.scoop(w.copy(), a, cfg, rng)
            count += 1
    return count, time.perf_counter() - t


def _relax_stage_rate(cfg: MiniSlopeConfig, episodes, seed: int) -> float:
    """Cell-updates/s of the relax stage inside real scoops (cut, fail, spill untimed)."""
    rng = np.random.default_rng(seed)
    updates, seconds = 0, 0.0
    for w0, actions in episodes:
        w = w0.copy()
        for a in actions:
            cut = P._cut(w, a, cfg)
            fail = P._fail(w, cut, cfg)
            spilled = P._spill(w, cut, fail)
            t = time.perf_counter()
            rel = P._relax(w, cut, fail, cfg)
            seconds += time.perf_counter() - t
            updates += rel.stats.cell_updates
            P._measure(w, cut, fail, spilled, rel, cfg, rng)
    return updates / seconds


def _worker(cfg_dict, seed, worlds, per_world, repeats, barrier, queue) -> None:
    cfg = MiniSlopeConfig.from_dict(cfg_dict)
    episodes = _episodes(cfg, seed, worlds, per_world)
    _run_sequential_timed(cfg, episodes[:1], seed)  # warm
    barrier.wait()
    t0 = time.perf_counter()
    count, _ = _run_sequential_timed(cfg, episodes, seed)
    t1 = time.perf_counter()
    barrier.wait()
    t2 = time.perf_counter()
    relax = _relax_bulk(cfg, repeats, seed)
    queue.put((count, t0, t1, relax["cell_updates"], t2, time.perf_counter()))


def _parallel(cfg: MiniSlopeConfig, processes: int, worlds: int, per_world: int, repeats: int,
              seed: int) -> dict[str, float]:
    """Aggregate scoops/s and bulk cell-updates/s of ``processes`` simultaneous workers (same wall clock)."""
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    barrier, queue = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(cfg.to_dict(), seed + 1000 * (i + 1), worlds, per_world, repeats,
                                                barrier, queue)) for i in range(processes)]
    for p in procs:
        p.start()
    results = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    scoop_wall = max(r[2] for r in results) - min(r[1] for r in results)
    relax_wall = max(r[5] for r in results) - min(r[4] for r in results)
    return {"scoops_per_s": sum(r[0] for r in results) / scoop_wall,
            "relax_cell_updates_per_s": sum(r[3] for r in results) / relax_wall}


def measure(
    cfg: MiniSlopeConfig | None = None,
    worlds: int = 8,
    scoops_per_world: int = 40,
    bulk_repeats: int = 10,
    processes: int = 2,
    seed: int = 0,
) -> dict[str, Any]:
    """Measure MiniSlope throughput on this machine; returns a flat dict (rates per second, see module doc).

    ``processes`` <= 1 skips the multi-process run. Takes ~10-30 s with the defaults."""
    cfg = MiniSlopeConfig() if cfg is None else cfg
    t_start = time.perf_counter()
    episodes = _episodes(cfg, seed, worlds, scoops_per_world)
    _run_sequential(cfg, episodes[:1], seed)  # warm caches and compiled code
    bulk = _relax_bulk(cfg, bulk_repeats, seed)
    bulk_rate = bulk["cell_updates"] / bulk["seconds"]
    ceiling = _memcpy_ceiling(cfg, 200)
    numpy_rate = _numpy_reference(cfg, seed, max_sweeps=20)
    seq = _run_sequential(cfg, episodes, seed + 1)
    seq_count, seq_s = _run_sequential_timed(cfg, episodes, seed + 1)
    cand_count, cand_s = _run_candidates(cfg, episodes, seed + 2)
    stage_rate = _relax_stage_rate(cfg, episodes, seed + 3)
    sweeps = np.asarray(seq["sweeps"])
    out: dict[str, Any] = {
        "relax_cell_updates_per_s": bulk_rate,
        "relax_bulk_sweeps": bulk["sweeps"],
        "relax_in_scoop_cell_updates_per_s": stage_rate,
        "memcpy_ceiling_cell_updates_per_s": ceiling,
        "relax_fraction_of_memcpy_ceiling": bulk_rate / ceiling,
        "numpy_reference_cell_updates_per_s": numpy_rate,
        "numba_speedup_over_numpy": bulk_rate / numpy_rate,
        "scoops_per_s": seq_count / seq_s,
        "scoops_per_s_with_copy": cand_count / cand_s,
        "scoops_timed": seq_count,
        "sweeps_per_scoop_median": float(np.median(sweeps)),
        "sweeps_per_scoop_p90": float(np.percentile(sweeps, 90)),
        "volume_budget_worst_rel_error": seq["worst_rel_error"],
        "relax_tol_m": cfg.relax.tol_m,
        "relax_flux_gain": cfg.relax.flux_gain,
        "processes": processes,
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
    }
    if processes > 1:
        par = _parallel(cfg, processes, worlds, scoops_per_world, bulk_repeats, seed)
        out["scoops_per_s_parallel"] = par["scoops_per_s"]
        out["relax_cell_updates_per_s_parallel"] = par["relax_cell_updates_per_s"]
    out["measure_wall_s"] = time.perf_counter() - t_start
    return out


if __name__ == "__main__":
    for key, value in measure().items():
        print(f"{key:40s} {value:.4g}" if isinstance(value, float) else f"{key:40s} {value}")
