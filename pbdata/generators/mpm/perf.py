"""Speed of the MPM generator: bare Newton solver steps vs. the whole scoop loop, in one run.

``measure`` builds one batch of ``scenes`` scenes (the scale's segments from ``segment`` on,
wrapping around), settles them, runs ``scoops`` scoops per scene through the generator path
in lockstep (controller, per-step force and sweep kernels, payload checks, unloading,
relaxation, scans and outcomes) and times the Newton calls inside that same loop
(``solver.step`` + ``project_outside``; the device is synchronised around them so GPU times
are real). Overhead = 1 - solver time / generator time (target <= 10 %).
"""

from __future__ import annotations

import math
import time

import numpy as np

from pbdata.generators.mpm.collect import build_batch, require_newton
from pbdata.generators.mpm.config import config_for_scale
from pbdata.generators.mpm.controller import draw_scoop
from pbdata.generators.mpm.materials import GROUPS
from pbdata.schema import CropGrid


def measure(scale: str = "smoke", seed: int = 0, scoops: int = 1, segment: int = 0, config=None,
            cache_dir: str | None = None, scenes: int = 1) -> dict:
    """Return particle-steps/s of the bare solver and of the generator, the overhead, and scene-steps/s.

    Particle-steps count the particles the solver handles each step (dynamic plus the
    kinematic shell, over all scenes). A scene-step is one step of one scene's scoop;
    ``scene_steps_per_s`` is what batching raises. ``compile_s`` is the first solver step
    (kernel compilation or cache load), excluded from the rates. ``collection_estimate_min``
    extrapolates the scale's whole collection at this throughput (its scoops, plus one settle
    per batch of ``scenes``).
    """
    require_newton()
    if scenes < 1 or scoops < 1:
        raise ValueError(f"scenes and scoops must be >= 1, got scenes={scenes}, scoops={scoops}")
    cfg = config or config_for_scale(scale, seed)
    units = [(segment + k) % len(cfg.segments) for k in range(scenes)]
    t0 = time.perf_counter()
    batch = build_batch(cfg, units, cache_dir=cache_dir)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for s in batch.scenes:
        s._alloc_history(1)
    batch.step()  # first step: compiles or loads the kernels
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    settled = batch.drive({k: s.settle_proc() for k, s in enumerate(batch.scenes)})
    settle_s = time.perf_counter() - t0
    batch.steps, batch.solver_s, batch.particle_steps = 0, 0.0, 0
    batch.timing_sync = True
    per_scoop: list[dict] = []
    t0 = time.perf_counter()
    batch.drive({k: _scoops(cfg, u, batch.scenes[k], scoops, per_scoop) for k, u in enumerate(units)})
    wall_s = time.perf_counter() - t0
    import warp as wp

    steps, solver_s = batch.steps, batch.solver_s
    scene_steps = sum(r["steps"] for r in per_scoop)
    done = len(per_scoop)
    scoop_s = wall_s / max(done, 1)
    settle_batch_s = settle_s  # one batch's settle, in lockstep
    batches = math.ceil(len(cfg.segments) / scenes)
    collection_scoops = sum(s.scoop_count for s in cfg.segments)
    return {
        "device": str(batch.device),
        "gpu": batch.device.name if batch.device.is_cuda else "",
        "warp": wp.config.version,
        "scenes": scenes,
        "segments": units,
        "particles": batch.n,
        "simulated_particles": int(batch.particle_steps / max(steps, 1)),
        "steps": steps,
        "scene_steps": scene_steps,
        "scoops": done,
        "build_s": build_s,
        "compile_s": compile_s,
        "settle_s": settle_s,
        "settle_steps": max(int(round(v["settle_s"] / batch.dt)) for v in settled.values()),
        "solver_step_ms": 1e3 * solver_s / max(steps, 1),
        "generator_step_ms": 1e3 * wall_s / max(steps, 1),
        "solver_particle_steps_per_s": batch.particle_steps / max(solver_s, 1e-12),
        "generator_particle_steps_per_s": batch.particle_steps / max(wall_s, 1e-12),
        "overhead_frac": 1.0 - solver_s / max(wall_s, 1e-12),
        "scene_steps_per_s": scene_steps / max(wall_s, 1e-12),
        "scoop_s": scoop_s,
        "collection_scoops": collection_scoops,
        "collection_estimate_min": (collection_scoops * scoop_s + batches * settle_batch_s) / 60.0,
        "per_scoop": per_scoop,
    }


def _scoops(cfg, u: int, scene, count: int, out: list):
    """``count`` scoops of segment ``u``'s scene as a lockstep generator, timings appended to ``out``."""
    spec = cfg.segments[u]
    rng = np.random.default_rng([cfg.seed, u])
    grid, mat = CropGrid(), GROUPS[spec.material_group]
    heading = float(rng.uniform(-math.pi, math.pi))
    relax_steps = int(round(cfg.controller.post_settle_s / scene.dt))
    for _ in range(count):
        t_scoop = time.perf_counter()
        wm = scene.world_map(grid)
        terrain = scene.terrain()
        sp = draw_scoop(rng, wm, grid.world_cell_m, heading, (terrain[:, 0].mean(), terrain[:, 1].mean()),
                        spec.task_side_m, mat.density_kg_m3, cfg.controller)
        scene.scan(sp.transform, grid)
        res = yield from scene.scoop_proc(sp, wm, grid)
        scene.scan(sp.transform, grid)
        out.append({"scene": scene.index, "segment": u, "steps": res.steps + relax_steps,
                    "wall_s": time.perf_counter() - t_scoop, "solver_s": res.solver_s, "valid": res.valid})
