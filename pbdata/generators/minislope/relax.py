"""MiniSlope relaxation (paper Sec. 5.1): volume-conserving critical-slope relaxation (sandpile CA).

Rule: an edge whose drop exceeds the critical drop cell * tan(repose) by more than ``tol_m`` moves
``flux_gain`` / 2 of the excess (gain 1 levels the pair to critical), at most the movable material
above the support of the higher cell, as one antisymmetric flux. Heights are (N, N) float64 indexed
``[row = y, col = x]`` (``world.py``).

Fixed point: the region being relaxed is quantized to int32 multiples of ``QUANTUM_M`` (2^-20 m,
about 1 um) above the floor, fluxes are whole quanta, and each changed cell finally gets
h + (quanta gained) x QUANTUM_M, so the volume changes by exactly what left the world (to
round-off) and slopes end within ``tol_m`` + 2 quanta of critical. Gauss-Seidel over four disjoint
edge classes (y-edges of even / odd rows, x-edges of even / odd columns), in symmetric order
(forward on odd sweeps, reversed on even ones). The region is stored as four (row parity, column
parity) blocks, so each class pairs two blocks at a fixed offset: one contiguous, in-place, 8-lane
vectorized run per block row, or per block when the box spans the region. The box re-fits every
sweep to the cells whose height changed in the last one plus one cell, so work follows the
avalanche and stops when a sweep changes nothing (median ~10 sweeps per scoop). Open world
boundary: a ghost ring at ``floor_m`` absorbs what flows out (``left_world_m3``).

Implementations of the one rule, equal bit for bit:

- ``relax`` / ``relax_batch``: the compiled kernel (``_relax_kernel``), one world or B worlds over
  numba's threads;
- ``_relax_stage_kernel``: the scoop's relax stage (``physics._relax``) in one compiled call;
- ``relax_numpy_reference``: plain numpy, whole grid, for tests and benchmarks; it also sums the
  edge fluxes into a region edge by edge (``ledger_mask``): because every flux is antisymmetric,
  the net flux into a region telescopes to the region's volume change, which is how the relax
  stage computes q, and the tests check the two agree;
- ``relax_torch.relax_batch_torch``: batched torch, on any device.

Every compiled function here calls only compiled functions of this file and reads only this file's
globals: numba's cache is invalidated by a change to a function's own source file only.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numba
import numpy as np
from numba import prange, types
from numba.extending import overload

from pbdata.paths import njit_cached

_REGION_MARGIN = 3  # cells around the relaxation box quantized into the kernel's block layout


@dataclasses.dataclass(frozen=True)
class RelaxStats:
    """What one relaxation call did."""

    sweeps: int
    """Sweeps run [-]."""
    cell_updates: int
    """Cells visited, summed over sweeps (box area per sweep) [-]."""
    converged: bool
    """No edge toppled in the last sweep (False only if ``max_sweeps`` was hit)."""
    left_world_m3: float
    """Volume that flowed out across the world boundary [m3]."""
    changed_box: tuple[int, int, int, int]
    """(r0, r1, c0, c1) half-open bounding box of all cells that changed; empty if r1 <= r0."""


QUANTUM_M = 2.0**-20
"""Height unit of the relaxation [m] (about 0.95 um): heights relax as int32 multiples of it."""
_PER_M = 2.0**20
_LIMIT_Q = 1 << 29  # |height - floor| < 512 m: every height difference (ghosts included) fits in int32
_GHOST = 1 << 30  # height = support of padding cells, so no edge touching one moves anything


@njit_cached(inline="always")
def _quanta(h, s, floor_m):
    """(height, support) quanta of one cell: height rounded to the nearest quantum above ``floor_m``;
    support = height - the whole quanta of movable material (floor), so it never rises above s."""
    q = math.floor((h - floor_m) * _PER_M + 0.5)
    return q, q - math.floor((h - s) * _PER_M)


def _flux_quanta(ex, half_gain):
    """Flux of an excess drop of ``ex`` quanta: ex >> 1 at gain 1 (``half_gain`` None), else
    trunc(float32(half_gain) x float32(ex)) (one int32-wide vector multiply; the numpy and torch
    references compute the same float32 product). The two agree for drops under 16 m."""
    if half_gain is None:
        return ex >> 1
    return int(np.float32(half_gain) * np.float32(ex))


@overload(_flux_quanta, inline="always")
def _flux_quanta_impl(ex, half_gain):
    # chosen at compile time by the type of half_gain: the gain-1 kernel has a shift, not a multiply
    if isinstance(half_gain, types.NoneType):
        return lambda ex, half_gain: np.int32(ex >> 1)
    return lambda ex, half_gain: np.int32(np.float32(half_gain) * np.float32(ex))


def _half_gain(flux_gain: float) -> float | None:
    """The kernels' ``half_gain`` argument: None selects the gain-1 (shift) specialization."""
    return None if flux_gain == 1.0 else 0.5 * flux_gain


@njit_cached(inline="always")
def _edges(hs, ss, ia, ib, m, crit_q, tol_q, half_gain):
    """Topple the m disjoint edges (hs[ia + k], hs[ib + k]) of the int32 block arrays in place.

    The higher cell gives ``_flux_quanta`` of the excess drop, at most its movable quanta, if the
    excess exceeds ``tol``: integers, so every flux is exactly antisymmetric and no cell goes below
    its support. Unsigned indices (no wraparound test), int32 arithmetic and no conditional load
    keep the loop vectorized 8 lanes wide."""
    ua = np.uint64(ia)
    ub = np.uint64(ib)
    crit = np.int32(crit_q)  # int32 operands throughout, or numba widens the lanes to int64
    tol = np.int32(tol_q)
    for kk in range(np.uint64(m)):
        k = np.uint64(kk)
        a = hs[ua + k]
        b = hs[ub + k]
        sa = ss[ua + k]  # loaded unconditionally: a load under a condition stops vectorization
        sb = ss[ub + k]
        d = np.int32(a - b)
        pos = d > 0
        ex = np.int32(np.int32(abs(d)) - crit)
        mov = np.int32(a - sa) if pos else np.int32(b - sb)
        f = min(_flux_quanta(ex, half_gain), mov)  # >= 0 where ex > tol (mov >= 0 by invariant)
        f = f if ex > tol else np.int32(0)
        fs = f if pos else np.int32(-f)
        hs[ua + k] = np.int32(a - fs)
        hs[ub + k] = np.int32(b + fs)


@njit_cached(inline="always")
def _class_pass(hs, ss, cls, r0, r1, c0, c1, R0, C0, W, nrb, L, crit, tol, half_gain):
    """One edge class over the box [r0, r1) x [c0, c1) (edges with both cells in it), in place.

    Block (pr, pc) (row, column parity) holds cell (R0 + 2k + pr, C0 + 2j + pc) at
    (2 pr + pc) * nrb * L + k * L + j. Classes: 0 y-edges (2k, 2k + 1), 1 y-edges (2k + 1, 2k + 2),
    2 x-edges (2j, 2j + 1), 3 x-edges (2j + 1, 2j + 2) (local, = absolute parity). Each class pairs
    two blocks at a fixed offset, so each block row is one contiguous run; when the box spans the
    region's columns, the rows join into one run (padding pairs move nothing)."""
    bsz = nrb * L
    full = c0 == C0 and c1 == C0 + W
    for half in range(2):
        if cls < 2:
            pc = half
            blk_a, blk_b = (pc, 2 + pc) if cls == 0 else (2 + pc, pc)
            dk, dj = (0, 0) if cls == 0 else (1, 0)
            k0, k1 = ((r0 - R0 + 1) >> 1, (r1 - R0) >> 1) if cls == 0 else ((r0 - R0) >> 1, (r1 - R0 - 1) >> 1)
            j0, j1 = (c0 - C0 - pc + 1) >> 1, (c1 - C0 - pc + 1) >> 1
        else:
            pr = half
            blk_a, blk_b = (2 * pr, 2 * pr + 1) if cls == 2 else (2 * pr + 1, 2 * pr)
            dk, dj = (0, 0) if cls == 2 else (0, 1)
            k0, k1 = (r0 - R0 - pr + 1) >> 1, (r1 - R0 - pr + 1) >> 1
            j0, j1 = ((c0 - C0 + 1) >> 1, (c1 - C0) >> 1) if cls == 2 else ((c0 - C0) >> 1, (c1 - C0 - 1) >> 1)
        if k1 <= k0 or j1 <= j0:
            continue
        a0 = blk_a * bsz
        b0 = blk_b * bsz + dk * L + dj
        if full:
            _edges(hs, ss, a0 + k0 * L, b0 + k0 * L, (k1 - k0) * L - dj, crit, tol, half_gain)
        else:
            for k in range(k0, k1):
                _edges(hs, ss, a0 + k * L + j0, b0 + k * L + j0, j1 - j0, crit, tol, half_gain)


@njit_cached(inline="always")
def _at(r, c, R0, C0, nrb, L):
    """Block-array index of cell (r, c) (``_class_pass``)."""
    return (2 * ((r - R0) & 1) + ((c - C0) & 1)) * nrb * L + ((r - R0) >> 1) * L + ((c - C0) >> 1)


@njit_cached()
def _split(h, s, floor_m, R0, R1, C0, C1):
    """Quantize rows [R0, R1) x columns [C0, C1) into the four parity blocks (``_class_pass``).

    Returns (hs, ss, nrb, L): int32 height and support quanta, padding cells at ``_GHOST``."""
    nrb, L = (R1 - R0 + 1) >> 1, (((C1 - C0 + 1) >> 1) + 8) & ~7  # >= 1 padding column; whole vectors
    hs = np.full(4 * nrb * L, _GHOST, np.int32)
    ss = np.full(4 * nrb * L, _GHOST, np.int32)
    for r in range(R0, R1):
        for c in range(C0, C1):
            q, sq = _quanta(h[r, c], s[r, c], floor_m)
            if abs(q) >= _LIMIT_Q:
                raise ValueError("relax: a height is 512 m or more from floor_m (fixed-point range); "
                                 "shift the heights or floor_m")
            i = _at(r, c, R0, C0, nrb, L)
            hs[i], ss[i] = q, sq
    return hs, ss, nrb, L


@njit_cached(inline="always")
def _sink_run(hs, ss, i0, stride, n, crit, tol, half_gain):
    """Drain the n cells hs[i0 + k stride] into the ghost ring at the floor (quantum 0); outflow quanta."""
    left = 0
    for k in range(n):
        i = np.uint64(i0 + k * stride)
        a = hs[i]
        ex = a - crit
        f = min(_flux_quanta(ex, half_gain), np.int32(a - ss[i]))
        f = f if ex > tol else np.int32(0)
        hs[i] = np.int32(a - f)
        left += f
    return left


@njit_cached()
def _sink_pass(hs, ss, r0, r1, c0, c1, nr, nc, R0, C0, nrb, L, crit, tol, half_gain):
    """Open boundary: a ghost ring at the floor absorbs what topples out of the box's world-edge
    cells, sides in the order top, bottom, left, right (each side's cells in one pass; a corner
    drains twice). Returns the outflow quanta."""
    left = 0
    for side in range(4):
        if side < 2 and ((side == 0 and r0 == 0) or (side == 1 and r1 == nr)):
            r = 0 if side == 0 else nr - 1
            for pc in range(2):  # the row's even, then odd columns: contiguous in their blocks
                j0, j1 = (c0 - C0 - pc + 1) >> 1, (c1 - C0 - pc + 1) >> 1
                if j1 > j0:
                    i0 = _at(r, C0 + 2 * j0 + pc, R0, C0, nrb, L)
                    left += _sink_run(hs, ss, i0, 1, j1 - j0, crit, tol, half_gain)
        elif (side == 2 and c0 == 0) or (side == 3 and c1 == nc):
            c = 0 if side == 2 else nc - 1
            for pr in range(2):  # the column's even, then odd rows: stride L in their blocks
                k0, k1 = (r0 - R0 - pr + 1) >> 1, (r1 - R0 - pr + 1) >> 1
                if k1 > k0:
                    i0 = _at(R0 + 2 * k0 + pr, c, R0, C0, nrb, L)
                    left += _sink_run(hs, ss, i0, L, k1 - k0, crit, tol, half_gain)
    return left


@njit_cached()
def _changed(hs, prev, col, k0, k1, R0, C0, nrb, L):
    """Bounding box (r0, r1, c0, c1) inclusive of the cells whose quanta differ from ``prev`` in block
    rows [k0, k1) (r1 = -1 if none), and ``prev`` updated to ``hs`` there. ``col`` (2 L,) int32 scratch."""
    big = 1 << 30
    cr0, cr1, cc0, cc1 = big, -1, big, -1
    col[:] = 0
    for blk in range(4):
        pr, pc = blk >> 1, blk & 1
        cb = np.uint64(pc * L)
        for k in range(k0, k1):
            base = np.uint64(blk * nrb * L + k * L)
            acc = np.int32(0)
            for jj in range(np.uint64(L)):
                j = np.uint64(jj)
                v = hs[base + j]
                x = np.int32(v ^ prev[base + j])
                prev[base + j] = v
                acc = np.int32(acc | x)
                col[cb + j] = np.int32(col[cb + j] | x)
            if acc != 0:
                r = R0 + 2 * k + pr
                cr0, cr1 = min(cr0, r), max(cr1, r)
    for pc in range(2):
        for j in range(L):
            if col[pc * L + j] != 0:
                cc0 = min(cc0, C0 + 2 * j + pc)
                break
        for j in range(L - 1, -1, -1):
            if col[pc * L + j] != 0:
                cc1 = max(cc1, C0 + 2 * j + pc)
                break
    return cr0, cr1, cc0, cc1


@njit_cached()
def _relax_kernel(h, s, crit, half_gain, tol, r0, r1, c0, c1, max_sweeps, floor_m, margin):
    """Relax ``h`` in place from the box [r0, r1) x [c0, c1), re-fitting the box every sweep.

    Fixed point: a region (box + ``margin``, regrown when the box reaches its edge) is quantized
    to int32 multiples of QUANTUM_M above ``floor_m`` (``_split``); relaxation moves whole quanta,
    and at the end each changed cell gets h + (quanta gained) x QUANTUM_M, so the volume changes
    only by what left the world, to round-off. ``crit`` and ``tol`` are in quanta. Each sweep runs
    the four edge classes (``_class_pass``) on the edges with both cells in the box, symmetric
    order (forward on odd sweeps, reversed on even ones), then the open boundary; the next box
    is the cells whose height changed in the sweep, dilated by one; none changed: converged.
    Returns (sweeps, cell_updates, converged, left_quanta, ur0, ur1, uc0, uc1): cell_updates sums
    the box area over sweeps, left_quanta the outflow through the world boundary, u* the
    half-open box of all changed cells."""
    nr, nc = h.shape
    big = 1 << 30
    ur0, ur1, uc0, uc1 = big, -1, big, -1
    sweeps = 0
    updates = 0
    left = 0
    converged = False
    if r1 - r0 < 1 or c1 - c0 < 1:
        return 0, 0, True, 0, 0, 0, 0, 0
    grow = margin
    R0, R1 = max(0, r0 - grow), min(nr, r1 + grow)
    C0, C1 = max(0, c0 - grow), min(nc, c1 + grow)
    R0 -= R0 & 1
    C0 -= C0 & 1
    hs, ss, nrb, L = _split(h, s, floor_m, R0, R1, C0, C1)
    prev = hs.copy()
    col = np.empty(2 * L, np.int32)
    while sweeps < max_sweeps:
        sweeps += 1
        updates += (r1 - r0) * (c1 - c0)
        forward = (sweeps & 1) == 1
        for q in range(4):
            _class_pass(hs, ss, q if forward else 3 - q, r0, r1, c0, c1, R0, C0, C1 - C0, nrb, L, crit, tol,
                        half_gain)
        if r0 == 0 or c0 == 0 or r1 == nr or c1 == nc:
            left += _sink_pass(hs, ss, r0, r1, c0, c1, nr, nc, R0, C0, nrb, L, crit, tol, half_gain)
        # prev == hs outside the box rows (nothing there changed), so only they are compared and re-synced
        cr0, cr1, cc0, cc1 = _changed(hs, prev, col, (r0 - R0) >> 1, (r1 - R0 + 1) >> 1, R0, C0, nrb, L)
        if cr1 < 0:
            converged = True
            break
        ur0, ur1, uc0, uc1 = min(ur0, cr0), max(ur1, cr1 + 1), min(uc0, cc0), max(uc1, cc1 + 1)
        # next box: cells changed in this sweep, dilated by one (the edges touching them)
        r0, r1 = max(0, cr0 - 1), min(nr, cr1 + 2)
        c0, c1 = max(0, cc0 - 1), min(nc, cc1 + 2)
        if r0 < R0 or r1 > R1 or c0 < C0 or c1 > C1:
            # the avalanche reached the region edge: double the margin, re-split, carry the quanta over
            grow *= 2
            oR0, oC0, onrb, oL, ohs = R0, C0, nrb, L, hs
            R0, R1 = max(0, min(r0, ur0) - grow), min(nr, max(r1, ur1) + grow)
            C0, C1 = max(0, min(c0, uc0) - grow), min(nc, max(c1, uc1) + grow)
            R0 -= R0 & 1
            C0 -= C0 & 1
            hs, ss, nrb, L = _split(h, s, floor_m, R0, R1, C0, C1)
            for r in range(ur0, ur1):  # cells outside the changed box still hold their split quanta
                for c in range(uc0, uc1):
                    hs[_at(r, c, R0, C0, nrb, L)] = ohs[_at(r, c, oR0, oC0, onrb, oL)]
            prev = hs.copy()
            col = np.empty(2 * L, np.int32)
    if ur1 < 0:
        return sweeps, updates, converged, left, 0, 0, 0, 0
    for r in range(ur0, ur1):  # h + (quanta gained) x quantum; the max binds only by round-off
        for c in range(uc0, uc1):
            q0, _ = _quanta(h[r, c], s[r, c], floor_m)
            h[r, c] = max(h[r, c] + (hs[_at(r, c, R0, C0, nrb, L)] - q0) * QUANTUM_M, s[r, c])
    return sweeps, updates, converged, left, ur0, ur1, uc0, uc1


@njit_cached(parallel=True)
def _relax_batch_kernel(h, s, crit, half_gain, tol, boxes, max_sweeps, floor_m, margin, out):
    """``_relax_kernel`` on B independent worlds h[b], s[b] (B, N, N), spread over the threads (prange).

    Each world runs exactly the serial kernel, so results equal B separate ``relax`` calls.
    out[b] = (sweeps, cell_updates, converged, left_quanta, ur0, ur1, uc0, uc1) (int64)."""
    for b in prange(h.shape[0]):
        sw, up, cv, lf, a0, a1, a2, a3 = _relax_kernel(h[b], s[b], crit[b], half_gain, tol, boxes[b, 0],
                                                       boxes[b, 1], boxes[b, 2], boxes[b, 3], max_sweeps,
                                                       floor_m[b], margin)
        out[b, 0], out[b, 1], out[b, 2], out[b, 3] = sw, up, cv, lf
        out[b, 4], out[b, 5], out[b, 6], out[b, 7] = a0, a1, a2, a3


@njit_cached()
def _region_sums(h, labels, bit_a, bit_b, r0, r1, c0, c1):
    """(sum of h over cells whose label has ``bit_a``, sum over cells with ``bit_b``) inside the box."""
    a = 0.0
    b = 0.0
    for r in range(r0, r1):
        for c in range(c0, c1):
            lab = labels[r, c]
            if lab & bit_a:
                a += h[r, c]
            if lab & bit_b:
                b += h[r, c]
    return a, b


@njit_cached()
def _mark_loosened(h, before, r0, c0, loos, thresh):
    """Set loosened = 1 where |h - before| > thresh; ``before`` is the box copy starting at (r0, c0)."""
    for i in range(before.shape[0]):
        for j in range(before.shape[1]):
            if abs(h[r0 + i, c0 + j] - before[i, j]) > thresh:
                loos[r0 + i, c0 + j] = 1.0


@njit_cached()
def _relax_stage_kernel(h, s, loos, labels, label_box, loose_box, box, band, crit, crit2, half_gain, tol, max_sweeps,
                        floor_m, margin, thresh, slump, slump_sweeps, fp_bit, crop_bit):
    """The relax stage (``physics._relax``) in one call: relaxation from ``box``, loosening of what moved
    inside ``loose_box``, then (``slump``) the loose walls in ``band`` slumping at ``crit2`` for
    ``slump_sweeps`` sweeps and a last relaxation from what the slump changed. ``fp_bit`` and ``crop_bit``
    are the label bits of the footprint and crop cells. Returns (sweeps, cell_updates, converged,
    left_quanta, ur0, ur1, uc0, uc1, footprint and crop height sums before, after)."""
    n = h.shape[0]
    fp0, crop0 = _region_sums(h, labels, fp_bit, crop_bit, label_box[0], label_box[1], label_box[2], label_box[3])
    lr0, lr1, lc0, lc1 = loose_box
    before = h[lr0:lr1, lc0:lc1].copy()
    sweeps, updates, converged, left, ur0, ur1, uc0, uc1 = _relax_kernel(
        h, s, crit, half_gain, tol, box[0], box[1], box[2], box[3], max_sweeps, floor_m, margin)
    _mark_loosened(h, before, lr0, lc0, loos, thresh)
    if slump:
        # the loose walls of the cut slump on to their lower repose angle; firm ground and everything
        # outside the band hold (their support is their surface for this pass)
        b0, b1, d0, d1 = band
        movable = h.copy()
        for r in range(b0, b1):
            for c in range(d0, d1):
                if loos[r, c] >= 0.5:
                    movable[r, c] = s[r, c]
        o2 = _relax_kernel(h, movable, crit2, half_gain, tol, b0, b1, d0, d1, slump_sweeps, floor_m, margin)
        sweeps, updates, left = sweeps + o2[0], updates + o2[1], left + o2[3]  # a slump cut short is no failure
        if o2[5] > o2[4]:
            # a slumped cell can leave a firm neighbour standing steeper than the repose angle: relax
            # everything once more from what the slump changed, so the world invariant holds
            # (the box grows by one cell: an edge from a changed cell to its unchanged neighbour must be seen)
            o3 = _relax_kernel(h, s, crit, half_gain, tol, max(0, o2[4] - 1), min(n, o2[5] + 1), max(0, o2[6] - 1),
                               min(n, o2[7] + 1), max_sweeps, floor_m, margin)
            sweeps, updates, converged, left = sweeps + o3[0], updates + o3[1], converged and o3[2], left + o3[3]
            # an empty first box is (0, 0, 0, 0), so the union then starts at the origin (a superset: harmless)
            ur0, ur1, uc0, uc1 = min(ur0, o2[4]), max(ur1, o2[5]), min(uc0, o2[6]), max(uc1, o2[7])
            if o3[5] > o3[4]:
                ur0, ur1, uc0, uc1 = min(ur0, o3[4]), max(ur1, o3[5]), min(uc0, o3[6]), max(uc1, o3[7])
    fp1, crop1 = _region_sums(h, labels, fp_bit, crop_bit, label_box[0], label_box[1], label_box[2], label_box[3])
    return sweeps, updates, converged, left, ur0, ur1, uc0, uc1, fp0, crop0, fp1, crop1


def _check_field(name: str, a: np.ndarray, shape: tuple[int, ...] | None = None) -> None:
    if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 2 and a.flags.c_contiguous):
        raise ValueError(f"{name} must be a C-contiguous 2-D float64 array, got {getattr(a, 'dtype', type(a))}")
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")


def _box(box: tuple[int, int, int, int] | None, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    if box is None:
        return 0, shape[0], 0, shape[1]
    r0, r1, c0, c1 = (int(v) for v in box)
    return max(0, r0), min(shape[0], r1), max(0, c0), min(shape[1], c1)


def _to_quanta(x_m: float) -> int:
    """``x_m`` [m] in whole height quanta (nearest)."""
    return math.floor(x_m * _PER_M + 0.5)


@functools.lru_cache(maxsize=256)
def _relax_quanta(repose_deg: float, cell_size_m: float, tol_m: float) -> tuple[int, int]:
    """(critical drop, tolerance) of ``repose_deg`` on ``cell_size_m`` cells, in whole quanta (nearest)."""
    return _to_quanta(cell_size_m * math.tan(math.radians(repose_deg))), _to_quanta(tol_m)


def relax(
    height_m: np.ndarray,
    support_m: np.ndarray,
    repose_deg: float,
    cell_size_m: float,
    box: tuple[int, int, int, int] | None = None,
    flux_gain: float = 1.0,
    tol_m: float = 1e-4,
    max_sweeps: int = 20000,
    floor_m: float = 0.0,
) -> RelaxStats:
    """Relax ``height_m`` (N, N) in place to the critical slope above ``support_m`` (N, N).

    Starts in ``box`` = (r0, r1, c0, c1) half-open (default: whole grid) and follows the
    cells that change. Cells outside the starting box must already be relaxed (the world
    invariant between scoops) and ``height_m >= support_m`` everywhere. Compiled fixed-point
    kernel (``QUANTUM_M``); see the module docstring for the rule."""
    _check_field("height_m", height_m)
    _check_field("support_m", support_m, height_m.shape)
    if np.any(height_m < support_m):
        raise ValueError("height_m must be >= support_m everywhere (material cannot lie below the support)")
    r0, r1, c0, c1 = _box(box, height_m.shape)
    crit, tol = _relax_quanta(repose_deg, cell_size_m, tol_m)
    out = _relax_kernel(height_m, support_m, crit, _half_gain(flux_gain), tol, r0, r1, c0, c1, int(max_sweeps), floor_m,
                        _REGION_MARGIN)
    sweeps, updates, converged, left, ur0, ur1, uc0, uc1 = out
    return RelaxStats(int(sweeps), int(updates), bool(converged), left * QUANTUM_M * cell_size_m**2,
                      (ur0, ur1, uc0, uc1))


def relax_batch(
    height_m: np.ndarray,
    support_m: np.ndarray,
    repose_deg: np.ndarray | float,
    cell_size_m: float,
    boxes: np.ndarray | None = None,
    flux_gain: float = 1.0,
    tol_m: float = 1e-4,
    max_sweeps: int = 20000,
    floor_m: np.ndarray | float = 0.0,
) -> list[RelaxStats]:
    """``relax`` on B independent worlds at once: ``height_m`` (B, N, N) in place over ``support_m`` (B, N, N).

    ``repose_deg`` and ``floor_m`` are scalars or (B,); ``boxes`` (B, 4) int (r0, r1, c0, c1) half-open
    (default: whole grids). The worlds run in parallel on numba's threads (``numba.set_num_threads``);
    each gives bit for bit what ``relax`` gives it alone."""
    for name, a in (("height_m", height_m), ("support_m", support_m)):
        if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 3 and a.flags.c_contiguous):
            raise ValueError(f"{name} must be a C-contiguous 3-D float64 array (B, N, N)")
    if support_m.shape != height_m.shape:
        raise ValueError(f"support_m must have shape {height_m.shape}, got {support_m.shape}")
    if np.any(height_m < support_m):
        raise ValueError("height_m must be >= support_m everywhere (material cannot lie below the support)")
    nb, nr, nc = height_m.shape
    if boxes is None:
        bx = np.tile(np.array([0, nr, 0, nc], np.int64), (nb, 1))
    else:
        bx = np.array([_box(tuple(b), (nr, nc)) for b in np.asarray(boxes).reshape(nb, 4)], np.int64)
    reposes = np.broadcast_to(np.asarray(repose_deg, np.float64), (nb,))
    crit = np.array([_relax_quanta(float(r), cell_size_m, tol_m)[0] for r in reposes], np.int64)
    tol = _to_quanta(tol_m)
    floor = np.ascontiguousarray(np.broadcast_to(np.asarray(floor_m, np.float64), (nb,)))
    out = np.zeros((nb, 8), np.int64)
    with numba.parallel_chunksize(1):  # worlds differ in cost (sweeps, boxes): a thread takes the next as it frees
        _relax_batch_kernel(height_m, support_m, crit, _half_gain(flux_gain), tol, bx, int(max_sweeps), floor,
                            _REGION_MARGIN, out)
    area = cell_size_m**2
    return [RelaxStats(int(o[0]), int(o[1]), bool(o[2]), int(o[3]) * QUANTUM_M * area,
                       (int(o[4]), int(o[5]), int(o[6]), int(o[7]))) for o in out]


def relax_numpy_reference(
    height_m: np.ndarray,
    support_m: np.ndarray,
    repose_deg: float,
    cell_size_m: float,
    box: tuple[int, int, int, int] | None = None,
    flux_gain: float = 1.0,
    tol_m: float = 1e-4,
    max_sweeps: int = 20000,
    floor_m: float = 0.0,
    ledger_mask: np.ndarray | None = None,
) -> tuple[RelaxStats, float]:
    """REFERENCE ONLY (tests, benchmarks): plain-numpy relaxation with the same fixed-point rule.

    Whole-grid int64 quanta; same edge classes, order, box re-fitting, boundary and write-back as
    ``relax``, each class one vectorized numpy update. Returns (stats, ledger_m3) where ledger_m3
    sums the signed edge fluxes into the cells where ``ledger_mask`` (N, N) bool is True, edge by edge."""
    _check_field("height_m", height_m)
    _check_field("support_m", support_m, height_m.shape)
    h, s = height_m, support_m
    nr, nc = h.shape
    r0, r1, c0, c1 = _box(box, h.shape)
    crit, tol = _relax_quanta(repose_deg, cell_size_m, tol_m)
    half_gain = _half_gain(flux_gain)
    q0 = np.floor((h - floor_m) * _PER_M + 0.5)
    q = q0.astype(np.int64)
    sq = (q0 - np.floor((h - s) * _PER_M)).astype(np.int64)
    w = np.zeros(h.shape) if ledger_mask is None else ledger_mask.astype(np.float64)
    ledger = 0.0
    big = 1 << 30
    ur0, ur1, uc0, uc1 = big, -1, big, -1
    sweeps = updates = left = 0
    converged = False

    def flux(ex, mov):
        g = ex >> 1 if half_gain is None else np.trunc(np.float32(half_gain) * ex.astype(np.float32)).astype(np.int64)
        return np.where(ex > tol, np.maximum(np.minimum(g, mov), 0), 0)

    while sweeps < max_sweeps:
        if r1 - r0 < 1 or c1 - c0 < 1:
            converged = True
            break
        sweeps += 1
        updates += (r1 - r0) * (c1 - c0)
        prev = q.copy()
        for k_ in range(4):
            k = k_ if (sweeps & 1) == 1 else 3 - k_
            if k < 2:
                start = r0 + ((r0 + k) & 1)
                m = len(range(start, r1 - 1, 2))
                if m == 0:
                    continue
                ia = (slice(start, start + 2 * m, 2), slice(c0, c1))
                ib = (slice(start + 1, start + 1 + 2 * m, 2), slice(c0, c1))
            else:
                cs = c0 + ((c0 + k) & 1)
                m = (c1 - 1 - cs + 1) // 2
                if m <= 0:
                    continue
                ia = (slice(r0, r1), slice(cs, cs + 2 * m, 2))
                ib = (slice(r0, r1), slice(cs + 1, cs + 1 + 2 * m, 2))
            a, b = q[ia], q[ib]
            d = a - b
            pos = d > 0
            f = flux(np.abs(d) - crit, np.where(pos, a - sq[ia], b - sq[ib]))
            fs = np.where(pos, f, -f)
            q[ia], q[ib] = a - fs, b + fs
            ledger += float(np.sum(fs * (w[ib] - w[ia])))
        if r0 == 0 or c0 == 0 or r1 == nr or c1 == nc:
            sides = ((r0 == 0, (0, slice(c0, c1))), (r1 == nr, (nr - 1, slice(c0, c1))),
                     (c0 == 0, (slice(r0, r1), 0)), (c1 == nc, (slice(r0, r1), nc - 1)))
            for on, idx in sides:
                if not on:
                    continue
                a = q[idx]
                f = flux(a - crit, a - sq[idx])
                q[idx] = a - f
                left += int(np.sum(f))
                ledger -= float(np.sum(f * w[idx]))
        rows, cols = np.nonzero(q != prev)
        if rows.size == 0:
            converged = True
            break
        cr0, cr1, cc0, cc1 = rows.min(), rows.max(), cols.min(), cols.max()
        ur0, ur1, uc0, uc1 = min(ur0, cr0), max(ur1, cr1 + 1), min(uc0, cc0), max(uc1, cc1 + 1)
        r0, r1 = max(0, cr0 - 1), min(nr, cr1 + 2)
        c0, c1 = max(0, cc0 - 1), min(nc, cc1 + 2)
    if ur1 < 0:
        ur0, ur1, uc0, uc1 = 0, 0, 0, 0
    h[:] = np.maximum(h + (q - q0.astype(np.int64)) * QUANTUM_M, s)
    area = cell_size_m**2
    stats = RelaxStats(int(sweeps), int(updates), bool(converged), left * QUANTUM_M * area,
                       (int(ur0), int(ur1), int(uc0), int(uc1)))
    return stats, ledger * QUANTUM_M * area


def max_excess_m(height_m: np.ndarray, support_m: np.ndarray, repose_deg: float, cell_size_m: float) -> float:
    """Largest drop above the critical drop over all edges whose higher cell has at least one height
    quantum (``QUANTUM_M``) of movable material [m]; relaxation leaves it at most ``tol_m`` + 2 quanta."""
    crit = cell_size_m * math.tan(math.radians(repose_deg))
    worst = -np.inf
    for a, b, sa, sb in (
        (height_m[:-1], height_m[1:], support_m[:-1], support_m[1:]),
        (height_m[:, :-1], height_m[:, 1:], support_m[:, :-1], support_m[:, 1:]),
    ):
        d = a - b
        movable = np.where(d > 0, a - sa, b - sb) >= QUANTUM_M
        ex = np.abs(d) - crit
        if np.any(movable):
            worst = max(worst, float(ex[movable].max()))
    return worst
