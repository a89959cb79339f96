"""Newton/MPM generator: physical invariants on tiny scenes, failure records, hidden state, smoke store.

Newton runs on warp's CPU device here; the first run compiles kernels into .warp_cache/
(about a minute), later runs load them. Tests that simulate whole scoops are marked slow.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import subprocess
import sys

import numpy as np
import pytest

from pbdata.generators.mpm.config import (
    ControllerConfig,
    SceneConfig,
    SegmentSpec,
    config_for_scale,
    paper_segments,
)
from pbdata.generators.mpm.controller import CONTROLLER_NAMES, CONTROLLER_VISIBLE, TARGET_LOAD_INDEX
from pbdata.generators.mpm.materials import GROUPS, REFERENCE_DENSITIES, mu_from_angle
from pbdata.generators.mpm.scene import crop_scan, draw_heaps, lattice, pile_height


def test_import_pbdata_does_not_import_newton_or_warp():
    """Import pbdata and the mpm generator without loading newton or warp."""
    code = ("import sys, pbdata, pbdata.generators.mpm, pbdata.generators.mpm.collect; "
            "print(any(m.split('.')[0] in ('newton', 'warp') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_paper_collection_has_the_papers_counts():
    """Plan 338 scoops in 37 segments, 35 scene groups, two waves, 15 m source only in 1400."""
    segs = paper_segments()
    assert len(segs) == 37
    assert sum(s.scoop_count for s in segs) == 338
    assert len({(s.source, s.scene_index) for s in segs}) == 35
    assert {s.collection for s in segs} == {"initial", "added"}
    assert {s.material_group for s in segs if s.source == "mpm-15m"} == {1400}
    assert {s.material_group for s in segs} == set(REFERENCE_DENSITIES)
    assert {s.task_side_m for s in segs} == {10.0, 15.0}
    for key in {(s.source, s.scene_index) for s in segs}:  # a shared pile never mixes materials
        assert len({s.material_group for s in segs if (s.source, s.scene_index) == key}) == 1


def test_material_groups_co_vary_and_map_friction():
    """Order the seven groups by density with friction and stiffness rising, Poisson ratio falling."""
    mats = [GROUPS[g] for g in REFERENCE_DENSITIES]
    for a, b in zip(mats, mats[1:]):
        assert a.density_kg_m3 < b.density_kg_m3 and a.friction_deg < b.friction_deg
        assert a.young_modulus_pa < b.young_modulus_pa and a.poisson_ratio > b.poisson_ratio
    assert mu_from_angle(34.0) == pytest.approx(0.648, abs=1e-3)


def test_config_round_trips_and_rejects_bad_values():
    """Rebuild the config from its dict; name the field and value of a bad setting."""
    cfg = config_for_scale("smoke")
    assert type(cfg).from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="depth_m"):
        ControllerConfig(depth_m=(0.5, 0.1))
    with pytest.raises(ValueError, match="unknown keys"):
        type(cfg).from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        config_for_scale("smoke", seed=-1)


def test_lattice_fills_the_pile_at_the_reference_particle_volume():
    """Tile the pile with particle cubes of 0.7787 L within one layer of its volume."""
    cfg = config_for_scale("smoke")
    rng = np.random.default_rng(0)
    heaps = draw_heaps(rng, 3.6, cfg.scene, 30.0)
    s = cfg.solver.spacing_m
    q = lattice(heaps, 3.6, s)
    assert s**3 == pytest.approx(0.7787e-3)
    x = 15.0 - 1.8 + (np.arange(int(3.6 / s)) + 0.5) * s
    gx, gy = np.meshgrid(x, x, indexing="ij")
    volume = pile_height(heaps, gx, gy).sum() * s * s
    assert len(q) * s**3 == pytest.approx(volume, rel=0.1)
    h, valid = crop_scan(q, 0.5 * s, np.array([15.0, 15.0, 0.0]), 3.6)
    assert h.shape == (33, 25) and valid.any() and np.nanmax(h) <= max(hp.height_m for hp in heaps) + s


def test_controller_marks_only_the_target_load_invisible():
    """Hide exactly the density-derived target load among the 24 controller parameters."""
    assert len(CONTROLLER_NAMES) == 24 and CONTROLLER_NAMES[TARGET_LOAD_INDEX] == "target_load_kn"
    assert CONTROLLER_VISIBLE.sum() == 23 and not CONTROLLER_VISIBLE[TARGET_LOAD_INDEX]


# ----------------------------------------------------------------- Newton on CPU
def _tiny_cfg(**controller):
    """The smoke scene (one 0.5 m heap of ~800 particles, rigid-plastic) as a one-scoop segment."""
    cfg = config_for_scale("smoke")
    scene = cfg.scene
    seg = SegmentSpec("mpm-test", "unit", 1850, "initial", 0, 1, 2.8)
    ctrl = dataclasses.replace(cfg.controller, **controller) if controller else cfg.controller
    return dataclasses.replace(cfg, scene=scene, controller=ctrl, segments=(seg,))


@pytest.fixture(scope="module")
def newton_ok():
    pytest.importorskip("newton")
    pytest.importorskip("warp")


# The tiny scene settling to M g (floor force, speeds, above the floor) is checked in
# test_mpm_batch.py::test_two_scenes_settle_in_one_model_each_on_its_own, as scene 0 of a batch.


@pytest.fixture(scope="module")
def scooped(newton_ok):
    """One complete scoop on the tiny scene (shared by the slow tests below)."""
    from pbdata.generators.mpm.controller import draw_scoop
    from pbdata.generators.mpm.segment import build_scene, scene_seed
    from pbdata.schema import CropGrid

    cfg = _tiny_cfg()
    spec = cfg.segments[0]
    scene = build_scene(cfg, spec, scene_seed(0, spec))
    scene.settle()
    n0 = scene.n
    rng = np.random.default_rng(1)
    wm = scene.world_map()
    sp = draw_scoop(rng, wm, CropGrid().world_cell_m, 0.0, (15.0, 15.0), 2.8, 1850.0, cfg.controller)
    res = scene.scoop(sp, wm)
    return cfg, scene, res, n0


@pytest.mark.slow
def test_lifted_load_matches_vertical_force(scooped):
    """Match the counted load of the lifted, held bucket to its vertical force / g within 10 %."""
    _cfg, _scene, res, _n0 = scooped
    assert res.valid, res.failure_reason
    assert res.hold_load_kg > 20.0  # tiny scene: ~50 kg
    assert res.hold_force_z_kn * 1000.0 / 9.81 == pytest.approx(res.hold_load_kg, rel=0.10)
    assert res.bucket_volume_m3 == pytest.approx(res.hold_load_kg / 1850.0)


@pytest.mark.slow
def test_scoop_conserves_particles(scooped):
    """Keep every particle: in the scene above the floor, or unloaded from the bucket."""
    from pbdata.generators.mpm.scene import REMOVED

    cfg, scene, res, n0 = scooped
    q = scene.positions()
    assert q.shape[0] == n0 and np.all(np.isfinite(q))
    removed = scene.status == REMOVED
    assert removed.sum() * scene.particle_mass / 1850.0 == pytest.approx(res.unloaded_m3)
    assert np.all(q[~removed, 2] > -cfg.solver.voxel_m)
    assert res.unloaded_m3 > 0.0 and math.isfinite(res.peak_force_kn) and res.peak_force_kn > 0.0
    assert res.peak_force_raw_kn >= res.peak_force_kn


@pytest.mark.slow
def test_forced_failure_is_stored_invalid_with_nan_outcomes(newton_ok):
    """Store a scoop whose retreat aborts as invalid, with its reason and NaN outcomes."""
    from pbdata.generators.mpm.collect import run_segment

    cfg = _tiny_cfg(retreat_force_limit_kn=0.0)
    ep = run_segment(cfg, 0)
    r = ep.records[0]
    assert not r["valid"] and r["failure_reason"] == "incomplete_retreat"
    assert np.all(np.isnan(r["outcome"])) and r["outcome_measured"].all()
    assert r["pre_valid"].any()


@pytest.mark.slow
def test_smoke_collection_validates_and_hides_the_target(newton_ok, tmp_path):
    """Write the smoke collection; validate it; keep the target load and materials out of model inputs."""
    from pbdata import generate
    from pbdata.dataset import TransitionView
    from pbdata.generators.mpm import plan

    p = plan("smoke", seed=0, progress=False)
    store = generate.run(p, tmp_path / "mpm.zarr", progress=False)
    assert store.validate() == []
    idx = store.index()
    assert store.n_episodes == 2 and set(idx["collection"]) == {"initial", "added"}
    assert set(idx["material_group"]) == {1700, 1850}
    target = store.read_hidden("target_load_kn")
    assert np.all(target > 0)
    assert np.allclose(store.read("controller")[:, TARGET_LOAD_INDEX], target, rtol=1e-6)
    view = TransitionView(store, records=np.arange(store.n_records), window="recent")
    if len(view):
        batch = view.batch(np.arange(len(view)))
        assert np.all(batch["controller"][:, TARGET_LOAD_INDEX] == 0)
        assert np.all(batch["hist_controller"][..., TARGET_LOAD_INDEX] == 0)
        inputs = np.concatenate([np.ravel(v) for k, v in batch.items() if not k.startswith("target")
                                 and np.asarray(v).dtype.kind == "f"])
        for name in ("target_load_kn", "density_kg_m3", "friction_mu", "young_modulus_pa"):
            for value in store.read_hidden(name):
                assert not np.any(np.isclose(inputs, value, rtol=1e-6, atol=0)), name


def test_scene_config_rejects_bad_tolerance():
    """Name settle_force_tol and its value when it is out of range."""
    with pytest.raises(ValueError, match="settle_force_tol"):
        SceneConfig(settle_force_tol=0.0)


@pytest.mark.slow
def test_active_region_holds_the_shell_still(newton_ok):
    """Keep kinematic-ring particles at rest and inactive ones untouched during a scoop."""
    from pbdata.generators.mpm.config import ActiveConfig
    from pbdata.generators.mpm.controller import draw_scoop
    from pbdata.generators.mpm.scene import DYNAMIC, INACTIVE, KINEMATIC
    from pbdata.generators.mpm.segment import build_scene, scene_seed
    from pbdata.schema import CropGrid

    cfg = dataclasses.replace(_tiny_cfg(), active=ActiveConfig(margin_m=0.2, shell_m=0.2, watch_m=0.15))
    spec = cfg.segments[0]
    scene = build_scene(cfg, spec, scene_seed(0, spec))
    scene.settle()
    wm = scene.world_map()
    sp = draw_scoop(np.random.default_rng(1), wm, CropGrid().world_cell_m, 0.0, (15.0, 15.0), 2.8, 1850.0,
                    cfg.controller)
    q0 = scene.positions()
    res = scene.scoop(sp, wm)
    moved = np.linalg.norm(scene.positions() - q0, axis=1)
    st = scene.status
    assert res.valid and (st == KINEMATIC).any() and (st == INACTIVE).any()
    assert moved[st == KINEMATIC].max() < 1e-3
    assert moved[st == INACTIVE].max() == 0.0
    assert moved[st == DYNAMIC].max() > 0.1
    assert res.boundary_motion_m > 0.05  # a 0.2 m margin is too small, and the diagnostic says so


@pytest.mark.slow
def test_killed_segment_continues_from_its_scoop_checkpoint(newton_ok, tmp_path):
    """Kill a two-scoop segment in scoop 1, then in scoop 2; each rerun continues from the last
    checkpoint (settled pile, then after scoop 1) and the last one runs only scoop 2.

    Each restored scene is the saved pile with the saved rng state; only the solver's warm
    starts restart cold, so the scoops match the uninterrupted run in their actions exactly and
    in load and surface, not grain by grain.
    """
    from pbdata.generators.mpm.collect import run_segment

    cfg = _tiny_cfg()
    cfg = dataclasses.replace(cfg, segments=(dataclasses.replace(cfg.segments[0], scoop_count=2),))
    whole = run_segment(cfg, 0).records

    def kill_after_first(info):
        if info["scoop_index"] == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_segment(cfg, 0, unit_dir=tmp_path, on_scoop=kill_after_first)
    with open(tmp_path / "segment-0000.pkl", "rb") as f:  # the settled pile, no scoop yet
        assert pickle.load(f)["records"] == []
    seen = []

    def kill_in_second(info):
        seen.append(info["scoop_index"])
        if info["scoop_index"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # now kill once the checkpoint of scoop 1 is written
        run_segment(cfg, 0, unit_dir=tmp_path, on_scoop=kill_in_second)
    assert seen == [1, 2] and (tmp_path / "segment-0000.pkl").exists()
    seen.clear()
    resumed = run_segment(cfg, 0, unit_dir=tmp_path, on_scoop=lambda i: seen.append(i["scoop_index"])).records
    assert seen == [2]  # scoop 1 was not simulated again
    np.testing.assert_array_equal(resumed[0]["pre_height_m"], whole[0]["pre_height_m"])  # the settled pile
    for i in range(2):  # both scoops ran from a restored scene
        # rng state restored: the drawn action parameters are equal; the entry point (x, y) sits
        # on the surface the previous scoop left, which differs by a few mm (4 mm measured)
        np.testing.assert_array_equal(resumed[i]["action"][:6], whole[i]["action"][:6])
        np.testing.assert_allclose(resumed[i]["action"][6:], whole[i]["action"][6:], atol=0.1)
        assert resumed[i]["outcome"][0] == pytest.approx(whole[i]["outcome"][0], rel=0.05, abs=2e-3)
        # single grains at the trench rim may land elsewhere (granular flow is chaotic under any
        # perturbation, GPU atomics included): the same surface, not the same grains
        for key, valid in (("pre_height_m", "pre_valid"), ("post_height_m", "post_valid")):
            a, b = resumed[i][key], whole[i][key]
            both = resumed[i][valid] & whole[i][valid]
            # measured on the CPU smoke scene: mean 9.7 mm after a restored settle; cells off by
            # more than 3 cm (one grain is 9 cm): 2.6 % and 12.7 % of those seen, in two runs
            assert np.mean(np.abs(a - b)[both]) < 0.02, (i, key)
            assert np.mean(np.abs(a - b)[both] > 0.03) < 0.25, (i, key)


def test_profile_slope_recovers_a_lattice_cones_flank():
    """Fit the flank of 0.8 m lattice cones at 26-52 deg to within 2.5 deg (no solver involved)."""
    from pbdata.generators.mpm.calibrate import profile_slope_deg
    from pbdata.generators.mpm.scene import Heap

    for deg in (26.0, 35.0, 43.0, 52.0):
        q = lattice([Heap(15.0, 15.0, 0.8, math.tan(math.radians(deg)), 0.0)], 3.0, 0.092)
        fitted, peak = profile_slope_deg(q, 0.046, 0.092)
        assert fitted == pytest.approx(deg, abs=2.5)
        assert peak == pytest.approx(0.8, abs=0.1)


@pytest.mark.slow
def test_cohesionless_heap_stands_at_its_angle_only_with_a_higher_mu(newton_ok):
    """The repose check as measured (docs/mpm.md): a 30 deg cohesionless cone built at 30 deg
    slumps under the Mohr-Coulomb mu (0.566) and stands at mu = 1.3; the cohesive 1850 group
    (39 deg, 600 Pa) stands at 31 deg."""
    from pbdata.generators.mpm.calibrate import repose_angle

    rule = repose_angle(1400, steepness=1.0, height_m=0.6)
    assert rule["friction_mu"] == pytest.approx(0.566, abs=1e-3)
    assert rule["peak_loss"] > 0.2 and rule["rest_deg"] < rule["built_deg"] - 5.0
    high = repose_angle(1400, steepness=1.0, height_m=0.6, mu=1.3)
    assert high["peak_loss"] < 0.05
    cohesive = repose_angle(1850, steepness=0.85, height_m=0.6)
    assert cohesive["peak_loss"] < 0.02 and cohesive["rest_deg"] == pytest.approx(cohesive["built_deg"], abs=1.0)
