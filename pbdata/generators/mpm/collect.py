"""The MPM collection as a resumable ``pbdata.generate.Plan``: one unit = one segment.

A segment settles a freshly built pile (scene seed from the run seed, source and scene
index), then runs its consecutive scoops; between scoops the bucket is emptied out of the
scene, parked, and the pile relaxes (App. C.2: unloading, cleaning and reset between
scoops). Every scoop becomes one record, failed ones included (valid False, NaN outcomes).
"""

from __future__ import annotations

import importlib.util
import logging
import math
import os
import pickle
import platform
import subprocess
import sys
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pbdata.errors import PbdataError
from pbdata.generate import Plan
from pbdata.generators.mpm.config import MpmConfig, SegmentSpec, config_for_scale
from pbdata.generators.mpm.controller import CONTROLLER_VISIBLE, draw_scoop
from pbdata.generators.mpm.materials import GROUPS
from pbdata.generators.mpm.scene import draw_heaps, lattice
from pbdata.schema import CROP_SHAPE, CropGrid, Episode, Record
from pbdata.store import code_version

log = logging.getLogger("pbdata.mpm")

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


def scene_seed(seed: int, spec: SegmentSpec) -> int:
    """Pile seed of a segment: the same for segments sharing (source, scene_index)."""
    ss = np.random.SeedSequence([seed, zlib.crc32(spec.source.encode()), spec.scene_index])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def plan(
    scale: str = "paper",
    seed: int = 0,
    *,
    config: MpmConfig | None = None,
    on_scoop: Callable[[dict], None] | None = None,
    progress: bool = True,
) -> Plan:
    """The ``pbdata generate mpm`` plan: one unit per segment of ``config.segments``.

    scale: smoke | paper | large (``config_for_scale``); config overrides it when given.
    on_scoop: called after every scoop with a dict of its ids and timings (also logged).
    """
    require_newton()
    cfg = config or config_for_scale(scale, seed)
    hidden = dict(HIDDEN_FIELDS)
    if cfg.record_timing:
        hidden["scoop_wall_s"] = ("float64", ())

    def make_unit(u: int, unit_dir: Path | None = None) -> list[Episode]:
        return [run_segment(cfg, u, on_scoop=on_scoop, progress=progress, unit_dir=unit_dir)]

    return Plan(
        generator=f"mpm/{cfg.scale}",
        config=cfg.to_dict(),
        unit_count=len(cfg.segments),
        make_unit=make_unit,
        hidden_fields=hidden,
        optional_fields=("controller", "controller_visible"),
        batch_units=1,
        unit_checkpoints=True,
        made_on=lambda: made_on(cfg),
    )


def made_on(cfg: MpmConfig) -> dict:
    """The simulating device as warp sees it (asked in a subprocess: this process forks the
    workers and must not hold a CUDA context), with warp and newton versions. On a GPU:
    {"device": "cuda:0", "gpu": "NVIDIA H100 80GB HBM3", ...}; on the CPU gpu is ""."""
    code = ("import warp as wp, sys; wp.config.quiet = True; wp.init(); "
            f"d = wp.get_device({cfg.solver.device!r}) if {cfg.solver.device!r} else wp.get_preferred_device(); "
            "print('device=' + d.alias); print('gpu=' + (d.name if d.is_cuda else ''))")
    device, gpu = "unknown", ""
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        found = dict(line.split("=", 1) for line in out.stdout.splitlines() if line.startswith(("device=", "gpu=")))
        if out.returncode == 0 and "device" in found:
            device, gpu = found["device"], found.get("gpu", "")
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import PackageNotFoundError, version

    versions = {}
    for pkg in ("warp-lang", "newton"):
        try:
            versions[pkg] = version(pkg)
        except PackageNotFoundError:
            versions[pkg] = ""
    return {"device": device, "gpu": gpu, "cpu": platform.processor() or platform.machine(), "versions": versions}


def require_newton() -> None:
    """Raise a one-line PbdataError when newton or warp is not installed."""
    missing = [m for m in ("newton", "warp") if importlib.util.find_spec(m) is None]
    if missing:
        raise PbdataError(f"the MPM generator needs {' and '.join(missing)}: pip install -e '.[mpm]' "
                          "(tested: newton==1.8.0, warp-lang==1.19.0)")


def build_scene(cfg: MpmConfig, spec: SegmentSpec, seed_value: int, cache_dir: str | None = None):
    """Build (not settle) the Newton scene of a segment."""
    from pbdata.generators.mpm.sim import MpmScene

    mat = GROUPS[spec.material_group]
    rng = np.random.default_rng(seed_value)
    heaps = draw_heaps(rng, spec.task_side_m, cfg.scene, mat.friction_deg)
    positions = lattice(heaps, spec.task_side_m, cfg.solver.spacing_m)
    return MpmScene(cfg, mat, positions, spec.task_side_m, cache_dir=cache_dir)


def run_segment(
    cfg: MpmConfig,
    u: int,
    *,
    on_scoop: Callable[[dict], None] | None = None,
    progress: bool = False,
    scene=None,
    unit_dir: str | Path | None = None,
) -> Episode:
    """Simulate segment ``u`` of the collection and return its episode (deterministic in cfg.seed, u).

    unit_dir: where the segment checkpoints itself after settling and after every scoop
    (``segment-UUUU.pkl``: scene snapshot, rng state, records so far). A segment that finds
    its checkpoint there continues from it instead of starting over, so a killed paper-scale
    collection loses at most the scoop (or settle) in flight per worker (10-min GPU calls; a
    segment takes longer).
    """
    spec = cfg.segments[u]
    mat = GROUPS[spec.material_group]
    sseed = scene_seed(cfg.seed, spec)
    rng = np.random.default_rng([cfg.seed, u])
    grid = CropGrid()
    scene = scene or build_scene(cfg, spec, sseed)
    ckpt = None if unit_dir is None else Path(unit_dir) / f"segment-{u:04d}.pkl"
    saved = _load_checkpoint(ckpt, cfg, u)
    if saved is None:
        settled = scene.settle()
        work_heading = float(rng.uniform(-math.pi, math.pi))
        records: list[Record] = []
        if ckpt is not None:  # settling a paper pile alone can take minutes of a 10-min call
            _save_checkpoint(ckpt, _checkpoint(cfg, u, scene, rng, settled, work_heading, records))
    else:
        scene.restore(saved["scene"])
        rng.bit_generator.state = saved["rng"]
        settled, work_heading, records = saved["settled"], saved["work_heading"], saved["records"]
        log.info("mpm segment %d resumed after scoop %d", u, len(records))
    bar = _bar(spec.scoop_count, f"segment {u} ({spec.source}, {spec.material_group})", progress)
    bar.update(len(records))
    for i in range(len(records) + 1, spec.scoop_count + 1):
        world_map = scene.world_map(grid)
        terrain = scene.terrain()
        centre = (float(terrain[:, 0].mean()), float(terrain[:, 1].mean()))
        sp = draw_scoop(rng, world_map, grid.world_cell_m, work_heading, centre, spec.task_side_m,
                        mat.density_kg_m3, cfg.controller)
        pre_h, pre_v = scene.scan(sp.transform, grid)
        res = scene.scoop(sp, world_map, grid)
        if res.failure_reason == "solver_divergence":
            post_h, post_v = np.full(CROP_SHAPE, np.nan, np.float32), np.zeros(CROP_SHAPE, bool)
        else:
            post_h, post_v = scene.scan(sp.transform, grid)
        records.append(_record(cfg, u, i, spec, sseed, sp, res, pre_h, pre_v, post_h, post_v, settled))
        info = {"episode_id": u, "scoop_index": i, "valid": res.valid, "failure_reason": res.failure_reason,
                "steps": res.steps, "wall_s": res.wall_s, "solver_s": res.solver_s,
                "dynamic_count": res.dynamic_count, "bucket_volume_m3": res.bucket_volume_m3,
                "peak_force_kn": res.peak_force_kn}
        log.info("mpm scoop %s", info)
        if on_scoop:
            on_scoop(info)
        bar.set_postfix(s_per_scoop=f"{res.wall_s:.1f}", valid=res.valid)
        bar.update(1)
        if res.failure_reason == "solver_divergence":
            break  # the scene is lost; the segment ends with this invalid record
        if ckpt is not None and i < spec.scoop_count:
            _save_checkpoint(ckpt, _checkpoint(cfg, u, scene, rng, settled, work_heading, records))
    bar.close()
    return Episode(records)


def _checkpoint(cfg: MpmConfig, u: int, scene, rng, settled: dict, work_heading: float, records: list) -> dict:
    """What a segment needs to continue after its last finished scoop (or after settling)."""
    return {"config": cfg.to_dict(), "code_version": code_version(), "unit": u, "scene": scene.snapshot(),
            "rng": rng.bit_generator.state, "settled": settled, "work_heading": work_heading, "records": records}


def _save_checkpoint(path: Path, payload: dict) -> None:
    """Write atomically (temporary file, then rename): a kill mid-write keeps the previous one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(payload, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


def _load_checkpoint(path: Path | None, cfg: MpmConfig, u: int) -> dict | None:
    """The checkpoint of segment ``u`` made with ``cfg``, or None; a foreign one is an error."""
    if path is None or not path.exists():
        return None
    try:
        with open(path, "rb") as f:
            saved = pickle.load(f)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the same thing here
        raise PbdataError(f"{path}: unreadable segment checkpoint ({type(e).__name__}: {e}); "
                          "delete it to rerun the segment") from None
    if not isinstance(saved, dict) or saved.get("unit") != u or saved.get("config") != cfg.to_dict():
        raise PbdataError(f"{path}: checkpoint of another run's segment; delete it or rerun with the flags that made it")
    if saved.get("code_version") != code_version():
        raise PbdataError(f"{path}: checkpoint made by other code ({saved.get('code_version')}, now "
                          f"{code_version()}); delete it to rerun the segment with this code")
    return saved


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
        from pbdata.generators.mpm.sim import RIGID_PLASTIC_E_PA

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


def _bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="scoop", disable=not enabled, leave=False, position=1)


__all__ = ["HIDDEN_FIELDS", "build_scene", "made_on", "plan", "require_newton", "run_segment", "scene_seed"]
