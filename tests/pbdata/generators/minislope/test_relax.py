"""MiniSlope relaxation (``relax.py``): the compiled kernel against the numpy reference, whole quanta, batches, ledger."""

from __future__ import annotations

import numpy as np
import pytest

from pbdata.generators.minislope import (
    QUANTUM_M,
    MiniSlopeConfig,
)
from pbdata.generators.minislope.relax import relax, relax_batch, relax_numpy_reference

CFG = MiniSlopeConfig()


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
