"""The physics version segment checkpoints continue under, and the checkpoints made before it existed.

A checkpoint continues only when the code that decides a record is the code that made it
(``segment.physics_version``); the scheduler (``collect``) may change in between. The first
GPU windows stamped their checkpoints with the whole package's digest at commit 617c5ba;
``collect.LEGACY_PHYSICS`` says they are today's physics. These tests check that claim
against that commit's files (git history; skipped in a copy without it): the simulator
sources unchanged byte for byte, and the segment procedure, record builder and hidden fields
moved out of that commit's ``collect.py`` giving the same records, call for call, on a
stand-in scene (no simulator needed).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.util
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from pbdata.generators.mpm import collect, segment
from pbdata.generators.mpm.config import SegmentSpec, config_for_scale
from pbdata.generators.mpm.sim import ScoopResult
from pbdata.schema import CROP_SHAPE, CropGrid

LEGACY_COMMIT = "617c5ba"
LEGACY_STAMP = "mpm-src-6779f9baa8db4e7e"
PACKAGE = Path(segment.__file__).resolve().parent
REPO = PACKAGE.parents[2]
SCHEDULER_SOURCES = {"__init__.py", "archive.py", "calibrate.py", "collect.py", "perf.py"}


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True)


def _legacy(path: str) -> bytes:
    r = _git("show", f"{LEGACY_COMMIT}:{path}")
    if r.returncode != 0:
        pytest.skip(f"commit {LEGACY_COMMIT} is not in this checkout's history")
    return r.stdout


def test_every_source_is_physics_or_scheduler():
    """Each module of the package is either in the physics version or declared scheduler-only."""
    files = {p.name for p in PACKAGE.glob("*.py")}
    assert set(segment.PHYSICS_SOURCES) | SCHEDULER_SOURCES == files
    assert not set(segment.PHYSICS_SOURCES) & SCHEDULER_SOURCES


def test_physics_version_changes_with_a_physics_source_only(tmp_path, monkeypatch):
    """Editing a simulator source changes the physics version; editing the scheduler does not."""
    copy = tmp_path / "pbdata" / "generators" / "mpm"
    copy.mkdir(parents=True)
    for p in PACKAGE.glob("*.py"):
        (copy / p.name).write_bytes(p.read_bytes())
    (tmp_path / "pbdata" / "schema.py").write_bytes((PACKAGE.parents[1] / "schema.py").read_bytes())
    monkeypatch.setattr(segment, "__file__", str(copy / "segment.py"))
    before = segment.physics_version()
    assert before == _physics_of(PACKAGE)
    (copy / "collect.py").write_text((copy / "collect.py").read_text() + "\n# scheduler edit\n")
    assert segment.physics_version() == before
    (copy / "sim.py").write_text((copy / "sim.py").read_text() + "\n# physics edit\n")
    assert segment.physics_version() != before


def _physics_of(folder: Path) -> str:
    h = hashlib.sha256()
    for name in sorted(segment.PHYSICS_SOURCES):
        h.update(name.encode() + b"\0" + (folder / name).read_bytes())
    h.update(b"schema.py\0" + (folder.parents[1] / "schema.py").read_bytes())
    return f"mpm-phys-{h.hexdigest()[:16]}"


def test_legacy_stamp_is_the_digest_of_commit_617c5ba():
    """The legacy key is what that commit's ``collect.stamp()`` gave (every package source and the schema)."""
    names = _git("ls-tree", "--name-only", f"{LEGACY_COMMIT}:pbdata/generators/mpm/").stdout.decode().split()
    if not names:
        pytest.skip(f"commit {LEGACY_COMMIT} is not in this checkout's history")
    h = hashlib.sha256()
    for name in sorted(n for n in names if n.endswith(".py")):
        h.update(name.encode() + b"\0" + _legacy(f"pbdata/generators/mpm/{name}"))
    h.update(b"schema.py\0" + _legacy("pbdata/schema.py"))
    assert f"mpm-src-{h.hexdigest()[:16]}" == LEGACY_STAMP
    assert LEGACY_STAMP in collect.LEGACY_PHYSICS


def test_legacy_checkpoints_are_todays_physics():
    """The mapping names today's physics version, whose simulator sources are that commit's byte for byte."""
    assert collect.LEGACY_PHYSICS[LEGACY_STAMP] == segment.physics_version(), (
        "a physics source changed since the legacy checkpoints were made: they cannot continue "
        "(keep the mapping only while the physics is theirs)")
    for name in sorted(set(segment.PHYSICS_SOURCES) - {"segment.py"}):
        assert _legacy(f"pbdata/generators/mpm/{name}") == (PACKAGE / name).read_bytes(), name
    assert _legacy("pbdata/schema.py") == (PACKAGE.parents[1] / "schema.py").read_bytes()


# ------------------------------------------------------------------ the moved segment procedure
@pytest.fixture(scope="module")
def legacy_collect(tmp_path_factory):
    """That commit's ``collect`` module, imported beside today's package (it imports the same simulator)."""
    src = _legacy("pbdata/generators/mpm/collect.py")
    path = tmp_path_factory.mktemp("legacy") / "legacy_collect.py"
    path.write_bytes(src)
    spec = importlib.util.spec_from_file_location("legacy_collect", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["legacy_collect"] = mod
    spec.loader.exec_module(mod)
    yield mod
    del sys.modules["legacy_collect"]


class _StandInScene:
    """What a segment procedure asks of a scene, without a simulator: a surface that a scoop lowers
    where the bucket went, scans of it, and scoops that take a few lockstep steps."""

    dt = 1.0 / 240.0

    def __init__(self):
        self.grid = CropGrid()
        n = self.grid.world_cells
        yy, xx = np.mgrid[0:n, 0:n] * self.grid.world_cell_m
        self.height = 1.5 * np.exp(-((xx - 15.0) ** 2 + (yy - 15.0) ** 2) / 20.0)
        self.calls: list = []
        self.batch = types.SimpleNamespace(step_wall_s=None)

    def settle_proc(self):
        for _ in range(3):
            yield
        return {"settle_s": 3 * self.dt, "floor_force_ratio": 0.999, "speed_mps": 1e-3, "max_speed_mps": 2e-3}

    def world_map(self, grid):
        return self.height.astype(np.float32)

    def terrain(self):
        n = self.grid.world_cells
        idx = np.argwhere(self.height > 0.05)
        return np.column_stack([(idx[:, 1] + 0.5) * self.grid.world_cell_m, (idx[:, 0] + 0.5) * self.grid.world_cell_m,
                                self.height[idx[:, 0], idx[:, 1]]])[: n * n]

    def scan(self, transform, grid):
        self.calls.append(("scan", np.asarray(transform).round(9).tolist()))
        base = float(self.height.sum())
        h = np.full(CROP_SHAPE, base / self.height.size, np.float32) + np.float32(transform[0] * 1e-3)
        return h, np.ones(CROP_SHAPE, bool)

    def scoop_steps_bound(self, plan, world_map, grid):
        return 50

    def scoop_proc(self, plan, world_map, grid):
        self.calls.append(("scoop", plan.action().round(9).tolist()))
        for _ in range(4):
            yield
        c = np.asarray(plan.transform)[:2] / self.grid.world_cell_m  # (x, y, heading): the entry point
        iy, ix = int(np.clip(c[1], 0, self.height.shape[0] - 1)), int(np.clip(c[0], 0, self.height.shape[1] - 1))
        self.height[max(iy - 3, 0):iy + 3, max(ix - 3, 0):ix + 3] *= 0.9
        k = len(self.calls)
        return ScoopResult(valid=True, failure_reason="", bucket_volume_m3=0.1 + 1e-3 * k, peak_force_kn=20.0 + k,
                           peak_force_raw_kn=30.0 + k, boundary_flow_m3=0.01, failure_volume_m3=0.02,
                           hold_load_kg=150.0, hold_force_z_kn=1.5, hull_load_kg=160.0, drag_travel_m=1.2,
                           unloaded_m3=0.09, dynamic_count=20000 + k, boundary_motion_m=0.01, steps=4, solver_s=0.1,
                           wall_s=0.2, force_n=np.zeros((4, 3)), phase=np.zeros(4, np.int8))

    def snapshot(self):
        return {"height": self.height.copy()}

    def restore(self, snap):
        self.height = np.array(snap["height"])


def _run(proc):
    while True:
        try:
            next(proc)
        except StopIteration as done:
            return done.value


def _bar():
    return types.SimpleNamespace(set_postfix=lambda **kw: None, update=lambda n: None)


def _records(episode) -> list:
    return [({k: np.asarray(v).tolist() for k, v in r.values.items()}, {k: float(v) for k, v in r.hidden.items()})
            for r in episode.records]


@pytest.fixture
def cfg():
    c = config_for_scale("paper")
    return dataclasses.replace(c, segments=(SegmentSpec("mpm-test", "unit", 1625, "initial", 0, 3, 10.0),))


def test_segment_procedure_gives_the_legacy_records_call_for_call(legacy_collect, cfg):
    """Today's segment procedure and that commit's, from a fresh pile: the same scoops, scans and records."""
    old, new = _StandInScene(), _StandInScene()
    ep_old = _run(legacy_collect._segment_proc(cfg, 0, old, None, None, None, None, _bar(), {}))
    ep_new = _run(segment.segment_proc(cfg, 0, new, None))
    assert len(ep_new.records) == 3
    assert new.calls == old.calls
    assert _records(ep_new) == _records(ep_old)
    assert legacy_collect.HIDDEN_FIELDS == segment.HIDDEN_FIELDS


def test_resumed_segment_gives_the_legacy_records(legacy_collect, cfg):
    """Continuing from the checkpoint after scoop 1: today's procedure and that commit's agree."""
    payloads = []
    scene = _StandInScene()
    _run(segment.segment_proc(cfg, 0, scene, None, segment.SegmentHooks(checkpoint=lambda p: payloads.append(copy.deepcopy(p())))))
    after_one = payloads[1]  # [settled, scoop 1, scoop 2, scoop 3 (complete)]
    assert len(after_one["records"]) == 1 and after_one["physics_version"] == segment.physics_version()
    old, new = _StandInScene(), _StandInScene()
    ep_old = _run(legacy_collect._segment_proc(cfg, 0, old, None, copy.deepcopy(after_one), None, None, _bar(), {}))
    ep_new = _run(segment.segment_proc(cfg, 0, new, copy.deepcopy(after_one)))
    assert new.calls == old.calls
    assert _records(ep_new) == _records(ep_old)
