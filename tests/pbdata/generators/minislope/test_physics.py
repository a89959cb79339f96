"""MiniSlope physics, relaxation kernel, world and sensing: invariants and determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pbdata.generators.minislope import (
    QUANTUM_M,
    Action,
    MiniSlopeConfig,
    ScanWindow,
    World,
    crop_observation,
    crop_points,
    crop_support_mask,
    crop_to_world_cells,
    hidden_params,
    make_world,
    sample_action,
    scoop,
    world_to_crop_index,
)
from pbdata.generators.minislope.relax import RelaxStats, max_excess_m, relax, relax_batch, relax_numpy_reference
from pbdata.generators.minislope.world import Material

CFG = MiniSlopeConfig()


@pytest.fixture(scope="module")
def worlds() -> list[World]:
    return [make_world(CFG, np.random.default_rng(seed), geometry=kind)
            for seed, kind in enumerate(("heap", "ramp", "ridge", "face"))]


def _episode(world: World, seed: int, n: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        action = sample_action(world, CFG, rng)
        before = world.volume_m3()
        result = scoop(world, action, CFG, rng)
        yield before, result


def test_config_round_trip_and_unknown_keys():
    """Round-trip the config through a dict; reject unknown keys and bad values with named messages."""
    d = CFG.to_dict()
    assert MiniSlopeConfig.from_dict(d) == CFG
    d["bucket"]["width_m"] = 1.2
    assert MiniSlopeConfig.from_dict(d).bucket.width_m == 1.2
    with pytest.raises(ValueError, match="unknown keys"):
        MiniSlopeConfig.from_dict({"bucket": {"widht_m": 1.2}})
    with pytest.raises(ValueError, match="unknown keys"):
        MiniSlopeConfig.from_dict({"bukket": {}})
    with pytest.raises(ValueError, match=r"flux_gain must be in \(0, 1\], got 2"):
        MiniSlopeConfig.from_dict({"relax": {"flux_gain": 2.0}})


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


def test_numba_kernel_equals_numpy_reference(worlds):
    """The compiled relaxation equals the plain-numpy reference bit for bit (box and full-grid starts)."""
    rng = np.random.default_rng(0)
    w = worlds[3]
    # a relaxed world with a disturbed patch: a deep cut and a dumped mound inside a box
    cases = []
    h = w.height_m.copy()
    h[50:58, 44:60] = np.maximum(h[50:58, 44:60] - 0.6, w.support_m[50:58, 44:60])
    h[60:63, 52:55] += 0.8
    cases.append((h, w.support_m, w.material.repose_deg, (49, 64, 43, 61)))
    # a rough random field over the whole grid, including the open boundary
    h = rng.random((40, 40)) * 2.0
    cases.append((h, h - rng.random((40, 40)) * 0.7, 33.0, None))
    # the same kind of field started from a small box: the avalanche outgrows the kernel's region
    h = rng.random((40, 40)) * 2.0
    cases.append((h, h - rng.random((40, 40)) * 0.7, 36.0, (18, 22, 17, 23)))
    # an odd-sized field, a partial flux (gain < 1) and a floor above zero
    h = rng.random((37, 43)) * 2.0 + 1.0
    cases.append((h, h - rng.random((37, 43)) * 0.7, 34.0, (3, 30, 9, 40), 0.6, 0.5))
    for h0, s, repose, box, *gain_floor in cases:
        gain, floor = gain_floor or (1.0, 0.0)
        h1, h2 = h0.copy(), h0.copy()
        st1 = relax(h1, s, repose, 0.25, box, gain, 1e-4, 100000, floor)
        st2, _ = relax_numpy_reference(h2, s, repose, 0.25, box, gain, 1e-4, 100000, floor)
        assert np.array_equal(h1, h2)
        assert (st1.sweeps, st1.converged, st1.changed_box) == (st2.sweeps, st2.converged, st2.changed_box)
        assert st1.left_world_m3 == pytest.approx(st2.left_world_m3, rel=1e-12, abs=1e-15)


def test_relaxation_moves_whole_quanta_and_conserves_volume():
    """Fixed point: every cell changes by a whole number of height quanta, and the volume changes by
    exactly what left the world (to round-off); heights 512 m from the floor are refused."""
    rng = np.random.default_rng(5)
    h0 = rng.random((48, 48)) * 2.0
    s = h0 - rng.random((48, 48)) * 0.7
    h = h0.copy()
    st = relax(h, s, 33.0, 0.25)
    steps = (h - h0) / QUANTUM_M
    assert np.abs(steps - np.round(steps)).max() < 1e-6 and np.abs(steps).max() > 1e4
    assert (h0.sum() - h.sum()) * 0.0625 == pytest.approx(st.left_world_m3, rel=1e-12)
    assert np.all(h >= s)
    with pytest.raises(ValueError, match="512 m or more from floor_m"):
        relax(np.full((8, 8), 600.0), np.zeros((8, 8)), 33.0, 0.25)


def test_relax_batch_equals_separate_relax_calls():
    """The batched (B, N, N) kernel (numba threads over the batch) gives each world what ``relax`` gives it alone."""

    rng = np.random.default_rng(4)
    h0 = rng.random((5, 40, 40)) * 2.0
    s = h0 - rng.random((5, 40, 40)) * 0.7
    repose = np.array([31.0, 33.0, 35.0, 37.0, 39.0])
    boxes = np.array([[0, 40, 0, 40], [10, 20, 12, 30], [18, 22, 17, 23], [0, 5, 0, 40], [30, 40, 30, 40]])
    hb = h0.copy()
    stats = relax_batch(hb, s, repose, 0.25, boxes, 1.0, 1e-4, 100000, 0.0)
    for b in range(5):
        h1 = h0[b].copy()
        st = relax(h1, s[b], repose[b], 0.25, tuple(boxes[b]), 1.0, 1e-4, 100000, 0.0)
        assert np.array_equal(hb[b], h1)
        assert stats[b] == st


def test_edge_flux_ledger_equals_region_volume_change():
    """Summed antisymmetric edge fluxes into a region equal the region's volume change (the q ledger)."""
    rng = np.random.default_rng(1)
    h = rng.random((48, 48)) * 1.5
    s = h - 0.6
    mask = np.zeros(h.shape, bool)
    mask[10:30, 15:35] = True
    h0 = h.copy()
    stats, ledger = relax_numpy_reference(h, s, 34.0, 0.25, None, 1.0, 1e-4, 100000, 0.0, ledger_mask=mask)
    dv = float((h - h0)[mask].sum()) * 0.25**2
    assert ledger == pytest.approx(dv, abs=1e-12)
    assert abs(ledger) > 1e-3


def test_open_boundary_outflow_is_ledgered():
    """Material that flows out of the world is counted in left_world_m3, closing the volume budget."""
    n = 40
    h = np.zeros((n, n))
    h[:, :6] = np.linspace(3.0, 1.0, 6)[None, :]
    s = np.full((n, n), -0.5)
    v0 = h.sum() * 0.0625
    st = relax(h, s, 32.0, 0.25, None)
    assert st.converged and st.left_world_m3 > 0.1
    assert h.sum() * 0.0625 + st.left_world_m3 == pytest.approx(v0, rel=1e-12)


def _outcome(base: World, action: Action, support_depth: float | None = None, **material) -> np.ndarray:
    m = dataclasses.replace(base.material, **material)
    w = make_world(CFG, np.random.default_rng(7), geometry=base.geometry, material=m,
                   support_depth_mean_m=support_depth)
    return scoop(w, action, CFG, np.random.default_rng(0)).outcome_true


def test_outcomes_move_with_each_hidden_parameter():
    """At fixed geometry, fields and action, r = [V, F, q, R] responds to every hidden parameter."""
    base = make_world(CFG, np.random.default_rng(7), geometry="heap",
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


def test_world_copy_is_independent_and_hidden_params_complete(worlds):
    """A copy shares no arrays; hidden_params lists material scalars and hidden fields."""
    w = worlds[0]
    c = w.copy()
    c.height_m[0, 0] += 1.0
    c.loosened[0, 0] = 0.5
    assert w.height_m[0, 0] != c.height_m[0, 0] and w.loosened[0, 0] != c.loosened[0, 0]
    hp = hidden_params(w)
    for key in ("repose_deg", "cohesion_kpa", "cutting_kpa", "density_kg_m3", "support_m", "loosened"):
        assert key in hp
    assert hp["support_m"].shape == (120, 120) and isinstance(hp["repose_deg"], float)


def test_crop_shape_dtype_and_registration_round_trip(worlds):
    """Crop is (33, 25) float32 + bool; samples map to world cells and back to their crop index."""
    w = worlds[2]
    ex, ey, hd = 14.3, 16.1, 0.7
    h, valid = crop_observation(w.height_m, ScanWindow.full(), ex, ey, hd, CFG.sensing)
    assert h.shape == (33, 25) and h.dtype == np.float32 and valid.dtype == np.bool_
    x, y = crop_points(ex, ey, hd, CFG.sensing)
    ia, il = world_to_crop_index(x, y, ex, ey, hd, CFG.sensing)
    assert np.allclose(ia, np.arange(33)[:, None], atol=1e-9) and np.allclose(il, np.arange(25)[None, :], atol=1e-9)
    rows, cols, inside = crop_to_world_cells(ex, ey, hd, CFG.sensing)
    assert inside.all()
    cx, cy = (cols + 0.5) * 0.25, (rows + 0.5) * 0.25
    assert np.all(np.abs(cx - x) <= 0.125 + 1e-12) and np.all(np.abs(cy - y) <= 0.125 + 1e-12)
    # entry sample (u = 0, v = 0) is crop index (6.4, 12): u_a = -1 + a * 5 / 32
    assert np.isclose(x[0, 12], ex - np.cos(hd)) and np.isclose(y[0, 12], ey - np.sin(hd))
    # a flat world reads back its height exactly; the scan window masks samples outside it
    flat = np.full((120, 120), 1.25)
    hf, vf = crop_observation(flat, ScanWindow(0.0, 0.0, 15.0, 30.0), 15.0, 15.0, 0.0, CFG.sensing)
    assert np.all(hf[vf] == np.float32(1.25)) and np.all(np.isnan(hf[~vf]))
    assert vf[:6].all() and not vf[7:].any()  # u <= 0 lies inside x <= 15 m


def test_occlusion_hides_cells_behind_a_wall():
    """A wall between scanner and crop invalidates the samples in its shadow."""
    h = np.zeros((120, 120))
    h[:, 57:60] = 5.0  # 5 m wall at x = 14.25-15 m; the scanner stands 3 m behind the entry, 3 m up
    _, valid = crop_observation(h, ScanWindow.full(), 15.0, 15.0, 0.0, CFG.sensing)
    u = CFG.sensing.u0_m + np.arange(33) * CFG.sensing.du_m
    assert valid[u < -0.9].all() and not valid[u > 0.3].any()


def test_crop_support_mask_makes_views_identical(worlds):
    """Overwriting the support cells of a variant with the base heights reproduces the base crop bit for bit."""
    base, variant = worlds[0].copy(), make_world(CFG, np.random.default_rng(99), geometry=worlds[0].geometry)
    action = sample_action(base, CFG, np.random.default_rng(3))
    ex, ey, hd = action.entry_x_m, action.entry_y_m, action.heading_rad
    window = ScanWindow.centered(ex, ey, 6.0)
    mask = crop_support_mask(base.height_m, ex, ey, hd, CFG.sensing)
    variant.overwrite_heights(mask, base.height_m)
    assert np.all(variant.height_m >= variant.support_m)
    hb, vb = crop_observation(base.height_m, window, ex, ey, hd, CFG.sensing)
    hv, vv = crop_observation(variant.height_m, window, ex, ey, hd, CFG.sensing)
    assert np.array_equal(vb, vv) and np.array_equal(hb[vb], hv[vv])
    assert not np.array_equal(base.support_m, variant.support_m)


def test_perf_measure_smoke():
    """perf.measure runs at a tiny size and reports positive rates and a closed volume budget."""
    from pbdata.generators.minislope import perf

    out = perf.measure(seconds=0.05, processes=1, worlds=1, scoops_per_world=3, batch=2, device="cpu", torch_batch=2)
    for key in ("relax_cell_updates_per_s", "memcpy_ceiling_cell_updates_per_s", "numpy_reference_cell_updates_per_s",
                "scoops_per_s", "scoops_per_s_with_copy", "relax_batched_cell_updates_per_s",
                "relax_torch_cell_updates_per_s"):
        assert out[key] > 0
    assert out["relax_torch_equals_compiled_kernel"] is True
    assert out["volume_budget_worst_rel_error"] < 1e-9
    assert out["relax_rounds"] >= 3
    assert 0 < out["relax_fraction_of_memcpy_ceiling"] and 0 < out["relax_batched_fraction_of_memcpy_ceiling"]


def test_perf_rounds_interleave_and_pair_the_measurements():
    """perf._rounds runs every measurement once per round (so a per-round ratio compares them on the same
    machine state) and returns per-round rates in order (measure's paired keys: test_perf_measure_smoke)."""
    from pbdata.generators.minislope import perf

    calls: list[str] = []

    def fn(name, count, seconds):
        def run():
            calls.append(name)
            return count * len(calls), seconds
        return run

    r = perf._rounds(0.0, {"a": fn("a", 10, 2.0), "b": fn("b", 1, 0.5)}, min_rounds=3)
    assert calls == ["a", "b"] * 3
    assert np.array_equal(r["a"], [5.0, 15.0, 25.0]) and np.array_equal(r["b"], [4.0, 8.0, 12.0])


def _torch_cases():
    rng = np.random.default_rng(11)
    h0 = rng.random((4, 24, 21)) * 2.0
    s = h0 - rng.random((4, 24, 21)) * 0.7
    boxes = np.array([[0, 24, 0, 21], [6, 14, 5, 15], [10, 12, 9, 11], [4, 4, 0, 21]])  # last: empty
    return h0, s, np.array([31.0, 34.0, 37.0, 33.0]), boxes


@pytest.mark.parametrize("gain, floor", [(1.0, 0.0), (0.6, np.array([0.0, 0.4, -0.3, 0.0]))])
def test_torch_batched_relaxation_equals_compiled_kernel(gain, floor):
    """relax_batch_torch (whole-batch tensor updates masked by the boxes) gives relax_batch's heights
    and stats bit for bit: box starts, an empty box, a partial gain and per-world floors."""
    import torch

    from pbdata.generators.minislope.relax_torch import relax_batch_torch

    h0, s, repose, boxes = _torch_cases()
    hb = h0.copy()
    ref = relax_batch(hb, s, repose, 0.25, boxes, gain, 1e-4, 100000, floor)
    ht = torch.tensor(h0)
    got = relax_batch_torch(ht, torch.tensor(s), repose, 0.25, boxes, gain, 1e-4, 100000, floor)
    assert np.array_equal(ht.numpy(), hb)
    assert got == ref
    assert got[3] == RelaxStats(0, 0, True, 0.0, (0, 0, 0, 0)) and ref[0].sweeps > 20


@pytest.mark.gpu
def test_torch_batched_relaxation_on_cuda_equals_compiled_kernel():
    """On a GPU the torch path still equals the CPU kernel bit for bit (IEEE int / float32 ops only)."""
    import torch

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    from pbdata.generators.minislope.relax_torch import relax_batch_torch

    h0, s, repose, boxes = _torch_cases()
    hb = h0.copy()
    ref = relax_batch(hb, s, repose, 0.25, boxes)
    ht = torch.tensor(h0, device="cuda")
    got = relax_batch_torch(ht, torch.tensor(s, device="cuda"), repose, 0.25, boxes)
    assert np.array_equal(ht.cpu().numpy(), hb) and got == ref
