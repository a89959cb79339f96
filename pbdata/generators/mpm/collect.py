"""The MPM collection as a resumable ``pbdata.generate.Plan``: one unit = one batch of segments.

A segment settles a freshly built pile (scene seed from the run seed, source and scene
index), then runs its consecutive scoops; between scoops the bucket is emptied out of the
scene, parked, and the pile relaxes (App. C.2: unloading, cleaning and reset between
scoops). Every scoop becomes one record, failed ones included (valid False, NaN outcomes).
What a segment does and records is ``segment``'s (the physics, under ``physics_version``);
this module schedules segments.

A batch (``MpmConfig.scenes_per_batch`` consecutive segments) is one Newton model holding
every segment's scene in its own tile (``sim.MpmBatch``); each segment runs as a generator
(``segment.segment_proc``) and all advance in lockstep, one shared solver step at a time. A
segment checkpoints itself after settling and after every scoop
(``<out>.units/unit-BBBB/segment-SSSS.pkl``), so a killed batch loses at most the scoop in
flight per scene, and a time budget (``TimeBudget``) lets a scene start its next scoop only
when the scoop would end before the deadline (``ScoopClock`` predicts it from the scoops this
collection measured): the batch then stops with every scene at a checkpoint
(``pbdata.generate.BudgetStop``).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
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
from pbdata.generators.mpm.config import MpmConfig, config_for_scale
from pbdata.generators.mpm.segment import (
    HIDDEN_FIELDS,
    SegmentHooks,
    build_batch,
    build_scene,
    physics_version,
    scene_seed,
    segment_proc,
)
from pbdata.schema import Episode
from pbdata.store import code_version

log = logging.getLogger("pbdata.mpm")

LEGACY_PHYSICS = {"mpm-src-6779f9baa8db4e7e": "mpm-phys-7ef4b70a7c645d80"}
"""Checkpoints stamped before the physics version existed: {their whole-package digest: the
physics version they equal}. ``mpm-src-6779f9baa8db4e7e`` is commit 617c5ba, which made the first
three GPU windows: its simulator sources and schema are byte for byte today's, and its segment
procedure, record builder and hidden fields are ``segment``'s (checked against that commit's
files by tests/pbdata/generators/mpm/test_physics_version.py). Kept here, outside the physics
sources, since it names their digest."""

CLOCK_FILE = "scoop-clock.json"
"""What ``ScoopClock`` measured, beside the unit folders in ``<out>.units/`` (packed with them)."""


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


@dataclasses.dataclass
class ScoopClock:
    """A scoop's wall time in lockstep, predicted from the scoops this collection already ran.

    The step bound of a scoop (its trajectory at full length, no early stop on the target load,
    plus the relaxation) overestimates it several fold (docs/mpm.md, "Time budget"). The clock
    plans with the most lockstep rounds a finished scoop took (never more than the bound) and the
    wall time per round while scoops ran (a scoop's wall over its rounds), so the prediction
    reflects the measured work.
    """

    round_steps: list[int] = dataclasses.field(default_factory=list)
    """Lockstep rounds (drive + relaxation) of the last finished scoops, at most ``KEEP``."""
    round_s: float | None = None
    """Moving average of the wall seconds per lockstep round during scoops, None before one ended [s]."""
    device: str = ""
    """The device ``round_s`` was measured on; another device's is not used."""

    KEEP = 64

    def scoop_s(self, bound_steps: int, fallback_round_s: float | None) -> float | None:
        """Predicted wall seconds of a scoop with step bound ``bound_steps``; None when no round was timed."""
        steps = min(bound_steps, max(self.round_steps)) if self.round_steps else bound_steps
        step_s = self.round_s if self.round_s is not None else fallback_round_s
        return None if step_s is None else steps * step_s

    def add(self, round_steps: int, wall_s: float | None = None) -> None:
        """Count a finished scoop of ``round_steps`` lockstep rounds (and its wall time, when timed)."""
        self.round_steps = (self.round_steps + [int(round_steps)])[-self.KEEP:]
        if wall_s is not None and round_steps > 0:
            r = wall_s / round_steps
            self.round_s = r if self.round_s is None else 0.7 * self.round_s + 0.3 * r

    def to_dict(self) -> dict:
        return {"round_steps": self.round_steps, "round_s": self.round_s, "device": self.device}

    @classmethod
    def load(cls, units_dir: Path | None, device: str) -> ScoopClock:
        """The clock saved in ``units_dir`` (its round time only when measured on ``device``), else a new one."""
        clock = cls(device=device)
        path = None if units_dir is None else Path(units_dir) / CLOCK_FILE
        if path is not None and path.exists():
            try:
                d = json.loads(path.read_text())
                clock.round_steps = [int(s) for s in d.get("round_steps", [])][-cls.KEEP:]
                if d.get("device") == device and d.get("round_s") is not None:
                    clock.round_s = float(d["round_s"])
            except (ValueError, TypeError, AttributeError):
                log.warning("%s: unreadable scoop clock; planning from the step bounds", path)
        return clock

    def save(self, units_dir: Path) -> None:
        path = Path(units_dir) / CLOCK_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.to_dict()) + "\n")
        os.replace(tmp, path)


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
            "code": stamp(), "physics": physics_version(),
            "commit": os.environ.get("PBBENCH_COMMIT") or code_version()}


def require_newton() -> None:
    """Raise a one-line PbdataError when newton or warp is not installed."""
    missing = [m for m in ("newton", "warp") if importlib.util.find_spec(m) is None]
    if missing:
        raise PbdataError(f"the MPM generator needs {' and '.join(missing)}: pip install -e '.[mpm]' "
                          "(tested: newton==1.8.0, warp-lang==1.19.0)")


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
    stats: dict | None = None,
) -> list[Episode]:
    """Simulate segments ``units`` in one Newton model, in lockstep; return their episodes in order.

    unit_dir: where each segment checkpoints itself after settling and after every scoop
    (``segment-SSSS.pkl``: scene snapshot, rng state, records so far; the last one marks the
    segment complete). A segment that finds its checkpoint there continues from it instead of
    starting over, so a killed paper-scale collection loses at most the scoop (or settle) in
    flight per scene (10-min GPU calls; a segment takes longer). Segments already complete
    are not simulated again (and not built into the model). The folder's parent keeps the
    ``ScoopClock`` (``scoop-clock.json``), so a later window plans with what this one measured.
    budget: start each settle and scoop only when it fits (``TimeBudget``); when any segment
    had to stop, raises ``BudgetStop`` once every scene is at a checkpoint.
    stats: timings kept across this process's batches (build, settle, step, the scoop clock), so
    the budget can tell before building whether a new batch would settle in time.
    """
    stats = {} if stats is None else stats
    folder = None if unit_dir is None else Path(unit_dir)
    paths = {u: None if folder is None else folder / f"segment-{u:04d}.pkl" for u in units}
    saved = {u: _load_checkpoint(paths[u], cfg, u) for u in units}
    episodes = {u: Episode(s["records"]) for u, s in saved.items() if s is not None and s.get("complete")}
    todo = [u for u in units if u not in episodes]
    if not todo:
        return [episodes[u] for u in units]
    if budget is not None and "build_s" in stats:
        settles = any(saved[u] is None for u in todo)
        est = stats["build_s"] + (stats["settle_steps"] * stats["step_wall_s"] if settles else 0.0)
        if not budget.fits(est):
            raise BudgetStop(f"segments {todo[0]}..{todo[-1]}: a new batch (build {stats['build_s']:.0f} s"
                             f"{', settle' if settles else ''}) would not end in the {budget.left_s():.0f} s left")
    t0 = time.perf_counter()
    batch = build_batch(cfg, todo)
    stats["build_s"] = time.perf_counter() - t0
    clock = stats.get("clock")
    if clock is None:
        clock = stats["clock"] = ScoopClock.load(None if folder is None else folder.parent, batch.device.name)
    relax_steps = int(round(cfg.controller.post_settle_s / batch.dt))
    for u in todo:  # a resumed segment's records say how many rounds its scoops took
        for r in (saved[u] or {}).get("records", []):
            clock.add(int(r.hidden["steps"]) + relax_steps)
    bar = _bar(sum(cfg.segments[u].scoop_count for u in todo),
               f"segments {todo[0]}..{todo[-1]}" if len(todo) > 1 else
               f"segment {todo[0]} ({cfg.segments[todo[0]].source}, {cfg.segments[todo[0]].material_group})",
               progress)
    bar.update(sum(len(saved[u]["records"]) for u in todo if saved[u] is not None))
    for u in todo:
        if saved[u] is not None:
            log.info("mpm segment %d resumed after scoop %d", u, len(saved[u]["records"]))
    procs = {k: segment_proc(cfg, u, batch.scenes[k], saved[u],
                             _hooks(cfg, u, batch, paths[u], folder, budget, clock, on_scoop, bar, stats))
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


def _hooks(cfg: MpmConfig, u: int, batch, ckpt: Path | None, folder: Path | None, budget: TimeBudget | None,
           clock: ScoopClock, on_scoop, bar, stats: dict) -> SegmentHooks:
    """Segment ``u``'s scheduling: the budget's decisions, the clock, logging and its checkpoint file."""

    def may_settle() -> bool:
        bound = stats.get("settle_steps", cfg.scene.settle_max_s / batch.dt)
        return budget is None or budget.fits(_seconds(bound, batch.step_wall_s))

    def settled(steps: float) -> None:
        stats["settle_steps"] = max(stats.get("settle_steps", 0.0), steps)

    def may_scoop(bound) -> bool:
        if budget is None:
            return True
        if budget.fits(clock.scoop_s(bound(), batch.step_wall_s)):
            return True
        log.info("mpm segment %d: its next scoop would not end in the %.0f s left; stopping at its checkpoint", u,
                 budget.left_s())
        return False

    def scooped(info: dict) -> None:
        clock.add(info["round_steps"], info["wall_s"])
        if folder is not None:
            clock.save(folder.parent)
        info = {k: v for k, v in info.items() if k != "round_steps"}
        log.info("mpm scoop %s", info)
        if on_scoop:
            on_scoop(info)
        bar.set_postfix(s_per_scoop=f"{info['wall_s']:.1f}", valid=info["valid"])
        bar.update(1)

    def checkpoint(payload) -> None:
        if ckpt is not None:  # settling a paper pile alone can take minutes of a 10-min call
            _save_checkpoint(ckpt, payload())

    return SegmentHooks(may_settle=may_settle, settled=settled, may_scoop=may_scoop, scooped=scooped,
                        checkpoint=checkpoint)


def _seconds(steps: float, step_wall_s: float | None) -> float | None:
    """Wall time of ``steps`` lockstep rounds at the measured rate, None before any was measured."""
    return None if step_wall_s is None else steps * step_wall_s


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
    """Write a ``segment.checkpoint_payload`` (scene arrays packed, the whole code's ``stamp`` added
    as provenance) atomically: temporary file, then rename, so a kill mid-write keeps the previous one."""
    payload = dict(payload, code_version=stamp())
    if payload.get("scene") is not None:
        payload["scene"] = {k: _pack_array(v) for k, v in payload["scene"].items()}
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
    made = saved.get("physics_version") or LEGACY_PHYSICS.get(saved.get("code_version"))
    if made != physics_version():
        raise PbdataError(f"{path}: checkpoint made by other physics code "
                          f"({saved.get('physics_version') or saved.get('code_version')}, now {physics_version()}); "
                          "delete it to rerun the segment with this code")
    if saved.get("scene") is not None:
        saved["scene"] = {k: _unpack_array(v) for k, v in saved["scene"].items()}
    return saved


def stamp() -> str:
    """The generator's whole code: a digest of ``pbdata/generators/mpm/*.py`` and ``pbdata/schema.py``.

    Provenance of stores and checkpoints. Whether a checkpoint continues is decided by the
    narrower ``segment.physics_version`` (the scheduler may change in between).
    """
    import hashlib

    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(here.glob("*.py")) + [here.parents[1] / "schema.py"]:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return f"mpm-src-{h.hexdigest()[:16]}"


def _bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="scoop", disable=not enabled, leave=False, position=1)


__all__ = ["HIDDEN_FIELDS", "ScoopClock", "TimeBudget", "build_batch", "build_scene", "made_on", "physics_version",
           "plan", "require_newton", "run_batch", "run_segment", "scene_seed", "stamp"]
