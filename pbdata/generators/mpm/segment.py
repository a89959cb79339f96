"""One segment of the MPM collection: its pile, its scoops in order and the record of each.

This module and the simulator modules decide what a record holds; ``physics_version()`` is the
digest of exactly those sources. A segment checkpoint (made after settling and after every
scoop) continues only under the same physics version. How segments are batched, timed against
a window's budget and checkpointed to disk is ``collect``'s job and outside the digest, so the
scheduler can change while a collection is half done.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import zlib
from collections.abc import Callable, Generator, Sequence
from pathlib import Path

import numpy as np

from pbdata.generators.mpm.config import MpmConfig, SegmentSpec
from pbdata.generators.mpm.controller import CONTROLLER_VISIBLE, draw_scoop
from pbdata.generators.mpm.materials import GROUPS
from pbdata.generators.mpm.scene import draw_heaps, lattice
from pbdata.generators.mpm.sim import RIGID_PLASTIC_E_PA, MpmBatch, SceneSpec
from pbdata.schema import CROP_SHAPE, CropGrid, Episode, Record

PHYSICS_SOURCES = ("_kernels.py", "config.py", "controller.py", "materials.py", "scene.py", "segment.py", "sim.py")
"""The files of this package whose code decides a record (with ``pbdata/schema.py``)."""

HIDDEN_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    # material group (App. C.1): never model inputs
    "density_kg_m3": ("float64", ()),
    "friction_deg": ("float64", ()),
    "friction_mu": ("float64", ()),
    "young_modulus_pa": ("float64", ()),
    "poisson_ratio": ("float64", ()),
    "cohesion_pa": ("float64", ()),
    # controller internals and raw measurements
    "target_load_kn": ("float64", ()),
    "peak_force_raw_kn": ("float64", ()),
    "hold_load_kg": ("float64", ()),
    "hold_force_z_kn": ("float64", ()),
    "hull_load_kg": ("float64", ()),
    "drag_travel_m": ("float64", ()),
    "unloaded_m3": ("float64", ()),
    "particle_volume_l": ("float64", ()),
    "dynamic_count": ("int64", ()),
    "boundary_motion_m": ("float64", ()),
    "steps": ("int64", ()),
    # scene
    "settle_floor_force_ratio": ("float64", ()),
    "settle_s": ("float64", ()),
}
"""hidden/ fields of every MPM record: name -> (dtype, per-record shape)."""


def physics_version() -> str:
    """Digest of ``PHYSICS_SOURCES`` and ``pbdata/schema.py``: what a segment checkpoint continues under.

    A digest of the sources, not the git commit: a copy of the tree without its .git (a GPU
    machine) has no commit, and commits that change only the scheduler or add data archives
    change no physics.
    """
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in [here / name for name in sorted(PHYSICS_SOURCES)] + [here.parents[1] / "schema.py"]:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return f"mpm-phys-{h.hexdigest()[:16]}"


def scene_seed(seed: int, spec: SegmentSpec) -> int:
    """Pile seed of a segment: the same for segments sharing (source, scene_index)."""
    ss = np.random.SeedSequence([seed, zlib.crc32(spec.source.encode()), spec.scene_index])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def build_scene(cfg: MpmConfig, spec: SegmentSpec, seed_value: int, cache_dir: str | None = None):
    """Build (not settle) the Newton scene of a segment, alone in its model."""
    return MpmBatch(cfg, [_scene_spec(cfg, spec, seed_value)], cache_dir=cache_dir).scenes[0]


def build_batch(cfg: MpmConfig, units: Sequence[int], cache_dir: str | None = None):
    """Build (not settle) one Newton model holding the scenes of segments ``units``, in that order."""
    return MpmBatch(cfg, [_scene_spec(cfg, cfg.segments[u], scene_seed(cfg.seed, cfg.segments[u])) for u in units],
                    cache_dir=cache_dir)


def _scene_spec(cfg: MpmConfig, spec: SegmentSpec, seed_value: int):
    mat = GROUPS[spec.material_group]
    rng = np.random.default_rng(seed_value)
    heaps = draw_heaps(rng, spec.task_side_m, cfg.scene, mat.friction_deg)
    return SceneSpec(mat, lattice(heaps, spec.task_side_m, cfg.solver.spacing_m), spec.task_side_m)


@dataclasses.dataclass
class SegmentHooks:
    """What a segment asks of its scheduler. The defaults run it through in one go."""

    may_settle: Callable[[], bool] = lambda: True
    """Called before settling a fresh pile: False stops the segment (nothing to keep yet)."""
    settled: Callable[[float], None] = lambda steps: None
    """Called with the settle's step count."""
    may_scoop: Callable[[Callable[[], int]], bool] = lambda bound: True
    """Called before each scoop with a function giving the scoop's step bound (trajectory at full
    length plus the relaxation): False stops the segment at its last checkpoint."""
    scooped: Callable[[dict], None] = lambda info: None
    """Called after each scoop with its ids, outcome and timings."""
    checkpoint: Callable[[Callable[[], dict]], None] = lambda payload: None
    """Called after settling and after every scoop with a function returning what continuing
    needs (``checkpoint_payload``; lazy: the scene snapshot copies every particle off the device)."""


def segment_proc(cfg: MpmConfig, u: int, scene, saved: dict | None,
                 hooks: SegmentHooks | None = None) -> Generator[None, None, Episode | None]:
    """Segment ``u`` on ``scene`` as a lockstep generator (``MpmBatch.drive``): settle (or restore
    the checkpoint ``saved``), then every scoop. Returns its Episode, or None when a hook stopped it."""
    hooks = hooks or SegmentHooks()
    spec = cfg.segments[u]
    mat = GROUPS[spec.material_group]
    sseed = scene_seed(cfg.seed, spec)
    rng = np.random.default_rng([cfg.seed, u])
    grid = CropGrid()
    if saved is None:
        if not hooks.may_settle():
            return None
        settled = yield from scene.settle_proc()
        hooks.settled(settled["settle_s"] / scene.dt)
        work_heading = float(rng.uniform(-math.pi, math.pi))
        records: list[Record] = []
        hooks.checkpoint(functools.partial(checkpoint_payload, cfg, u, scene, rng, settled, work_heading, records))
    else:
        scene.restore(saved["scene"])
        rng.bit_generator.state = saved["rng"]
        settled, work_heading, records = saved["settled"], saved["work_heading"], saved["records"]
    for i in range(len(records) + 1, spec.scoop_count + 1):
        world_map = scene.world_map(grid)
        terrain = scene.terrain()
        centre = (float(terrain[:, 0].mean()), float(terrain[:, 1].mean()))
        sp = draw_scoop(rng, world_map, grid.world_cell_m, work_heading, centre, spec.task_side_m,
                        mat.density_kg_m3, cfg.controller)
        if not hooks.may_scoop(functools.partial(scene.scoop_steps_bound, sp, world_map, grid)):
            return None  # the checkpoint holds the rng state before this draw: a resume draws it again
        pre_h, pre_v = scene.scan(sp.transform, grid)
        res = yield from scene.scoop_proc(sp, world_map, grid)
        if res.failure_reason == "solver_divergence":
            post_h, post_v = np.full(CROP_SHAPE, np.nan, np.float32), np.zeros(CROP_SHAPE, bool)
        else:
            post_h, post_v = scene.scan(sp.transform, grid)
        records.append(_record(cfg, u, i, spec, sseed, sp, res, pre_h, pre_v, post_h, post_v, settled))
        relax_steps = int(round(cfg.controller.post_settle_s / scene.dt))
        hooks.scooped({"episode_id": u, "scoop_index": i, "valid": res.valid, "failure_reason": res.failure_reason,
                       "steps": res.steps, "round_steps": res.steps + relax_steps, "wall_s": res.wall_s,
                       "solver_s": res.solver_s, "dynamic_count": res.dynamic_count,
                       "bucket_volume_m3": res.bucket_volume_m3, "peak_force_kn": res.peak_force_kn})
        last = i == spec.scoop_count or res.failure_reason == "solver_divergence"
        hooks.checkpoint(functools.partial(checkpoint_payload, cfg, u, None if last else scene, rng, settled,
                                           work_heading, records))
        if last:
            break  # after a divergence the scene is lost; the segment ends with that invalid record
    return Episode(records)


def checkpoint_payload(cfg: MpmConfig, u: int, scene, rng, settled: dict, work_heading: float, records: list) -> dict:
    """What segment ``u`` needs to continue after its last finished scoop (or after settling);
    ``scene`` None marks it complete (its records are all there is to keep). Scene arrays are
    raw here; the checkpoint file packs them."""
    return {"config": cfg.to_dict(), "physics_version": physics_version(), "unit": u, "complete": scene is None,
            "scene": None if scene is None else scene.snapshot(),
            "rng": rng.bit_generator.state, "settled": settled, "work_heading": work_heading, "records": records}


def _record(cfg, u, i, spec, sseed, sp, res, pre_h, pre_v, post_h, post_v, settled) -> Record:
    mat = GROUPS[spec.material_group]
    outcome = np.array([res.bucket_volume_m3, res.peak_force_kn, res.boundary_flow_m3, res.failure_volume_m3],
                       dtype=np.float32)
    values = dict(
        episode_id=u, scoop_index=i, source=spec.source, scenario=spec.scenario, scene_seed=sseed,
        material_group=spec.material_group, collection=spec.collection, matched_group=-1,
        pre_height_m=pre_h, post_height_m=post_h, pre_valid=pre_v, post_valid=post_v,
        action_to_world=sp.transform, action=sp.action(),
        controller=sp.controller(cfg.controller, cfg.bucket), controller_visible=CONTROLLER_VISIBLE.copy(),
        outcome=outcome, outcome_measured=np.ones(4, bool), valid=res.valid, failure_reason=res.failure_reason,
    )
    hidden = {k: np.float64(v) for k, v in mat.hidden().items()}
    if cfg.solver.rigid_plastic:
        hidden["young_modulus_pa"] = np.float64(RIGID_PLASTIC_E_PA)
    hidden.update(
        target_load_kn=np.float64(sp.target_load_kn), peak_force_raw_kn=np.float64(res.peak_force_raw_kn),
        hold_load_kg=np.float64(res.hold_load_kg), hold_force_z_kn=np.float64(res.hold_force_z_kn),
        hull_load_kg=np.float64(res.hull_load_kg),
        drag_travel_m=np.float64(res.drag_travel_m), unloaded_m3=np.float64(res.unloaded_m3),
        particle_volume_l=np.float64(cfg.solver.particle_volume_l), dynamic_count=np.int64(res.dynamic_count),
        boundary_motion_m=np.float64(res.boundary_motion_m), steps=np.int64(res.steps),
        settle_floor_force_ratio=np.float64(settled["floor_force_ratio"]), settle_s=np.float64(settled["settle_s"]),
    )
    if cfg.record_timing:
        hidden["scoop_wall_s"] = np.float64(res.wall_s)
    return Record(values, hidden)


__all__ = ["HIDDEN_FIELDS", "PHYSICS_SOURCES", "SegmentHooks", "build_batch", "build_scene",
           "checkpoint_payload", "physics_version", "scene_seed", "segment_proc"]
