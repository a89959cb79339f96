"""The MPM collection as a resumable ``pbdata.generate.Plan``: one unit = one batch of segments.

A segment settles a freshly built pile (scene seed from the run seed, source and scene
index), then runs its consecutive scoops; between scoops the bucket is emptied out of the
scene, parked, and the pile relaxes (App. C.2: unloading, cleaning and reset between
scoops). Every scoop becomes one record, failed ones included (valid False, NaN outcomes).

A batch (``MpmConfig.scenes_per_batch`` consecutive segments) is one Newton model holding
every segment's scene in its own tile (``sim.MpmBatch``); each segment runs its own schedule
as a generator (``_segment_proc``) and all advance in lockstep, one shared solver step at a
time. A segment checkpoints itself after settling and after every scoop
(``<out>.units/unit-BBBB/segment-SSSS.pkl``), so a killed batch loses at most the scoop in
flight per scene, and a time budget (``TimeBudget``) lets a scene start its next scoop only
when the scoop would end before the deadline: the batch then stops with every scene at a
checkpoint (``pbdata.generate.BudgetStop``).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import math
import os
import pickle
import platform
import subprocess
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from pbdata.errors import PbdataError
from pbdata.generate import BudgetStop, Plan
from pbdata.generators.mpm.config import MpmConfig, SegmentSpec, config_for_scale
from pbdata.generators.mpm.controller import CONTROLLER_VISIBLE, draw_scoop
from pbdata.generators.mpm.materials import GROUPS
from pbdata.generators.mpm.scene import draw_heaps, lattice
from pbdata.generators.mpm.sim import RIGID_PLASTIC_E_PA, MpmBatch, SceneSpec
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


@dataclasses.dataclass
class TimeBudget:
    """Start a piece of work only when its estimate ends before ``deadline`` (``time.monotonic()`` s)."""

    deadline: float
    safety: float = 1.25
    """Estimates are multiplied by this [-]: a scoop's step time varies with the scenes still running."""
    reserve_s: float = 10.0
    """Kept free at the end for the checkpoint writes and the commit after the last piece [s]."""

    def fits(self, seconds: float | None) -> bool:
        """True when work of about ``seconds`` ends in time; None (nothing measured yet) always fits,
        so a run makes progress even before it has timed anything."""
        return seconds is None or time.monotonic() + self.safety * seconds + self.reserve_s <= self.deadline

    def left_s(self) -> float:
        return self.deadline - time.monotonic()


def plan(
    scale: str = "paper",
    seed: int = 0,
    *,
    config: MpmConfig | None = None,
    scenes: int | None = None,
    on_scoop: Callable[[dict], None] | None = None,
    progress: bool = True,
) -> Plan:
    """The ``pbdata generate mpm`` plan: one unit per batch of ``config.scenes_per_batch`` segments.

    scale: smoke | paper | large (``config_for_scale``); config overrides it when given.
    scenes: segments per batch (``--scenes``; sets ``scenes_per_batch``, part of the stored config).
    on_scoop: called after every scoop with a dict of its ids and timings (also logged).
    """
    require_newton()
    cfg = config or config_for_scale(scale, seed)
    if scenes is not None:
        cfg = dataclasses.replace(cfg, scenes_per_batch=scenes)
    hidden = dict(HIDDEN_FIELDS)
    if cfg.record_timing:
        hidden["scoop_wall_s"] = ("float64", ())
    batches = cfg.batches()
    stats: dict[str, float] = {}  # timings of this process's batches, for the time budget

    def make_unit(b: int, unit_dir: Path | None = None, deadline: float | None = None) -> list[Episode]:
        return run_batch(cfg, batches[b], on_scoop=on_scoop, progress=progress,
                         unit_dir=None if unit_dir is None else Path(unit_dir) / f"unit-{b:04d}",
                         budget=None if deadline is None else TimeBudget(deadline), stats=stats)

    return Plan(
        generator=f"mpm/{cfg.scale}",
        config=cfg.to_dict(),
        unit_count=len(batches),
        make_unit=make_unit,
        hidden_fields=hidden,
        optional_fields=("controller", "controller_visible"),
        batch_units=1,
        unit_checkpoints=True,
        unit_deadline=True,
        made_on=lambda: made_on(cfg),
    )


def made_on(cfg: MpmConfig) -> dict:
    """The simulating device as warp sees it (asked in a subprocess: this process forks the
    workers and must not hold a CUDA context), with warp and newton versions and the code
    (``stamp``, and the commit: ``$PBBENCH_COMMIT`` where the tree has no .git, else
    ``code_version()``). On a GPU: {"device": "cuda:0", "gpu": "NVIDIA H100 80GB HBM3", ...}; on
    the CPU gpu is ""."""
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
    return {"device": device, "gpu": gpu, "cpu": platform.processor() or platform.machine(), "versions": versions,
            "code": stamp(), "commit": os.environ.get("PBBENCH_COMMIT") or code_version()}


def require_newton() -> None:
    """Raise a one-line PbdataError when newton or warp is not installed."""
    missing = [m for m in ("newton", "warp") if importlib.util.find_spec(m) is None]
    if missing:
        raise PbdataError(f"the MPM generator needs {' and '.join(missing)}: pip install -e '.[mpm]' "
                          "(tested: newton==1.8.0, warp-lang==1.19.0)")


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


def run_segment(
    cfg: MpmConfig,
    u: int,
    *,
    on_scoop: Callable[[dict], None] | None = None,
    progress: bool = False,
    unit_dir: str | Path | None = None,
) -> Episode:
    """Simulate segment ``u`` alone and return its episode (deterministic in cfg.seed, u); see ``run_batch``."""
    return run_batch(cfg, [u], on_scoop=on_scoop, progress=progress, unit_dir=unit_dir)[0]


def run_batch(
    cfg: MpmConfig,
    units: Sequence[int],
    *,
    on_scoop: Callable[[dict], None] | None = None,
    progress: bool = False,
    unit_dir: str | Path | None = None,
    budget: TimeBudget | None = None,
    stats: dict[str, float] | None = None,
) -> list[Episode]:
    """Simulate segments ``units`` in one Newton model, in lockstep; return their episodes in order.

    unit_dir: where each segment checkpoints itself after settling and after every scoop
    (``segment-SSSS.pkl``: scene snapshot, rng state, records so far; the last one marks the
    segment complete). A segment that finds its checkpoint there continues from it instead of
    starting over, so a killed paper-scale collection loses at most the scoop (or settle) in
    flight per scene (10-min GPU calls; a segment takes longer). Segments already complete
    are not simulated again (and not built into the model).
    budget: start each settle and scoop only when it fits (``TimeBudget``); when any segment
    had to stop, raises ``BudgetStop`` once every scene is at a checkpoint.
    stats: timings kept across this process's batches (build, settle, step), so the budget can
    tell before building whether a new batch would settle in time.
    """
    stats = {} if stats is None else stats
    folder = None if unit_dir is None else Path(unit_dir)
    paths = {u: None if folder is None else folder / f"segment-{u:04d}.pkl" for u in units}
    saved = {u: _load_checkpoint(paths[u], cfg, u) for u in units}
    episodes = {u: Episode(s["records"]) for u, s in saved.items() if s is not None and s.get("complete")}
    todo = [u for u in units if u not in episodes]
    if todo:
        if budget is not None and "build_s" in stats:
            settles = any(saved[u] is None for u in todo)
            est = stats["build_s"] + (stats["settle_steps"] * stats["step_wall_s"] if settles else 0.0)
            if not budget.fits(est):
                raise BudgetStop(f"segments {todo[0]}..{todo[-1]}: a new batch (build {stats['build_s']:.0f} s"
                                 f"{', settle' if settles else ''}) would not end in the {budget.left_s():.0f} s left")
        t0 = time.perf_counter()
        batch = build_batch(cfg, todo)
        stats["build_s"] = time.perf_counter() - t0
        bar = _bar(sum(cfg.segments[u].scoop_count for u in todo),
                   f"segments {todo[0]}..{todo[-1]}" if len(todo) > 1 else
                   f"segment {todo[0]} ({cfg.segments[todo[0]].source}, {cfg.segments[todo[0]].material_group})",
                   progress)
        bar.update(sum(len(saved[u]["records"]) for u in todo if saved[u] is not None))
        procs = {k: _segment_proc(cfg, u, batch.scenes[k], paths[u], saved[u], budget, on_scoop, bar, stats)
                 for k, u in enumerate(todo)}
        try:
            done = batch.drive(procs)
        finally:
            bar.close()
        if batch.step_wall_s is not None:
            stats["step_wall_s"] = batch.step_wall_s
        stopped = [u for k, u in enumerate(todo) if done[k] is None]
        if stopped:
            raise BudgetStop(f"segments {stopped} stopped at their checkpoints with {budget.left_s():.0f} s left")
        episodes.update({u: done[k] for k, u in enumerate(todo)})
    return [episodes[u] for u in units]


def _segment_proc(cfg: MpmConfig, u: int, scene, ckpt: Path | None, saved: dict | None, budget: TimeBudget | None,
                  on_scoop, bar, stats: dict):
    """Segment ``u`` on ``scene`` as a lockstep generator (``MpmBatch.drive``): settle (or restore
    the checkpoint), then every scoop. Returns its Episode, or None when the budget stopped it."""
    spec = cfg.segments[u]
    mat = GROUPS[spec.material_group]
    sseed = scene_seed(cfg.seed, spec)
    rng = np.random.default_rng([cfg.seed, u])
    grid = CropGrid()
    batch = scene.batch
    if saved is None:
        settle_bound = stats.get("settle_steps", cfg.scene.settle_max_s / scene.dt)
        if budget is not None and not budget.fits(_seconds(settle_bound, batch.step_wall_s)):
            return None
        settled = yield from scene.settle_proc()
        stats["settle_steps"] = max(stats.get("settle_steps", 0.0), settled["settle_s"] / scene.dt)
        work_heading = float(rng.uniform(-math.pi, math.pi))
        records: list[Record] = []
        if ckpt is not None:  # settling a paper pile alone can take minutes of a 10-min call
            _save_checkpoint(ckpt, _checkpoint(cfg, u, scene, rng, settled, work_heading, records))
    else:
        scene.restore(saved["scene"])
        rng.bit_generator.state = saved["rng"]
        settled, work_heading, records = saved["settled"], saved["work_heading"], saved["records"]
        log.info("mpm segment %d resumed after scoop %d", u, len(records))
    for i in range(len(records) + 1, spec.scoop_count + 1):
        world_map = scene.world_map(grid)
        terrain = scene.terrain()
        centre = (float(terrain[:, 0].mean()), float(terrain[:, 1].mean()))
        sp = draw_scoop(rng, world_map, grid.world_cell_m, work_heading, centre, spec.task_side_m,
                        mat.density_kg_m3, cfg.controller)
        if budget is not None and not budget.fits(_seconds(scene.scoop_steps_bound(sp, world_map, grid),
                                                           batch.step_wall_s)):
            log.info("mpm segment %d: scoop %d would not end in the %.0f s left; stopping at its checkpoint", u, i,
                     budget.left_s())
            return None  # the checkpoint holds the rng state before this draw: a resume draws it again
        pre_h, pre_v = scene.scan(sp.transform, grid)
        res = yield from scene.scoop_proc(sp, world_map, grid)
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
        last = i == spec.scoop_count or res.failure_reason == "solver_divergence"
        if ckpt is not None:
            _save_checkpoint(ckpt, _checkpoint(cfg, u, None if last else scene, rng, settled, work_heading, records))
        if last:
            break  # after a divergence the scene is lost; the segment ends with that invalid record
    return Episode(records)


def _seconds(steps: float, step_wall_s: float | None) -> float | None:
    """Wall time of ``steps`` lockstep rounds at the measured rate, None before any was measured."""
    return None if step_wall_s is None else steps * step_wall_s


def _checkpoint(cfg: MpmConfig, u: int, scene, rng, settled: dict, work_heading: float, records: list) -> dict:
    """What segment ``u`` needs to continue after its last finished scoop (or after settling);
    ``scene`` None marks it complete (its records are all there is to keep)."""
    return {"config": cfg.to_dict(), "code_version": stamp(), "unit": u, "complete": scene is None,
            "scene": None if scene is None else {k: _pack_array(v) for k, v in scene.snapshot().items()},
            "rng": rng.bit_generator.state, "settled": settled, "work_heading": work_heading, "records": records}


def _pack_array(a: np.ndarray) -> dict:
    """Byte-shuffled, deflated copy of an array: the float32 state of a pile at rest packs to a
    fraction (zeros and near-constant high bytes), so checkpoints fit the GPU window's returns."""
    a = np.ascontiguousarray(a)
    rows = a.reshape(a.shape[0] if a.ndim else 1, -1).view(np.uint8)
    planes = rows.reshape(rows.shape[0], -1, a.dtype.itemsize).transpose(2, 1, 0)  # byte k of every value together
    return {"dtype": a.dtype.str, "shape": a.shape, "zlib": zlib.compress(np.ascontiguousarray(planes).tobytes(), 6)}


def _unpack_array(d: dict) -> np.ndarray:
    dtype, shape = np.dtype(d["dtype"]), tuple(d["shape"])
    rows = shape[0] if shape else 1
    flat = np.frombuffer(zlib.decompress(d["zlib"]), np.uint8)
    planes = flat.reshape(dtype.itemsize, -1, rows)
    return np.ascontiguousarray(planes.transpose(2, 1, 0)).view(dtype).reshape(shape)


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
    if saved.get("code_version") != stamp():
        raise PbdataError(f"{path}: checkpoint made by other code ({saved.get('code_version')}, now "
                          f"{stamp()}); delete it to rerun the segment with this code")
    if saved.get("scene") is not None:
        saved["scene"] = {k: _unpack_array(v) for k, v in saved["scene"].items()}
    return saved


def stamp() -> str:
    """The generator's code: a digest of ``pbdata/generators/mpm/*.py`` and ``pbdata/schema.py``.

    Checkpoints carry it and continue only under the same code. A digest of the sources, not the
    git commit: a copy of the tree without its .git (a GPU machine) has no commit, and the commits
    between GPU windows that only add data archives change no code.
    """
    import hashlib

    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(here.glob("*.py")) + [here.parents[1] / "schema.py"]:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return f"mpm-src-{h.hexdigest()[:16]}"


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


def _bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="scoop", disable=not enabled, leave=False, position=1)


__all__ = ["HIDDEN_FIELDS", "TimeBudget", "build_batch", "build_scene", "made_on", "plan", "require_newton",
           "run_batch", "run_segment", "scene_seed", "stamp"]
