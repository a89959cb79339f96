"""Profile one lockstep MPM step on the device: scene-steps/s against the batch size, and where a step's time goes.

For each scene count N (``--scenes 8 16 32``) it builds one paper-scale batch of N scenes (the
collection's segments from 0 on, wrapping around), loads the kernels, runs ``--warm`` rounds of
every scene's settle (piles in motion, as in the first seconds of a segment), then times
``--rounds`` lockstep rounds twice:

- plainly, the device synchronised before and after: the wall time of one round, hence
  scene-steps/s = N / round time (what a collection window gets, scoop control aside);
- under ``warp.timing_begin`` (every CUDA kernel, copy and memset with its device time): the
  share of the round the GPU is busy, and the kernels that take most of it. A busy share far
  below 1 means the step is bound by the host (launches, allocations, synchronising copies),
  not by the GPU, and more scenes per step cost little.

One JSON line per N goes to stdout (and ``--out``). It lives beside the GPU scripts, not in
``pbdata/generators/mpm``: the segment checkpoints resume only under an unchanged digest of
that package's sources. Usage (on the GPU, warp and newton importable):

    python scripts/mpm_profile.py --scenes 8 16 32 --rounds 40 --out profile.jsonl
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from collections import defaultdict


def _limited(proc, rounds: int):
    """At most ``rounds`` steps of a lockstep generator (``MpmBatch.drive``)."""
    for _ in range(rounds):
        try:
            next(proc)
        except StopIteration:
            return
        yield


def profile(n: int, rounds: int, warm: int, top: int, scale: str = "paper") -> dict:
    import warp as wp

    from pbdata.generators.mpm.collect import build_batch
    from pbdata.generators.mpm.config import config_for_scale

    cfg = config_for_scale(scale, 0)
    units = [k % len(cfg.segments) for k in range(n)]
    t0 = time.perf_counter()
    batch = build_batch(cfg, units)
    build_s = time.perf_counter() - t0
    procs = {k: s.settle_proc() for k, s in enumerate(batch.scenes)}
    t0 = time.perf_counter()
    batch.drive({k: _limited(p, 1) for k, p in procs.items()})  # first step: kernel compile or cache load
    wp.synchronize_device(batch.device)
    first_s = time.perf_counter() - t0
    batch.drive({k: _limited(p, warm) for k, p in procs.items()})
    wp.synchronize_device(batch.device)

    t0 = time.perf_counter()
    batch.drive({k: _limited(p, rounds) for k, p in procs.items()})
    wp.synchronize_device(batch.device)
    round_s = (time.perf_counter() - t0) / rounds

    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    t0 = time.perf_counter()
    batch.drive({k: _limited(p, rounds) for k, p in procs.items()})
    results = wp.timing_end()
    timed_round_s = (time.perf_counter() - t0) / rounds
    by_name: dict[str, list[float]] = defaultdict(lambda: [0, 0.0])
    by_kind: dict[str, float] = defaultdict(float)
    kinds = {wp.TIMING_KERNEL: "kernel", wp.TIMING_KERNEL_BUILTIN: "builtin", wp.TIMING_MEMCPY: "memcpy",
             wp.TIMING_MEMSET: "memset", wp.TIMING_GRAPH: "graph"}
    for r in results:
        by_name[r.name][0] += 1
        by_name[r.name][1] += r.elapsed
        by_kind[kinds.get(r.filter, str(r.filter))] += r.elapsed
    busy_ms = sum(by_kind.values()) / rounds
    heavy = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    free = getattr(batch.device, "free_memory", None)
    total = getattr(batch.device, "total_memory", None)
    out = {
        "scenes": n, "gpu": batch.device.name if batch.device.is_cuda else "", "particles": batch.n,
        "simulated_particles": sum(s.simulated_count for s in batch.scenes),
        "build_s": round(build_s, 2), "first_step_s": round(first_s, 2),
        "round_ms": round(1e3 * round_s, 2), "scene_steps_per_s": round(n / round_s, 1),
        "timed_round_ms": round(1e3 * timed_round_s, 2),
        "launches_per_round": round(len(results) / rounds, 1),
        "gpu_busy_ms_per_round": round(busy_ms, 2), "gpu_busy_frac": round(busy_ms / (1e3 * timed_round_s), 3),
        "ms_per_round_by_kind": {k: round(v / rounds, 3) for k, v in sorted(by_kind.items())},
        "top": [{"name": k, "per_round": round(c / rounds, 1), "ms_per_round": round(t / rounds, 3)}
                for k, (c, t) in heavy],
        "device_memory_used_gib": None if free is None or total is None else round((total - free) / 2**30, 2),
    }
    del procs, batch
    gc.collect()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--rounds", type=int, default=40, help="timed lockstep rounds, each way (default 40)")
    ap.add_argument("--warm", type=int, default=20, help="settle rounds before timing (default 20)")
    ap.add_argument("--top", type=int, default=12, help="kernels listed per N (default 12)")
    ap.add_argument("--scale", default="paper", help="collection scale (default paper; smoke for a CPU dry run)")
    ap.add_argument("--out", help="append each JSON line to this file too")
    args = ap.parse_args(argv)
    if min(args.scenes) < 1 or args.rounds < 1 or args.warm < 0:
        ap.error("--scenes and --rounds must be >= 1 and --warm >= 0")
    for n in args.scenes:
        try:
            row = profile(n, args.rounds, args.warm, args.top, args.scale)
        except Exception as e:  # noqa: BLE001 - report a size that does not fit and go on to the next
            row = {"scenes": n, "error": f"{type(e).__name__}: {e}"}
        line = json.dumps(row)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
