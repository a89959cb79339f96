"""MiniSlope scoop physics (``physics.py``): invariants, determinism and the outcomes' response."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pbdata.generators.minislope import (
    QUANTUM_M,
    Action,
    MiniSlopeConfig,
    World,
    make_world,
    sample_action,
    scoop,
)
from pbdata.generators.minislope.relax import max_excess_m
from pbdata.generators.minislope.world import Material

CFG = MiniSlopeConfig()
HALF_LOOSE = dataclasses.replace(CFG, material=dataclasses.replace(CFG.material, loosened_mean=(0.5, 0.5)))
"""Half-loosened ground: in fully loosened ground (a reworked-fill world) cohesion no longer sets R."""


def _episode(world: World, seed: int, n: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        action = sample_action(world, CFG, rng)
        before = world.volume_m3()
        result = scoop(world, action, CFG, rng)
        yield before, result


def test_action_validation_names_field_and_value():
    """Reject out-of-range actions with the field, its interval and the bad value."""
    with pytest.raises(ValueError, match=r"depth_m must be in \(0, 1.2\], got 3.0"):
        Action(15.0, 15.0, 0.0, 2.0, 3.0, 1.0, 30.0)
    with pytest.raises(ValueError, match=r"curl_deg must be in \[0, 60\]"):
        Action(15.0, 15.0, 0.0, 2.0, 0.5, 1.0, 61.0)


def test_scoop_conserves_volume(worlds):
    """World volume before = after + bucket volume + volume that left the world (1e-9 relative)."""
    for i, base in enumerate(worlds):
        world = base.copy()
        for before, res in _episode(world, 100 + i, 12):
            after = world.volume_m3()
            led = res.ledger
            assert led.bucket_m3 == pytest.approx(led.cut_m3 + led.captured_m3 - led.spilled_m3, abs=1e-12)
            assert abs(before - after - led.bucket_m3 - led.left_world_m3) <= 1e-9 * abs(before)
            # V is the payload in loose measure: between the bank volume and the bank volume fully swollen
            assert led.bucket_m3 - 1e-12 <= res.bucket_volume_true_m3 <= world.material.swell * led.bucket_m3 + 1e-12


def test_relaxation_leaves_no_supercritical_slope(worlds):
    """After every scoop no edge with movable material exceeds the critical drop by more than tol."""
    tol = CFG.relax.tol_m
    for i, base in enumerate(worlds):
        w = base.copy()
        assert max_excess_m(w.height_m, w.support_m, w.material.repose_deg, w.cell_size_m) <= tol + 2 * QUANTUM_M
        for _, res in _episode(w, 200 + i, 8):
            assert res.relax.converged
            assert max_excess_m(w.height_m, w.support_m, w.material.repose_deg, w.cell_size_m) <= tol + 2 * QUANTUM_M


def test_support_is_never_cut_below_and_never_moves(worlds):
    """Heights stay on or above the support, which is never changed by scoops."""
    for i, base in enumerate(worlds):
        w = base.copy()
        support = w.support_m.copy()
        results = [res for _, res in _episode(w, 300 + i, 15)]
        assert np.array_equal(w.support_m, support)
        assert np.all(w.height_m >= w.support_m)
        assert any(res.ledger.cut_m3 > 0 for res in results)


def test_scoop_is_deterministic_given_world_action_and_rng(worlds):
    """Same world copy, action and rng state give bit-identical heights and outcomes."""
    base = worlds[0]
    action = sample_action(base, CFG, np.random.default_rng(5))
    runs = []
    for _ in range(2):
        w = base.copy()
        res = scoop(w, action, CFG, np.random.default_rng(9))
        runs.append((w.height_m.copy(), w.loosened.copy(), res.outcome, res.outcome_true))
    for a, b in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(a, b)
    w1 = make_world(CFG, np.random.default_rng(11))
    w2 = make_world(CFG, np.random.default_rng(11))
    for name in ("height_m", "support_m", "loosened"):
        assert np.array_equal(getattr(w1, name), getattr(w2, name))
    assert w1.material == w2.material


def test_measurement_noise_only_on_volume_and_force(worlds):
    """V and F carry multiplicative noise within the clip; q and R are the simulated values."""
    w = worlds[1].copy()
    ms = CFG.measure
    for _, res in _episode(w, 400, 10):
        v, f = res.outcome[:2]
        vt, ft = res.outcome_true[:2]
        assert abs(v - vt) <= ms.volume_noise_rel * ms.noise_clip_sigma * vt + 1e-12
        assert abs(f - ft) <= ms.force_noise_rel * ms.noise_clip_sigma * ft + 1e-12
        assert np.array_equal(res.outcome[2:], res.outcome_true[2:])


def _outcome(base: World, action: Action, support_depth: float | None = None, **material) -> np.ndarray:
    m = dataclasses.replace(base.material, **material)
    w = make_world(HALF_LOOSE, np.random.default_rng(7), geometry=base.geometry, material=m,
                   support_depth_mean_m=support_depth)
    return scoop(w, action, HALF_LOOSE, np.random.default_rng(0)).outcome_true


def test_outcomes_move_with_each_hidden_parameter():
    """At fixed geometry, fields and action, r = [V, F, q, R] responds to every hidden parameter."""
    base = make_world(HALF_LOOSE, np.random.default_rng(7), geometry="heap",
                      material=Material(repose_deg=33.0, cohesion_kpa=0.7, cutting_kpa=100.0, density_kg_m3=1500.0))
    g = base.geometry
    action = Action(g.center_x_m - 4.0, g.center_y_m, 0.0, 3.0, 0.6, 1.5, 30.0)
    lo, hi = _outcome(base, action, cutting_kpa=50.0), _outcome(base, action, cutting_kpa=150.0)
    assert hi[1] > lo[1] + 10.0  # F rises with cutting resistance
    lo, hi = _outcome(base, action, density_kg_m3=1400.0), _outcome(base, action, density_kg_m3=1850.0)
    assert hi[1] > lo[1]  # F rises with load weight
    lo, hi = _outcome(base, action, cohesion_kpa=0.3), _outcome(base, action, cohesion_kpa=3.0)
    assert lo[3] > hi[3]  # R falls with cohesion (taller faces stand)
    lo, hi = _outcome(base, action, repose_deg=30.0), _outcome(base, action, repose_deg=40.0)
    assert lo[2] > hi[2]  # q falls as steeper slopes stand
    lo, hi = _outcome(base, action, support_depth=0.3), _outcome(base, action, support_depth=0.7)
    assert hi[0] > lo[0] + 0.05  # V rises when the hard layer lies deeper
