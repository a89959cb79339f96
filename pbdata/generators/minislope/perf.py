"""MiniSlope throughput against the machine's limits (``pbbench perf minislope``).

``measure()`` reports, from one run on this machine (each measurement runs for about
``seconds`` of wall time):
- relaxation kernel cell-updates/s on a bulk workload (a rough 120 x 120 field relaxed to
  convergence from a full-grid start) and inside scoops (the relax stage of real scoops,
  whose boxes are small);
- the memcpy ceiling measured in the same run: the kernel streams, per cell update, the
  cell's height and support quanta in and its height quanta out (int32, fixed point), so the
  ceiling is the rate at which ``np.copyto`` copies those same two (N, N) int32 arrays, in
  cells/s; and the kernel's fraction of it (the world's float64 arrays copy at
  ``memcpy_f64_cell_updates_per_s``). The kernel, its batched form and the copy run in
  interleaved rounds, and each fraction is the median of the per-round ratios, so that kernel
  and ceiling are compared on the same state of a machine whose speed drifts;
- the same kernel batched: ``relax_batch`` over ``batch`` independent bulk fields (B, N, N),
  the worlds spread over numba's threads (both cores), aggregate cell-updates/s;
- the plain-numpy reference relaxation on the same bulk workload;
- scoops/s: sequential episodes (each scoop mutates its world), candidate evaluation
  (``World.copy()`` + scoop from one pre-action state), and sequential episodes in several
  processes at once (aggregate over their common wall time), plus the bulk relaxation
  aggregate over the same processes;
- sweeps per scoop (median, p90) and the worst relative volume-budget error seen;
- with ``device``: the torch batched path (``relax_torch.relax_batch_torch``) on that device,
  ``torch_batch`` bulk fields per call, aggregate cell-updates/s, and whether its heights and
  stats equal the compiled kernel's (``relax_batch`` on the CPU) bit for bit.

Definitions: a cell update is one cell of the relaxation box in one sweep (its edges to the
right and below evaluated once); rates are per wall-clock second. Single-process rates are
the best of several timed repeats, since other load on the machine only slows a run down;
``relax_cell_updates_per_s_median`` and ``load_average_1min`` show how steady the machine was.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import platform
import time
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

from pbdata.generators.minislope import physics as P
from pbdata.generators.minislope.config import MiniSlopeConfig
from pbdata.generators.minislope.relax import RelaxStats, relax, relax_batch, relax_numpy_reference
from pbdata.generators.minislope.world import World, make_world

Episodes = list[tuple[World, list[P.Action]]]


def _bulk_field(cfg: MiniSlopeConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(height, support) (N, N): a 0-2 m rough field over a support 0-0.7 m below it, everywhere unstable."""
    n = cfg.world.cell_count
    rng = np.random.default_rng(seed)
    h = rng.random((n, n)) * 2.0
    return h, h - rng.random((n, n)) * 0.7


def _rounds(budget_s: float, fns: dict[str, Callable[[], tuple[int, float]]], min_rounds: int = 3) -> dict[str, np.ndarray]:
    """Run every ``fn`` once per round, round after round, until ``budget_s`` has passed: per-round rates (R,).

    Interleaving pairs the measurements in time, so a ratio taken within a round compares them on the
    same state of the machine (a shared VM's speed drifts by about 2x within minutes)."""
    rates: dict[str, list[float]] = {k: [] for k in fns}
    start = time.perf_counter()
    while len(rates[next(iter(fns))]) < min_rounds or time.perf_counter() - start < budget_s:
        for k, fn in fns.items():
            count, seconds = fn()
            rates[k].append(count / seconds)
    return {k: np.asarray(v) for k, v in rates.items()}


def _repeat(budget_s: float, fn: Callable[[], tuple[int, float]], min_runs: int = 1) -> np.ndarray:
    """Run ``fn`` (returning (count, seconds)) until ``budget_s`` has passed; per-run rates (``_rounds`` of one)."""
    return _rounds(budget_s, {"fn": fn}, min_runs)["fn"]


def _relax_bulk_once(cfg: MiniSlopeConfig, h0: np.ndarray, s: np.ndarray) -> tuple[int, float]:
    rc = cfg.relax
    h = h0.copy()
    t = time.perf_counter()
    st = relax(h, s, 35.0, cfg.world.cell_size_m, None, rc.flux_gain, rc.tol_m, rc.max_sweeps, cfg.world.floor_m)
    return st.cell_updates, time.perf_counter() - t


def _relax_batch_once(cfg: MiniSlopeConfig, h0: np.ndarray, s: np.ndarray) -> tuple[int, float]:
    """``relax_batch`` on (B, N, N) copies of bulk fields (numba threads over the batch): (cell updates, seconds)."""
    rc = cfg.relax
    h = h0.copy()
    t = time.perf_counter()
    st = relax_batch(h, s, 35.0, cfg.world.cell_size_m, None, rc.flux_gain, rc.tol_m, rc.max_sweeps,
                       cfg.world.floor_m)
    return sum(x.cell_updates for x in st), time.perf_counter() - t


def _memcpy_once(dst: tuple[np.ndarray, np.ndarray], src: tuple[np.ndarray, np.ndarray]) -> tuple[int, float]:
    """Copy the height and support arrays 100 times: (cells copied, seconds)."""
    t = time.perf_counter()
    for _ in range(100):
        np.copyto(dst[0], src[0])
        np.copyto(dst[1], src[1])
    return 100 * src[0].size, time.perf_counter() - t


def _episodes(cfg: MiniSlopeConfig, seed: int, worlds: int, per_world: int) -> Episodes:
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


def _check_episodes(cfg: MiniSlopeConfig, episodes: Episodes, seed: int) -> tuple[list[int], float]:
    """One untimed pass: sweeps per scoop and the worst relative volume-budget error."""
    rng = np.random.default_rng(seed)
    sweeps, worst = [], 0.0
    for w0, actions in episodes:
        w = w0.copy()
        for a in actions:
            before = w.volume_m3()
            r = P.scoop(w, a, cfg, rng)
            worst = max(worst, abs(before - w.volume_m3() - r.ledger.bucket_m3 - r.ledger.left_world_m3) / before)
            sweeps.append(r.relax.sweeps)
    return sweeps, worst


def _sequential_once(cfg: MiniSlopeConfig, episodes: Episodes, seed: int) -> tuple[int, float]:
    """Every episode's scoops in order on a copy of its world; times the scoops only."""
    rng = np.random.default_rng(seed)
    worlds = [w.copy() for w, _ in episodes]
    count, t = 0, time.perf_counter()
    for w, (_, actions) in zip(worlds, episodes, strict=True):
        for a in actions:
            P.scoop(w, a, cfg, rng)
            count += 1
    return count, time.perf_counter() - t


def _candidates_once(cfg: MiniSlopeConfig, episodes: Episodes, seed: int) -> tuple[int, float]:
    """Copy + scoop from each world's pre-action state (the decision-panel pattern)."""
    rng = np.random.default_rng(seed)
    count, t = 0, time.perf_counter()
    for w, actions in episodes:
        for a in actions:
            P.scoop(w.copy(), a, cfg, rng)
            count += 1
    return count, time.perf_counter() - t


def _relax_stage_once(cfg: MiniSlopeConfig, episodes: Episodes, seed: int) -> tuple[int, float]:
    """Cell updates and seconds of the relax stage inside real scoops (the other stages untimed)."""
    rng = np.random.default_rng(seed)
    updates, seconds = 0, 0.0
    for w0, actions in episodes:
        w = w0.copy()
        for a in actions:
            cut = P._cut(w, a, cfg)
            pocket = P._pocket(w, cut, cfg)
            fail = P._fail(w, cut, cfg)
            spilled = P._spill(w, cut, pocket, fail)
            t = time.perf_counter()
            rel = P._relax(w, cut, pocket, fail, cfg)
            seconds += time.perf_counter() - t
            updates += rel.stats.cell_updates
            P._measure(w, cut, pocket, fail, spilled, rel, cfg, rng)
    return updates, seconds


def _worker(cfg_dict: dict, seed: int, worlds: int, per_world: int, seconds: float, barrier, queue) -> None:
    """One process of the parallel run: scoops for ``seconds``, then bulk relaxation for ``seconds``."""
    cfg = MiniSlopeConfig.from_dict(cfg_dict)
    episodes = _episodes(cfg, seed, worlds, per_world)
    h0, s = _bulk_field(cfg, seed)
    _sequential_once(cfg, episodes[:1], seed)  # warm
    _relax_bulk_once(cfg, h0, s)
    out = []
    for job in (lambda: _sequential_once(cfg, episodes, seed), lambda: _relax_bulk_once(cfg, h0, s)):
        barrier.wait()
        count, t0 = 0, time.perf_counter()
        while count == 0 or time.perf_counter() - t0 < seconds:
            count += job()[0]
        out += [count, t0, time.perf_counter()]
    queue.put(out)


def _parallel(cfg: MiniSlopeConfig, processes: int, worlds: int, per_world: int, seconds: float,
              seed: int) -> dict[str, float]:
    """Aggregate scoops/s and bulk cell-updates/s of ``processes`` simultaneous workers (common wall time)."""
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    barrier, queue = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(cfg.to_dict(), seed + 1000 * (i + 1), worlds, per_world, seconds,
                                                barrier, queue)) for i in range(processes)]
    for p in procs:
        p.start()
    res = [queue.get() for _ in procs]
    for p in procs:
        p.join()

    def rate(k: int) -> float:  # k = 0: scoops, k = 3: relaxation
        return sum(r[k] for r in res) / (max(r[k + 2] for r in res) - min(r[k + 1] for r in res))

    return {"scoops_per_s": rate(0), "relax_cell_updates_per_s": rate(3)}


def measure_torch(cfg: MiniSlopeConfig, device: str, batch: int, seconds: float, seed: int = 0) -> dict[str, Any]:
    """The torch batched relaxation on ``device``: (B, N, N) bulk fields per call; rate and bit-equality."""
    import torch

    from pbdata.generators.minislope.relax_torch import relax_batch_torch

    rc, cell = cfg.relax, cfg.world.cell_size_m
    fields = [_bulk_field(cfg, seed + 100 + b) for b in range(batch)]
    h0, s = np.stack([f[0] for f in fields]), np.stack([f[1] for f in fields])
    s_t = torch.tensor(s, device=device)
    dev = torch.device(device)

    def once() -> tuple[int, float, torch.Tensor, list[RelaxStats]]:
        h = torch.tensor(h0, device=device)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t = time.perf_counter()
        st = relax_batch_torch(h, s_t, 35.0, cell, None, rc.flux_gain, rc.tol_m, rc.max_sweeps, cfg.world.floor_m)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return sum(x.cell_updates for x in st), time.perf_counter() - t, h, st

    _, _, h_t, st_t = once()  # warm; checked against the compiled kernel below
    h_ref = h0.copy()
    st_ref = relax_batch(h_ref, s, 35.0, cell, None, rc.flux_gain, rc.tol_m, rc.max_sweeps, cfg.world.floor_m)
    equal = bool(np.array_equal(h_t.cpu().numpy(), h_ref)) and st_t == st_ref
    rates = _repeat(seconds, lambda: once()[:2])
    return {
        "relax_torch_device": str(dev) + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else ""),
        "relax_torch_batch": batch,
        "relax_torch_cell_updates_per_s": max(rates),
        "relax_torch_equals_compiled_kernel": equal,
    }


def measure(
    cfg: MiniSlopeConfig | None = None,
    seconds: float = 3.0,
    processes: int = 2,
    worlds: int = 8,
    scoops_per_world: int = 40,
    seed: int = 0,
    batch: int = 32,
    device: str | None = None,
    torch_batch: int | None = None,
) -> dict[str, Any]:
    """Measure MiniSlope throughput on this machine; a flat dict of rates per second (module docstring).

    Each measurement runs for about ``seconds``; ``processes`` <= 1 skips the multi-process run.
    The episode pool (``worlds`` x ``scoops_per_world`` pre-drawn actions) is built untimed.
    ``device`` (e.g. "cuda") adds the torch batched path, ``torch_batch`` fields per call
    (default 2048 on a GPU, 8 otherwise)."""
    cfg = MiniSlopeConfig() if cfg is None else cfg
    t_start = time.perf_counter()
    episodes = _episodes(cfg, seed, worlds, scoops_per_world)
    sweeps, worst = _check_episodes(cfg, episodes, seed)  # also warms caches and compiled code
    h0, s = _bulk_field(cfg, seed)
    st_bulk = relax(h0.copy(), s, 35.0, cfg.world.cell_size_m, None, cfg.relax.flux_gain, cfg.relax.tol_m,
                      cfg.relax.max_sweeps, cfg.world.floor_m)
    fields = [_bulk_field(cfg, seed + 1 + b) for b in range(batch)]
    hb, sb = np.stack([f[0] for f in fields]), np.stack([f[1] for f in fields])
    _relax_batch_once(cfg, hb[:1], sb[:1])  # compile / warm the threads
    n = cfg.world.cell_count
    src64 = tuple(np.random.default_rng(0).random((2, n, n)))
    src32 = tuple((a * 2**20).astype(np.int32) for a in src64)  # the kernel's fixed-point quanta
    dst32, dst64 = (tuple(np.empty_like(a) for a in src) for src in (src32, src64))
    # the kernel, its batched form and the copy ceiling interleaved (``_rounds``): best rates, and the
    # fractions of the ceiling as medians of per-round ratios
    r = _rounds(2 * seconds, {"bulk": lambda: _relax_bulk_once(cfg, h0, s),
                              "batched": lambda: _relax_batch_once(cfg, hb, sb),
                              "memcpy": lambda: _memcpy_once(dst32, src32)})
    bulk, batched = r["bulk"], r["batched"]
    ceiling = float(r["memcpy"].max())
    ceiling64 = max(_repeat(min(seconds, 1.0), lambda: _memcpy_once(dst64, src64), min_runs=5))
    h = h0.copy()
    t = time.perf_counter()
    st, _ = relax_numpy_reference(h, s, 35.0, cfg.world.cell_size_m, None, cfg.relax.flux_gain, cfg.relax.tol_m,
                                    20, cfg.world.floor_m)
    numpy_rate = st.cell_updates / (time.perf_counter() - t)
    seq = _repeat(seconds, lambda: _sequential_once(cfg, episodes, seed + 1))
    cand = _repeat(seconds, lambda: _candidates_once(cfg, episodes, seed + 2))
    stage = _repeat(seconds, lambda: _relax_stage_once(cfg, episodes, seed + 3))
    best = float(bulk.max())
    out: dict[str, Any] = {
        "relax_cell_updates_per_s": best,
        "relax_cell_updates_per_s_median": float(np.median(bulk)),
        "relax_in_scoop_cell_updates_per_s": max(stage),
        "relax_batched_cell_updates_per_s": float(batched.max()),
        "relax_batch_size": batch,
        "relax_batch_threads": numba.get_num_threads(),
        "relax_batched_fraction_of_memcpy_ceiling": float(np.median(batched / r["memcpy"])),
        "relax_bulk_sweeps": st_bulk.sweeps,
        "memcpy_ceiling_cell_updates_per_s": ceiling,
        "memcpy_f64_cell_updates_per_s": ceiling64,
        "relax_fraction_of_memcpy_ceiling": float(np.median(bulk / r["memcpy"])),
        "relax_rounds": len(bulk),
        "numpy_reference_cell_updates_per_s": numpy_rate,
        "numba_speedup_over_numpy": best / numpy_rate,
        "scoops_per_s": max(seq),
        "scoops_per_s_with_copy": max(cand),
        "sweeps_per_scoop_median": float(np.median(sweeps)),
        "sweeps_per_scoop_p90": float(np.percentile(sweeps, 90)),
        "volume_budget_worst_rel_error": worst,
        "relax_tol_m": cfg.relax.tol_m,
        "relax_flux_gain": cfg.relax.flux_gain,
        "processes": processes,
        "cpu_count": os.cpu_count() or 1,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan,
        "machine": platform.processor() or platform.machine(),
    }
    if processes > 1:
        par = _parallel(cfg, processes, worlds, scoops_per_world, seconds, seed)
        out["scoops_per_s_parallel"] = par["scoops_per_s"]
        out["relax_cell_updates_per_s_parallel"] = par["relax_cell_updates_per_s"]
    if device is not None:
        tb = torch_batch or (2048 if device.startswith("cuda") else 8)
        out.update(measure_torch(cfg, device, tb, seconds, seed))
    out["measure_wall_s"] = time.perf_counter() - t_start
    return out


if __name__ == "__main__":
    for key, value in measure().items():
        print(f"{key:40s} {value:.4g}" if isinstance(value, float) else f"{key:40s} {value}")
