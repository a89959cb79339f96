"""Batched MPM scenes: several segments in one Newton model, stepped in lockstep (docs/mpm.md).

The default run checks the bookkeeping on one tiny two-scene batch (offsets, own frames, own
bucket colliders, per-scene floor force, masses and freezing); the slow test runs two smoke
scenes as a batch and each alone and compares their records within what chaotic granular
flow allows (the tolerances of the resume test in test_mpm.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pbdata.generators.mpm.config import SegmentSpec, config_for_scale, paper_segments
from pbdata.generators.mpm.scene import batch_offsets


def test_batch_offsets_put_scenes_in_disjoint_tiles():
    """Place scene 0 at the origin and every other scene in its own 30 m tile."""
    off = batch_offsets(8, 30.0)
    assert off.shape == (8, 3) and np.all(off[0] == 0) and np.all(off[:, 2] == 0)
    tiles = {(int(x // 30), int(y // 30)) for x, y, _ in off}
    assert len(tiles) == 8 and np.all(off[:, :2] % 30.0 == 0)
    with pytest.raises(ValueError, match="count must be >= 1, got 0"):
        batch_offsets(0, 30.0)


def test_batches_are_consecutive_segments_and_the_count_is_part_of_the_config():
    """Cut the paper collection into units of N consecutive segments; refuse N outside [1, 64]."""
    cfg = config_for_scale("paper")
    assert cfg.batches() == [(u,) for u in range(37)]
    eight = dataclasses.replace(cfg, scenes_per_batch=8)
    assert [len(b) for b in eight.batches()] == [8, 8, 8, 8, 5]
    assert sum(eight.batches(), ()) == tuple(range(len(paper_segments())))
    assert eight.to_dict()["scenes_per_batch"] == 8 and type(cfg).from_dict(eight.to_dict()) == eight
    with pytest.raises(ValueError, match="scenes_per_batch must be an integer in \\[1, 64\\], got 0"):
        dataclasses.replace(cfg, scenes_per_batch=0)


@pytest.fixture(scope="module")
def newton_ok():
    pytest.importorskip("newton")
    pytest.importorskip("warp")


def _two_scene_cfg():
    """The smoke scene as two one-scoop segments of different groups and piles (1850, 1700)."""
    cfg = config_for_scale("smoke")
    segs = (SegmentSpec("mpm-test", "unit", 1850, "initial", 0, 1, 2.8),
            SegmentSpec("mpm-test", "unit", 1700, "added", 1, 1, 2.8))
    return dataclasses.replace(cfg, segments=segs, scenes_per_batch=2)


def test_two_scenes_settle_in_one_model_each_on_its_own(newton_ok):
    """Settle two tiny piles in one model: each in its own tile and frame, its floor carrying its
    own M g, its bucket its own collider, its masses counted from its own particles; a frozen
    scene stays exactly still while the other steps."""
    from pbdata.generators.mpm.scene import DYNAMIC, INACTIVE
    from pbdata.generators.mpm.segment import _scene_spec, build_batch, scene_seed
    from pbdata.generators.mpm.sim import MpmScene

    cfg = _two_scene_cfg()
    batch = build_batch(cfg, [0, 1])
    a, b = batch.scenes
    assert batch.n == a.n + b.n and (a.begin, a.end, b.begin, b.end) == (0, a.n, a.n, a.n + b.n)
    assert np.array_equal(a.offset, [0, 0, 0]) and np.array_equal(b.offset, [30, 0, 0])
    assert a.bucket_collider != b.bucket_collider and a.ground_collider == b.ground_collider
    for s, u in zip(batch.scenes, (0, 1)):  # own frame: the lattice it was built from
        spec = cfg.segments[u]
        np.testing.assert_allclose(s.positions(), _scene_spec(cfg, spec, scene_seed(cfg.seed, spec)).positions_m,
                                   atol=1e-5)
    model_q = batch.state_0.particle_q.numpy()
    assert model_q[b.begin:b.end, 0].min() > 30.0 and model_q[a.begin:a.end, 0].max() < 30.0

    settled = batch.drive({k: s.settle_proc() for k, s in enumerate(batch.scenes)})
    settled_steps = batch.steps
    assert settled_steps == _steps_of(settled)  # lockstep: the batch stepped as long as its slowest scene
    # measured: 1.0011 and 1.0000 (1 + 1e-3 is the smoke scene alone too); floors mixed up would
    # read (m_a + m_b) / m_a and 0
    for k, s in enumerate(batch.scenes):
        assert abs(settled[k]["floor_force_ratio"] - 1.0) <= 0.01, (k, settled[k])
        assert settled[k]["speed_mps"] <= cfg.scene.settle_speed_mps
        assert np.all(s.positions()[:, 2] > -cfg.solver.voxel_m)
        assert np.all(np.abs(s.positions()[:, :2] - 15.0) < 0.5 * 2.8 + 0.5)  # stayed in its own task region

    # a bucket-frame box over the whole task region counts this scene's particles only
    for s in batch.scenes:
        s._pose = (np.array([15.0, 15.0, 5.0]), 0.0, 0.0)
        total, inside = s._box_mass(np.array([-3.0, -3.0, -6.0]), np.array([3.0, 3.0, 0.0]), mask=True)
        assert inside.all() and total == pytest.approx(s.n * s.particle_mass, rel=1e-4)  # float32 sum
        s._pose = MpmScene.PARK

    # freeze b, let a step: b does not move by a bit, a still does
    b.freeze()
    assert np.all(b.status == INACTIVE) and b.simulated_count == 0
    a.set_status(np.full(a.n, DYNAMIC, np.int8))
    qb = b.positions()

    def steps(n):
        for _ in range(n):
            yield

    batch.drive({0: steps(3)})
    assert np.array_equal(b.positions(), qb) and not b.velocities().any()
    assert a.velocities().any() and batch.steps == settled_steps + 3


def _steps_of(settled):
    return max(int(round(v["settle_s"] * 240)) for v in settled.values())


@pytest.mark.slow
def test_a_batch_of_two_smoke_scenes_gives_each_its_records_alone(newton_ok):
    """Run the two smoke segments (one scoop each here) alone, then as one batch of two: each
    scene's record matches its alone run in ids and drawn action exactly, and in load and surface
    within the resume test's tolerances (granular flow is chaotic: the batch's float positions and
    the solver's shared convergence test perturb it, as a restored checkpoint does)."""
    from pbdata.generators.mpm.collect import run_batch, run_segment

    cfg = config_for_scale("smoke")
    cfg = dataclasses.replace(cfg, segments=tuple(dataclasses.replace(s, scoop_count=1) for s in cfg.segments))
    alone = [run_segment(cfg, u).records[0] for u in (0, 1)]
    together = [ep.records[0] for ep in run_batch(dataclasses.replace(cfg, scenes_per_batch=2), [0, 1])]
    for a, b in zip(alone, together):
        for key in ("episode_id", "scoop_index", "material_group", "scene_seed", "collection", "valid"):
            assert a[key] == b[key], key
        assert a["valid"], a["failure_reason"]
        np.testing.assert_array_equal(a["action"][:6], b["action"][:6])  # the same rng draws
        np.testing.assert_allclose(a["action"][6:], b["action"][6:], atol=0.1)  # entry on a surface mm apart
        # measured (warp CPU): V 31.9 vs 34.3 L for the 1700 scene, equal for the 1850 one; a 1 % change
        # of the solver tolerance alone moved the 1700 scene's V by 0.8 L. A smoke load is ~40 grains of
        # 0.78 L and the drag stops on a load check every 25 ms, so a few grains either way is chaos
        V_grain_m3 = cfg.solver.particle_volume_l * 1e-3
        assert b["outcome"][0] == pytest.approx(a["outcome"][0], rel=0.05, abs=4 * V_grain_m3)
        for key, valid in (("pre_height_m", "pre_valid"), ("post_height_m", "post_valid")):
            # measured: pre-scans equal to 6 um (the settled piles); post-scans 6.0 and 1.4 mm apart on
            # average, 5.4 % and 1.6 % of cells beyond 3 cm (the 1 % tolerance change: 7.9 mm, 9.2 %)
            both = a[valid] & b[valid]
            err = np.abs(a[key] - b[key])[both]
            assert np.mean(err) < 0.02 and np.mean(err > 0.03) < 0.25, (a["episode_id"], key, err.mean())
