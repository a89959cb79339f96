"""MiniSlope hidden state: each mechanism isolated on a hand-built world (docs/minislope.md, "Hidden state").

Every test changes one hidden quantity at fixed visible heights and action, and checks the
direction the physics says the outcome must move, plus exact volume bookkeeping.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pbdata.generators.minislope import Action, MiniSlopeConfig, World, crop_observation, make_world, scoop
from pbdata.generators.minislope import physics as P
from pbdata.generators.minislope.sensing import ScanWindow
from pbdata.generators.minislope.world import Material, label_pockets, smooth_field

CFG = MiniSlopeConfig()
N, CELL = 120, 0.25
MAT = Material(repose_deg=35.0, cohesion_kpa=1.0, cutting_kpa=100.0, density_kg_m3=1600.0, swell=1.25)
# a straight cut along +x through flat ground 2 m above deep support
ACTION = Action(entry_x_m=12.0, entry_y_m=15.0, heading_rad=0.0, travel_m=3.0, depth_m=0.6, speed_mps=1.5,
                curl_deg=20.0)


def _flat(material: Material = MAT, **fields) -> World:
    height = np.full((N, N), 2.0)
    return World(height, np.zeros((N, N)), np.zeros((N, N)), material, CELL, 0.0, None, **fields)


def _run(world: World, action: Action = ACTION):
    before = world.volume_m3()
    res = scoop(world, action, CFG, np.random.default_rng(0))
    led = res.ledger
    # exact bookkeeping whatever mechanism acted
    assert abs(before - world.volume_m3() - led.bucket_m3 - led.left_world_m3) <= 1e-9 * before
    return res


def test_raising_cutting_resistance_lowers_volume_and_lifts_the_lip():
    """Force-limited penetration: stiffer ground lets the lip cut less deep at the breakout limit."""
    soft = _run(_flat(cutting_kpa=np.full((N, N), 30.0)))
    stiff = _run(_flat(cutting_kpa=np.full((N, N), 400.0)))
    assert soft.ledger.max_lift_m == 0.0  # 30 kPa x 0.8 m2 x 1.45 + the load < 70 kN: the cut is geometric
    assert stiff.ledger.max_lift_m > 0.2
    assert stiff.bucket_volume_true_m3 < 0.6 * soft.bucket_volume_true_m3
    # the peak keeps measuring stiffness above the limit (relief-valve overshoot)
    assert stiff.peak_force_true_kn > CFG.bucket.breakout_force_kn > soft.peak_force_true_kn


def test_denser_ground_weighs_more_and_leaves_less_force_for_cutting():
    """Load weight counts against the breakout limit: at the limit a denser load means a shallower cut."""
    k = np.full((N, N), 250.0)
    light = _run(_flat(dataclasses.replace(MAT, density_kg_m3=1400.0), cutting_kpa=k))
    heavy = _run(_flat(dataclasses.replace(MAT, density_kg_m3=1850.0), cutting_kpa=k))
    assert heavy.ledger.max_lift_m > light.ledger.max_lift_m
    assert heavy.ledger.cut_m3 < light.ledger.cut_m3


def test_bucket_capacity_is_set_by_repose_and_cohesion():
    """A long deep cut overfills the bucket; what stays is the heaped capacity, higher for a steeper,
    more cohesive material."""
    long_cut = dataclasses.replace(ACTION, travel_m=5.0, depth_m=0.9, curl_deg=0.0)
    k = np.full((N, N), 30.0)
    loose = _run(_flat(dataclasses.replace(MAT, repose_deg=30.0), cutting_kpa=k, cohesion_kpa=np.full((N, N), 0.2)),
                 long_cut)
    sticky = _run(_flat(dataclasses.replace(MAT, repose_deg=40.0), cutting_kpa=k, cohesion_kpa=np.full((N, N), 3.0)),
                  long_cut)
    assert loose.ledger.spilled_m3 > 0.0 and sticky.ledger.spilled_m3 > 0.0
    assert loose.bucket_volume_true_m3 == pytest.approx(loose.ledger.capacity_m3)
    assert sticky.bucket_volume_true_m3 == pytest.approx(sticky.ledger.capacity_m3)
    assert sticky.ledger.capacity_m3 > loose.ledger.capacity_m3 + 0.2


def test_cutting_a_pocket_moves_material_from_outside_the_crop():
    """Connectivity: a loose pocket that reaches beyond the crop runs into the trench when the cut opens
    it; the same world without the pocket moves nothing from there."""
    pocket = np.zeros((N, N))
    # a band 1 m wide along -y from the sweep's end (x 14.5-15.5 m) to y = 11 m, outside the 5 x 5 m crop
    pocket[int(11.0 / CELL):int(15.5 / CELL), int(14.5 / CELL):int(15.5 / CELL)] = 0.2
    with_pocket = _run(_flat(pocket_m=pocket.copy()))
    without = _run(_flat())
    assert with_pocket.ledger.pocket_m3 > 0.3
    assert without.ledger.pocket_m3 == 0.0
    assert with_pocket.failure_volume_m3 > without.failure_volume_m3 + 0.3  # R
    assert with_pocket.ledger.q_footprint_m3 > without.ledger.q_footprint_m3 + 0.2  # q: inflow into the cut
    assert with_pocket.ledger.q_crop_m3 > 0.0  # part of it came from outside the crop


def test_a_pocket_runs_once():
    """A pocket that has run is spent: cutting next to it again moves nothing from it."""
    pocket = np.zeros((N, N))
    pocket[int(11.0 / CELL):int(15.5 / CELL), int(14.5 / CELL):int(15.5 / CELL)] = 0.2
    w = _flat(pocket_m=pocket)
    first = _run(w)
    again = _run(w, dataclasses.replace(ACTION, entry_y_m=14.0))
    assert first.ledger.pocket_m3 > 0.3 and again.ledger.pocket_m3 == 0.0


def test_loosened_ground_looks_the_same_but_cuts_deeper_and_slumps():
    """Disturbed ground is invisible in the height map, cuts at a fraction of the resistance and stands
    at a lower repose angle next to the cut."""
    k = np.full((N, N), 300.0)
    firm, loose = _flat(cutting_kpa=k.copy()), _flat(cutting_kpa=k.copy())
    loose.loosened[:, :] = 1.0
    window = ScanWindow.full(30.0)
    view = [crop_observation(w.height_m, window, ACTION.entry_x_m, ACTION.entry_y_m, ACTION.heading_rad,
                             CFG.sensing, CELL) for w in (firm, loose)]
    np.testing.assert_array_equal(view[0][0], view[1][0])  # identical current view
    a, b = _run(firm), _run(loose)
    assert b.ledger.cut_m3 > 1.3 * a.ledger.cut_m3
    # already loose, it has already swollen: less payload per bank volume than firm ground
    assert b.bucket_volume_true_m3 / b.ledger.bucket_m3 < a.bucket_volume_true_m3 / a.ledger.bucket_m3 - 0.15
    # the walls of a cut in loose ground slump on into it: material from beside the footprint moves in
    no_slump = dataclasses.replace(CFG, material=dataclasses.replace(CFG.material, loose_repose_drop_deg=0.0))
    c = _flat(cutting_kpa=k.copy())
    c.loosened[:, :] = 1.0
    flat_walls = scoop(c, ACTION, no_slump, np.random.default_rng(0))
    assert b.ledger.q_footprint_m3 > 1.2 * flat_walls.ledger.q_footprint_m3 > 0.0


def test_material_fields_vary_in_space_and_persist_over_metres():
    """Cutting resistance is a field: it varies across a world, and what a scoop meets predicts what a
    scoop 3 m away meets (log-resistance correlation over many worlds)."""
    near, far = [], []
    for seed in range(12):
        w = make_world(CFG, np.random.default_rng(seed), geometry="heap")
        lk = np.log(w.cutting_kpa)
        assert lk.std() > 0.02  # not one scalar per world
        step = int(3.0 / CELL)
        near.append(np.corrcoef(lk[:, :-step].ravel(), lk[:, step:].ravel())[0, 1])
        far.append(np.corrcoef(lk[:, : N // 4].ravel(), lk[:, -N // 4 :].ravel())[0, 1])
    assert np.mean(near) > 0.7
    assert np.mean(near) > np.mean(far) + 0.3


def test_worlds_of_one_geometry_share_their_surface_not_their_hidden_state():
    """Matched variants: same visible heights (settled with the neutral material), different fields."""
    a = make_world(CFG, np.random.default_rng(1), geometry="ridge")
    b = make_world(CFG, np.random.default_rng(2), geometry=a.geometry)
    np.testing.assert_array_equal(a.height_m, b.height_m)
    for name in ("support_m", "loosened", "cutting_kpa", "cohesion_kpa"):
        assert not np.array_equal(getattr(a, name), getattr(b, name)), name


def test_pocket_labels_link_touching_cells():
    """Pockets are 8-connected components: a diagonal touch links, a one-cell gap separates."""
    p = np.zeros((6, 6))
    p[0, 0] = p[1, 1] = 0.1
    p[4, 4] = 0.1
    lab = label_pockets(p)
    assert lab[0, 0] == lab[1, 1] != lab[4, 4] and lab[4, 4] > 0 and lab[3, 3] == 0
    assert lab.dtype == np.int32


def test_backfill_hides_a_trench_but_leaves_loose_ground():
    """A backfilled trench looks nearly untouched, and the fill is loosened (hidden)."""
    w = _flat(cutting_kpa=np.full((N, N), 30.0))  # soft ground: the full commanded depth
    grade = w.height_m.copy()
    res = _run(w)
    dug = np.abs(w.height_m - 2.0)[res.footprint].mean()
    P.backfill(w, grade, res.ledger.bucket_m3, CFG)
    assert dug > 0.3
    assert np.abs(w.height_m - 2.0)[res.footprint].mean() < 0.25 * dug  # what is left: the spill heaped at the lip
    assert (w.loosened[res.footprint] == 1.0).all()
    assert w.volume_m3() == pytest.approx(2.0 * N * N * CELL**2, abs=1e-6)


def test_smooth_field_is_unit_normal():
    f = smooth_field(np.random.default_rng(0), 64, CELL, 2.0)
    assert abs(f.mean()) < 1e-12 and f.std() == pytest.approx(1.0)
