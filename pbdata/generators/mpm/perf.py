"""Speed of the MPM generator: bare Newton solver steps vs. the whole scoop loop, in one run.

``measure`` builds and settles the first segment's scene of a scale, runs ``scoops`` scoops
through the generator path (controller, per-step force and sweep kernels, payload checks,
unloading, relaxation, scans and outcomes) and times the Newton calls inside that same
loop (``solver.step`` + ``project_outside``; the device is synchronised around them so GPU
times are real). Overhead = 1 - solver time / generator time (target <= 10 %).
"""

from __future__ import annotations

import math
import time

import numpy as np


def measure(scale: str = "smoke", seed: int = 0, scoops: int = 1, segment: int = 0, config=None,
            cache_dir: str | None = None) -> dict:
    """Return particle-steps/s of the bare solver and of the generator, and the overhead.

    Particle-steps count the particles the solver handles each step (dynamic plus the
    kinematic shell). ``compile_s`` is the first solver step (kernel compilation or cache
    load), excluded from the rates.
    """
    from pbdata.generators.mpm.collect import build_scene, require_newton, scene_seed
    from pbdata.generators.mpm.config import config_for_scale
    from pbdata.generators.mpm.controller import draw_scoop
    from pbdata.generators.mpm.materials import GROUPS
    from pbdata.generators.mpm.scene import INACTIVE, REMOVED
    from pbdata.schema import CropGrid

    require_newton()
    cfg = config or config_for_scale(scale, seed)
    spec = cfg.segments[segment]
    t0 = time.perf_counter()
    scene = build_scene(cfg, spec, scene_seed(cfg.seed, spec), cache_dir=cache_dir)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    scene._alloc_history(1)
    scene._step()  # first step: compiles or loads the kernels
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    settled = scene.settle()
    settle_s = time.perf_counter() - t0
    rng = np.random.default_rng([cfg.seed, segment])
    grid, mat = CropGrid(), GROUPS[spec.material_group]
    heading = float(rng.uniform(-math.pi, math.pi))
    relax_steps = int(round(cfg.controller.post_settle_s / scene.dt))
    solver_s = wall_s = 0.0
    steps = particle_steps = 0
    per_scoop = []
    for _ in range(scoops):
        t_scoop = time.perf_counter()
        wm = scene.world_map(grid)
        terrain = scene.terrain()
        sp = draw_scoop(rng, wm, grid.world_cell_m, heading, (terrain[:, 0].mean(), terrain[:, 1].mean()),
                        spec.task_side_m, mat.density_kg_m3, cfg.controller)
        scene.scan(sp.transform, grid)
        res = scene.scoop(sp, wm, grid, timing_sync=True)
        scene.scan(sp.transform, grid)
        dt_wall = time.perf_counter() - t_scoop
        n_sim = int(((scene.status != INACTIVE) & (scene.status != REMOVED)).sum())
        n = res.steps + relax_steps
        steps += n
        particle_steps += n * n_sim
        solver_s += res.solver_s
        wall_s += dt_wall
        per_scoop.append({"steps": n, "wall_s": dt_wall, "solver_s": res.solver_s, "valid": res.valid})
    import warp as wp

    return {
        "device": str(scene.device),
        "warp": wp.config.version,
        "particles": scene.n,
        "simulated_particles": int(particle_steps / max(steps, 1)),
        "steps": steps,
        "scoops": scoops,
        "build_s": build_s,
        "compile_s": compile_s,
        "settle_s": settle_s,
        "settle_steps": int(round(settled["settle_s"] / scene.dt)),
        "solver_step_ms": 1e3 * solver_s / max(steps, 1),
        "generator_step_ms": 1e3 * wall_s / max(steps, 1),
        "solver_particle_steps_per_s": particle_steps / max(solver_s, 1e-12),
        "generator_particle_steps_per_s": particle_steps / max(wall_s, 1e-12),
        "overhead_frac": 1.0 - solver_s / max(wall_s, 1e-12),
        "scoop_s": wall_s / max(scoops, 1),
        "per_scoop": per_scoop,
    }
