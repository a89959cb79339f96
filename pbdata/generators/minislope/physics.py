"""MiniSlope scoop physics (paper Sec. 5.1): cut, fail, spill, relax, measure.

State (see ``world.py``): surface ``height_m`` and hard ``support_m`` elevation, both
(N, N) float64 indexed ``[row = y, col = x]``; cell (r, c) has its centre at
x = (c + 0.5) * cell, y = (r + 0.5) * cell. Material above the support is movable; the
support is never cut and never moves. Heights are float64 so volume sums (sum of
heights x cell area) are exact to round-off; relaxation moves whole height quanta
(``QUANTUM_M`` = 2^-20 m, fixed point), so it conserves volume exactly by construction.

One scoop, in order (each stage a private function called by ``scoop``):

1. ``_cut``  - the lip sweeps a straight path of ``travel_m`` along the heading from the
   entry. Its bottom follows a line fitted to the width-averaged surface, lowered by
   ``depth_m`` times a profile (penetration ramp, curl-out ramp), never below the support.
   At each station the cutting force is resistance x cut cross-section x speed factor
   (loosened ground cuts easier); where cutting plus load force exceeds the breakout
   limit the lip lifts (bisection) until it does not. Removed material enters the bucket;
   swept cells become loosened.
2. ``_fail`` - Rankine-type localized failure: a cell whose steepest-descent path reaches
   the swept footprint, with a drop to a toe greater than the hidden failure height
   4 c / (rho g) tan(45 + phi / 2) (lower in loosened ground) and above the failure plane
   rising from the toe at 45 + phi / 2, collapses to the repose plane through that toe; its
   material goes to the toe, and a fraction of what lands in the footprint falls into the
   bucket (so cohesion and repose reach V). Moved volume = R.
3. ``_spill`` - load above the capacity (struck x curl gain + heaped x tan(repose)) spills
   back, loosened, over the last ``spill_length_m`` of the footprint.
4. ``_relax`` - volume-conserving critical-slope relaxation (sandpile CA): an edge whose drop
   exceeds the critical drop cell * tan(repose) by more than ``tol_m`` moves ``flux_gain`` / 2
   of the excess (gain 1 levels the pair to critical), at most the movable material above the
   support of the higher cell, as one antisymmetric flux. Fixed point: the region being relaxed
   is quantized to int32 multiples of ``QUANTUM_M`` (about 1 um) above the floor, fluxes are
   whole quanta, and each changed cell finally gets h + (quanta gained) x QUANTUM_M, so the
   volume changes by exactly what left the world (to round-off) and slopes end within ``tol_m``
   + 2 quanta of critical. Gauss-Seidel over four disjoint edge classes (y-edges of even / odd
   rows, x-edges of even / odd columns), in symmetric order (forward on odd sweeps, reversed on
   even ones). The region is stored as four (row parity, column parity) blocks, so each class
   pairs two blocks at a fixed offset: one contiguous, in-place, 8-lane vectorized run per
   block row, or per block when the box spans the region. The box re-fits every sweep to the
   cells whose height changed in the last one plus one cell, so work follows the avalanche and
   stops when a sweep changes nothing (median ~10 sweeps per scoop). Cells moved by more than
   ``loosen_threshold_m`` become loosened. Open world boundary: a ghost ring at ``floor_m``
   absorbs what flows out (``left_world_m3``).
5. ``_measure`` - outcomes r = [V, F, q, R] from the simulated state: V the bucket
   volume, F the peak over stations of cutting + load force (and the final load with the
   dynamic weight of failed material), q the net volume that crossed into the footprint
   (or the crop, ``MeasureConfig.q_region``) during failure and relaxation, R the failed
   volume; V and F get multiplicative Gaussian measurement noise (seeded ``rng``).

Ledger: q is the net edge-flux ledger of the region. Because every flux is antisymmetric,
the net flux into a region telescopes to the region's volume change; ``_relax`` accumulates
it that way (exact to round-off), ``relax_numpy_reference(..., ledger_mask=...)`` sums the
fluxes edge by edge and the tests check the two agree.

Deterministic given (world, action, rng state): the only random draws are the two noise
samples. ``scoop`` mutates the world in place; copy it first (``World.copy()``) to simulate
several candidate actions from one pre-action state.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import TYPE_CHECKING

import numba
import numpy as np
from numba import njit, prange, types
from numba.extending import overload

from pbdata.generators.minislope.config import MiniSlopeConfig

if TYPE_CHECKING:
    from pbdata.generators.minislope.world import World

GRAVITY_MPS2 = 9.81
CURL_MAX_DEG = 60.0  # paper App. A.1 action normalizer
TRAVEL_MAX_M = 5.0  # paper App. A.1 action normalizer
DEPTH_MAX_M = 1.2  # paper App. A.1 action normalizer
SPEED_MAX_MPS = 2.5  # paper App. A.1 action normalizer

_REGION_MARGIN = 3  # cells around the relaxation box quantized into the kernel's block layout
_SLUMP_BAND_CELLS = 3  # loosened ground this near the footprint (0.75 m: the trench walls) slumps on
_SLUMP_SWEEPS = 24  # the walls slump for this many sweeps (the scoop's own time; later scoops' relaxation goes on)

FOOTPRINT = 1  # label bit: cell swept by the bucket
LIP = 2  # label bit: footprint cell of the spill zone at the end of the sweep
CROP = 4  # label bit: cell centre inside the 5 x 5 m action-frame crop


@dataclasses.dataclass(frozen=True)
class Action:
    """One planned scoop (paper App. A.1 action vector)."""

    entry_x_m: float
    """World x of the entry point [m]."""
    entry_y_m: float
    """World y of the entry point [m]."""
    heading_rad: float
    """Direction of travel, counter-clockwise from +x [rad]."""
    travel_m: float
    """Along-track length of the sweep, in (0, 5] [m]."""
    depth_m: float
    """Nominal cutting depth below the fitted surface line, in (0, 1.2] [m]."""
    speed_mps: float
    """Bucket speed, in (0, 2.5] [m/s]."""
    curl_deg: float
    """Bucket curl, in [0, 60] [deg]."""

    def __post_init__(self) -> None:
        for name in ("entry_x_m", "entry_y_m", "heading_rad"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        for name, hi, lo_open in (
            ("travel_m", TRAVEL_MAX_M, True),
            ("depth_m", DEPTH_MAX_M, True),
            ("speed_mps", SPEED_MAX_MPS, True),
            ("curl_deg", CURL_MAX_DEG, False),
        ):
            value = getattr(self, name)
            ok = (value > 0.0 if lo_open else value >= 0.0) and value <= hi
            if not (math.isfinite(value) and ok):
                raise ValueError(f"{name} must be in {'(' if lo_open else '['}0, {hi:g}], got {value!r}")

    def to_vector(self) -> np.ndarray:
        """(8,) float64: [sin h, cos h, travel, depth, speed, curl, entry x, entry y] (schema ACTION_NAMES)."""
        h = self.heading_rad
        return np.array(
            [math.sin(h), math.cos(h), self.travel_m, self.depth_m, self.speed_mps, self.curl_deg,
             self.entry_x_m, self.entry_y_m]
        )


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


@dataclasses.dataclass(frozen=True)
class ScoopLedger:
    """Volume bookkeeping of one scoop: world before = world after + bucket_m3 + left_world_m3."""

    cut_m3: float
    """Removed by the lip [m3]."""
    captured_m3: float
    """Failed material that fell into the bucket [m3]."""
    spilled_m3: float
    """Over-capacity material returned to the world [m3]."""
    bucket_m3: float
    """Bank volume removed from the world into the bucket = cut + captured - spilled [m3]; the noise-free V is
    this in loose measure (bank x swell, loosened ground already swollen)."""
    left_world_m3: float
    """Volume that flowed out across the 30 m world boundary during relaxation [m3]."""
    failure_m3: float
    """Volume moved by localized failure (= R) [m3]."""
    q_footprint_m3: float
    """Net volume that crossed into the swept footprint during failure and relaxation [m3]."""
    q_crop_m3: float
    """Net volume that crossed into the 5 x 5 m crop during failure and relaxation [m3]."""
    capacity_m3: float
    """Bucket capacity for this curl and material [m3]."""
    max_lift_m: float
    """Largest lip lift imposed by the breakout force limit [m]."""
    pocket_m3: float = 0.0
    """Loose-pocket material that ran into the trench (part of ``failure_m3``) [m3]."""
    engaged_m: float = 0.0
    """Along-track length over which the lip cut material [m]: shorter where the force limit lifts it out."""


@dataclasses.dataclass(frozen=True)
class ScoopResult:
    """Outcomes of one scoop. ``outcome`` is r = [V, F, q, R] as measured (V, F noisy)."""

    bucket_volume_m3: float
    """Measured bucket volume V [m3] (noisy)."""
    peak_force_kn: float
    """Measured peak force F [kN] (noisy)."""
    boundary_flow_m3: float
    """Boundary flow q [m3] (``MeasureConfig.q_region``)."""
    failure_volume_m3: float
    """Failure volume R [m3]."""
    bucket_volume_true_m3: float
    """Noise-free V [m3]."""
    peak_force_true_kn: float
    """Noise-free F [kN]."""
    ledger: ScoopLedger
    """Volume bookkeeping."""
    footprint: np.ndarray
    """(N, N) bool: world cells swept by the bucket."""
    relax: RelaxStats
    """Relaxation statistics."""

    @property
    def outcome(self) -> np.ndarray:
        """(4,) float64 measured [V m3, F kN, q m3, R m3]."""
        return np.array([self.bucket_volume_m3, self.peak_force_kn, self.boundary_flow_m3, self.failure_volume_m3])

    @property
    def outcome_true(self) -> np.ndarray:
        """(4,) float64 noise-free [V m3, F kN, q m3, R m3]."""
        return np.array(
            [self.bucket_volume_true_m3, self.peak_force_true_kn, self.boundary_flow_m3, self.failure_volume_m3]
        )


# --------------------------------------------------------------------------------------
# relaxation kernels (fixed point)
# --------------------------------------------------------------------------------------

QUANTUM_M = 2.0**-20
"""Height unit of the relaxation [m] (about 0.95 um): heights relax as int32 multiples of it."""
_PER_M = 2.0**20
_LIMIT_Q = 1 << 29  # |height - floor| < 512 m: every height difference (ghosts included) fits in int32
_GHOST = 1 << 30  # height = support of padding cells, so no edge touching one moves anything


@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
def _at(r, c, R0, C0, nrb, L):
    """Block-array index of cell (r, c) (``_class_pass``)."""
    return (2 * ((r - R0) & 1) + ((c - C0) & 1)) * nrb * L + ((r - R0) >> 1) * L + ((c - C0) >> 1)


@njit(cache=True)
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


@njit(cache=True, inline="always")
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True, parallel=True)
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


# --------------------------------------------------------------------------------------
# cut / fail / spill kernels
# --------------------------------------------------------------------------------------


@njit(cache=True)
def _sweep_cells(n, ex, ey, ch, sh, n_st, du, n_lat, dv, width, cell):
    """World cell (row, col) of every sweep sample, (n_st, n_lat) each; -1 where off the world."""
    rows = np.full((n_st, n_lat), -1, np.int64)
    cols = np.full((n_st, n_lat), -1, np.int64)
    for k in range(n_st):
        u = k * du
        for m in range(n_lat):
            v = -0.5 * width + (m + 0.5) * dv
            c = int(math.floor((ex + u * ch - v * sh) / cell))
            r = int(math.floor((ey + u * sh + v * ch) / cell))
            if 0 <= r < n and 0 <= c < n:
                rows[k, m] = r
                cols[k, m] = c
    return rows, cols


@njit(cache=True)
def _lip_path(h, rows, cols, du, travel, depth, pen_m, l_curl):
    """Lip elevation per station: line fitted to the width-averaged surface minus depth x profile.

    The profile ramps in over ``pen_m`` and, with curl, out over the last ``l_curl``. Returns
    (zb (n_st,), ok) with ok False when no sample lies on the world."""
    n_st = rows.shape[0]
    sw = su = sz = suu = suz = 0.0
    for k in range(n_st):
        tot = 0.0
        cnt = 0
        for m in range(rows.shape[1]):
            if rows[k, m] >= 0:
                tot += h[rows[k, m], cols[k, m]]
                cnt += 1
        if cnt > 0:
            u = k * du
            z = tot / cnt
            sw += 1.0
            su += u
            sz += z
            suu += u * u
            suz += u * z
    zb = np.zeros(n_st)
    if sw == 0.0:
        return zb, False
    den = sw * suu - su * su
    slope = (sw * suz - su * sz) / den if sw > 1.0 and den > 1e-12 else 0.0
    za = (sz - slope * su) / sw
    for k in range(n_st):
        u = k * du
        prof = min(1.0, u / pen_m)
        if l_curl > 0.0:
            prof *= min(1.0, (travel - u) / l_curl)
        zb[k] = za + slope * u - depth * prof
    return zb, True


@njit(cache=True)
def _cross_section(h, s, kres, rows, cols, k, z):
    """Cut depth summed over the lateral samples of station k for lip elevation z: (plain [m],
    weighted by each sample's cutting resistance ``kres`` (n_st, n_lat) [m kPa])."""
    a = 0.0
    aw = 0.0
    for m in range(rows.shape[1]):
        r = rows[k, m]
        if r < 0:
            continue
        c = cols[k, m]
        d = h[r, c] - max(z, s[r, c])
        if d > 0.0:
            a += d
            aw += d * kres[k, m]
    return a, aw


@njit(cache=True)
def _station_forces(h, s, kres, rows, cols, zb, du, dv, sf, breakout_kn, overshoot, rho_g_kn, capacity):
    """Force at each station (cutting + load weight); lifts zb in place where it would exceed breakout.

    The cut cross-section is taken on the pre-scoop surface; the load is the swept volume so
    far, capped at the capacity. Where the demand exceeds the limit the lip lifts until cutting
    plus load equals it, and the recorded force is limit + ``overshoot`` x (demand - limit).
    Returns (force_kn (n_st,), last cutting force kN, max lift m, engaged length m)."""
    n_st, n_lat = rows.shape
    load = 0.0
    force = np.zeros(n_st)
    max_lift = 0.0
    f_cut = 0.0
    engaged = 0
    for k in range(n_st):
        a, aw = _cross_section(h, s, kres, rows, cols, k, zb[k])
        w_kn = rho_g_kn * min(load, capacity)
        f_cut = aw * dv * sf
        demand = f_cut + w_kn
        if demand > breakout_kn:
            allow = breakout_kn - w_kn
            lo = 0.0
            hi = 0.0
            for m in range(n_lat):
                if rows[k, m] >= 0:
                    hi = max(hi, h[rows[k, m], cols[k, m]] - zb[k])
            for _ in range(20):  # bisection on the lift
                mid = 0.5 * (lo + hi)
                _, aw2 = _cross_section(h, s, kres, rows, cols, k, zb[k] + mid)
                if aw2 * dv * sf > allow:
                    lo = mid
                else:
                    hi = mid
            zb[k] += hi
            max_lift = max(max_lift, hi)
            a, aw = _cross_section(h, s, kres, rows, cols, k, zb[k])
            f_cut = aw * dv * sf
            force[k] = breakout_kn + overshoot * (demand - breakout_kn)
        else:
            force[k] = demand
        if a > 0.0:
            engaged += 1
        load += a * dv * du
    return force, f_cut, max_lift, engaged * du


@njit(cache=True)
def _remove(h, s, loos, labels, rows, cols, zb, du, travel, spill_len, swell):
    """Lower every swept cell to the lowest lip elevation that passed it (not below support).

    Labels footprint (bit 1) and lip-zone (bit 2) cells and marks them loosened. Returns
    (removed height sum m, the same in loose measure m, footprint box fr0, fr1, fc0, fc1, lowest
    footprint height m): undisturbed ground swells by ``swell`` as it breaks up, loosened ground
    has already swollen by its loosened fraction of that."""
    n = h.shape[0]
    removed = 0.0
    removed_loose = 0.0
    fr0, fr1, fc0, fc1 = n, -1, n, -1
    for k in range(rows.shape[0]):
        lip = k * du >= travel - spill_len
        for m in range(rows.shape[1]):
            r = rows[k, m]
            if r < 0:
                continue
            c = cols[k, m]
            t = max(zb[k], s[r, c])
            if h[r, c] > t:
                removed += h[r, c] - t
                removed_loose += (h[r, c] - t) * (1.0 + (swell - 1.0) * (1.0 - loos[r, c]))
                h[r, c] = t
            labels[r, c] |= FOOTPRINT
            if lip:
                labels[r, c] |= LIP
            loos[r, c] = 1.0
            fr0, fr1, fc0, fc1 = min(fr0, r), max(fr1, r + 1), min(fc0, c), max(fc1, c + 1)
    hmin = np.inf
    for r in range(fr0, fr1):
        for c in range(fc0, fc1):
            if labels[r, c] & FOOTPRINT:
                hmin = min(hmin, h[r, c])
    return removed, removed_loose, fr0, fr1, fc0, fc1, hmin


@njit(cache=True)
def _label_crop(labels, ex, ey, ch, sh, cell, u0, u1, v0, v1):
    """Set bit 4 on cells whose centre lies in the crop rectangle [u0, u1] x [v0, v1]; returns its box."""
    n = labels.shape[0]
    # cells whose centres can lie in the rotated rectangle: its corners' bounding box, one cell wider
    xs = (u0 * ch - v0 * sh, u0 * ch - v1 * sh, u1 * ch - v0 * sh, u1 * ch - v1 * sh)
    ys = (u0 * sh + v0 * ch, u0 * sh + v1 * ch, u1 * sh + v0 * ch, u1 * sh + v1 * ch)
    r0 = max(0, int(math.floor((ey + min(ys)) / cell)) - 1)
    r1 = min(n, int(math.ceil((ey + max(ys)) / cell)) + 1)
    c0 = max(0, int(math.floor((ex + min(xs)) / cell)) - 1)
    c1 = min(n, int(math.ceil((ex + max(xs)) / cell)) + 1)
    lr0, lr1, lc0, lc1 = n, -1, n, -1
    for r in range(r0, r1):
        y = (r + 0.5) * cell - ey
        for c in range(c0, c1):
            x = (c + 0.5) * cell - ex
            u = x * ch + y * sh
            v = -x * sh + y * ch
            if u0 <= u <= u1 and v0 <= v <= v1:
                labels[r, c] |= CROP
                lr0, lr1, lc0, lc1 = min(lr0, r), max(lr1, r + 1), min(lc0, c), max(lc1, c + 1)
    return lr0, lr1, lc0, lc1


@njit(cache=True)
def _fail_kernel(h, s, loos, labels, r0, r1, c0, c1, coh, hf_per_kpa, loose_coh_drop, tan_beta, tan_phi, cell, path_cells,
                 capture_frac, need_touch, hmin_ref, fr0, fr1, fc0, fc1):
    """Localized failure in the region [r0, r1) x [c0, c1) (Jacobi: all cells judged on the same surface).

    A cell fails if along its steepest-descent path (8-neighbour, at most ``path_cells``
    steps; with ``need_touch`` only after the path entered the footprint) some toe lies more
    than the cell's failure height below it and below the Rankine plane rising from the toe
    at ``tan_beta``; the wedge comes to rest on the repose plane (``tan_phi``) from the most
    critical such toe (not below its support) and its material goes to that toe. Cells are
    pre-screened against ``hmin_ref`` (the lowest footprint cell): toes lie no lower. Returns
    (moved_m, captured_m, q_fp_m, q_crop_m, box of changed cells); volumes as height sums."""
    n = h.shape[0]
    nreg = max(0, (r1 - r0) * (c1 - c0))
    src = np.empty(nreg, np.int64)
    toe = np.empty(nreg, np.int64)
    amt = np.empty(nreg)
    count = 0
    diag = cell * math.sqrt(2.0)
    for r in range(r0, r1):
        for c in range(c0, c1):
            hc = h[r, c]
            if hc <= s[r, c]:
                continue
            hf = (coh[r, c] * hf_per_kpa) * (1.0 - loose_coh_drop * loos[r, c])
            relief = hc - hmin_ref
            if relief <= hf:
                continue
            if need_touch:
                dr = max(0, fr0 - r, r - (fr1 - 1))
                dc = max(0, fc0 - c, c - (fc1 - 1))
                if math.sqrt(dr * dr + dc * dc) * cell * tan_beta >= relief:
                    continue
            pr, pc = r, c
            dist = 0.0
            touched = (not need_touch) or (labels[r, c] & 1) != 0
            best = np.inf
            rest = np.inf
            bt = -1
            for _ in range(path_cells):
                hp = h[pr, pc]
                best_sl = 0.0
                qr, qc, qd = -1, -1, 0.0
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        if dy == 0 and dx == 0:
                            continue
                        yr, xc = pr + dy, pc + dx
                        if yr < 0 or yr >= n or xc < 0 or xc >= n:
                            continue
                        dd = diag if (dy != 0 and dx != 0) else cell
                        sl = (hp - h[yr, xc]) / dd
                        if sl > best_sl:
                            best_sl, qr, qc, qd = sl, yr, xc, dd
                if qr < 0:
                    break
                pr, pc = qr, qc
                dist += qd
                if labels[pr, pc] & 1:
                    touched = True
                drop = hc - h[pr, pc]
                if touched and drop > hf and drop > dist * tan_beta:
                    # most critical toe: largest height above its Rankine plane
                    cand = h[pr, pc] + dist * tan_beta
                    if cand < best:
                        best = cand
                        bt = pr * n + pc
                        rest = h[pr, pc] + dist * tan_phi
                if dist * tan_beta >= relief:
                    break
            if bt >= 0:
                new = max(s[r, c], rest)
                if new < hc:
                    src[count] = r * n + c
                    toe[count] = bt
                    amt[count] = hc - new
                    count += 1
    moved = captured = q_fp = q_crop = 0.0
    br0, br1, bc0, bc1 = n, -1, n, -1
    for i in range(count):
        sr, sc = src[i] // n, src[i] % n
        tr, tc = toe[i] // n, toe[i] % n
        a = amt[i]
        h[sr, sc] = max(h[sr, sc] - a, s[sr, sc])  # the clamp binds only by round-off
        loos[sr, sc] = 1.0
        moved += a
        if labels[tr, tc] & FOOTPRINT:
            cap = capture_frac * a
            captured += cap
            h[tr, tc] += a - cap
        else:
            h[tr, tc] += a
        loos[tr, tc] = 1.0
        q_fp += a * ((labels[tr, tc] & 1) - (labels[sr, sc] & 1))
        q_crop += a * (((labels[tr, tc] >> 2) & 1) - ((labels[sr, sc] >> 2) & 1))
        br0, br1 = min(br0, sr, tr), max(br1, sr + 1, tr + 1)
        bc0, bc1 = min(bc0, sc, tc), max(bc1, sc + 1, tc + 1)
    return moved, captured, q_fp, q_crop, br0, br1, bc0, bc1


@njit(cache=True)
def _spill_kernel(h, loos, labels, fr0, fr1, fc0, fc1, spill_m):
    """Spread ``spill_m`` (volume / cell area) evenly over the lip cells (else all footprint cells)."""
    for bit in (2, 1):
        cnt = 0
        for r in range(fr0, fr1):
            for c in range(fc0, fc1):
                if labels[r, c] & bit:
                    cnt += 1
        if cnt > 0:
            dz = spill_m / cnt
            for r in range(fr0, fr1):
                for c in range(fc0, fc1):
                    if labels[r, c] & bit:
                        h[r, c] += dz
                        loos[r, c] = 1.0
            return True
    return False


@njit(cache=True)
def _pocket_kernel(h, s, loos, pocket, pid, labels, rows, cols, reach_cells, capture_frac, dry):
    """Run-out of the loose pockets the sweep cuts into (``dry``: only measure it).

    Every pocket (8-connected label) with material under a swept sample runs: each of its cells
    within ``reach_cells`` (Chebyshev) of a swept sample loses its pocket material (not below the
    support), which flows into the trench, spread evenly over the swept cells; ``capture_frac`` of
    it falls into the bucket. Returns (moved m, captured m, net flux into the footprint m, net flux
    into the crop m, box of changed cells); volumes as height sums."""
    n = h.shape[0]
    r0, r1, c0, c1 = n, -1, n, -1
    ids = np.zeros(0, np.int32)
    for k in range(rows.shape[0]):
        for m in range(rows.shape[1]):
            r = rows[k, m]
            if r < 0:
                continue
            c = cols[k, m]
            r0, r1, c0, c1 = min(r0, r), max(r1, r + 1), min(c0, c), max(c1, c + 1)
            if pocket[r, c] > 0.0 and pid[r, c] > 0:
                found = False
                for i in range(ids.size):
                    if ids[i] == pid[r, c]:
                        found = True
                if not found:
                    ids = np.append(ids, pid[r, c])
    if ids.size == 0 or r1 <= r0:
        return 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0
    fr0, fr1, fc0, fc1 = r0, r1, c0, c1
    # the swept samples' cells, dilated by the reach: which cells are near enough to run
    near = np.zeros((fr1 - fr0 + 2 * reach_cells, fc1 - fc0 + 2 * reach_cells), np.bool_)
    for k in range(rows.shape[0]):
        for m in range(rows.shape[1]):
            r = rows[k, m]
            if r >= 0:
                c = cols[k, m]
                near[r - fr0:r - fr0 + 2 * reach_cells + 1, c - fc0:c - fc0 + 2 * reach_cells + 1] = True
    moved = out_fp = out_crop = 0.0
    br0, br1, bc0, bc1 = n, -1, n, -1
    for i in range(near.shape[0]):
        r = fr0 - reach_cells + i
        if r < 0 or r >= n:
            continue
        for j in range(near.shape[1]):
            c = fc0 - reach_cells + j
            if c < 0 or c >= n or not near[i, j] or pocket[r, c] <= 0.0:
                continue
            hit = False
            for t in range(ids.size):
                if pid[r, c] == ids[t]:
                    hit = True
            if not hit:
                continue
            a = min(pocket[r, c], h[r, c] - s[r, c])
            if a <= 0.0:
                continue
            moved += a
            if (labels[r, c] & 1) == 0:
                out_fp += a
            if (labels[r, c] & 4) == 0:
                out_crop += a
            if not dry:
                h[r, c] -= a
                pocket[r, c] = 0.0
                loos[r, c] = 1.0
                br0, br1, bc0, bc1 = min(br0, r), max(br1, r + 1), min(bc0, c), max(bc1, c + 1)
    captured = capture_frac * moved
    cnt = 0
    cnt_crop = 0
    for r in range(fr0, fr1):
        for c in range(fc0, fc1):
            if labels[r, c] & 1:
                cnt += 1
                if labels[r, c] & 4:
                    cnt_crop += 1
    # net flux into the crop: what lands on swept cells inside it minus what left crop cells
    q_crop = moved * cnt_crop / max(cnt, 1) - (moved - out_crop)
    if dry or moved == 0.0:
        return moved, captured, out_fp, q_crop, 0, 0, 0, 0
    dz = (moved - captured) / cnt
    for r in range(fr0, fr1):
        for c in range(fc0, fc1):
            if labels[r, c] & 1:
                h[r, c] += dz
                loos[r, c] = 1.0
    return moved, captured, out_fp, q_crop, min(br0, fr0), max(br1, fr1), min(bc0, fc0), max(bc1, fc1)


@njit(cache=True)
def _region_sums(h, labels, r0, r1, c0, c1):
    """(sum of h over footprint cells, sum over crop cells) inside the box."""
    a = 0.0
    b = 0.0
    for r in range(r0, r1):
        for c in range(c0, c1):
            lab = labels[r, c]
            if lab & FOOTPRINT:
                a += h[r, c]
            if lab & CROP:
                b += h[r, c]
    return a, b


@njit(cache=True)
def _mark_loosened(h, before, r0, c0, loos, thresh):
    """Set loosened = 1 where |h - before| > thresh; ``before`` is the box copy starting at (r0, c0)."""
    for i in range(before.shape[0]):
        for j in range(before.shape[1]):
            if abs(h[r0 + i, c0 + j] - before[i, j]) > thresh:
                loos[r0 + i, c0 + j] = 1.0


@njit(cache=True)
def _relax_stage_kernel(h, s, loos, labels, label_box, loose_box, box, band, crit, crit2, half_gain, tol, max_sweeps,
                        floor_m, margin, thresh, slump):
    """The relax stage (``_relax``) in one call: relaxation from ``box``, loosening of what moved inside
    ``loose_box``, then (``slump``) the loose walls in ``band`` slumping at ``crit2`` for ``_SLUMP_SWEEPS``
    sweeps and a last relaxation from what the slump changed. Returns (sweeps, cell_updates,
    converged, left_quanta, ur0, ur1, uc0, uc1, footprint and crop height sums before, after)."""
    n = h.shape[0]
    fp0, crop0 = _region_sums(h, labels, label_box[0], label_box[1], label_box[2], label_box[3])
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
        o2 = _relax_kernel(h, movable, crit2, half_gain, tol, b0, b1, d0, d1, _SLUMP_SWEEPS, floor_m, margin)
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
    fp1, crop1 = _region_sums(h, labels, label_box[0], label_box[1], label_box[2], label_box[3])
    return sweeps, updates, converged, left, ur0, ur1, uc0, uc1, fp0, crop0, fp1, crop1


# --------------------------------------------------------------------------------------
# stages
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Cut:
    labels: np.ndarray  # (N, N) uint8 bits FOOTPRINT | LIP | CROP
    cut_m3: float
    station_force_kn: np.ndarray  # (n_st,)
    final_cut_force_kn: float
    max_lift_m: float
    capacity_m3: float
    box: tuple[int, int, int, int]  # footprint bounding box
    hmin_m: float
    label_box: tuple[int, int, int, int]  # bounding box of all labelled cells
    rows: np.ndarray  # (n_st, n_lat) world row of each sweep sample, -1 off the world
    cols: np.ndarray  # (n_st, n_lat) world column of each sweep sample
    engaged_m: float  # along-track length over which the lip cut material
    cut_loose_m3: float  # the cut volume in the bucket's loose measure (bank volume x swell)


@dataclasses.dataclass(frozen=True)
class _Pocket:
    moved_m3: float
    captured_m3: float
    q_fp_m3: float
    q_crop_m3: float
    box: tuple[int, int, int, int]  # changed cells


@dataclasses.dataclass(frozen=True)
class _Fail:
    moved_m3: float
    captured_m3: float
    q_fp_m3: float
    q_crop_m3: float
    box: tuple[int, int, int, int]  # changed cells


@dataclasses.dataclass(frozen=True)
class _Relax:
    stats: RelaxStats
    q_fp_m3: float
    q_crop_m3: float


def bucket_capacity_m3(curl_deg: float, repose_deg: float, cfg: MiniSlopeConfig, failure_height_m: float = 0.0) -> float:
    """Capacity = struck x (1 + curl gain x curl / 60) + heaped volume x tan(repose) x (1 + cohesion
    gain x min(failure height, 1 m)) [m3]: a steeper, more cohesive heap stands higher above the strike plane."""
    b = cfg.bucket
    heap = b.heap_capacity_m3 * math.tan(math.radians(repose_deg))
    return b.struck_capacity_m3 * (1.0 + b.curl_capacity_gain * curl_deg / CURL_MAX_DEG) + heap * (
        1.0 + b.heap_cohesion_gain * min(failure_height_m, 1.0)
    )


def _sweep(world: World, action: Action, cfg: MiniSlopeConfig):
    """(rows, cols (n_st, n_lat), du, dv) of the sweep samples of ``action``."""
    b = cfg.bucket
    ch, sh = math.cos(action.heading_rad), math.sin(action.heading_rad)
    n_st = max(2, math.ceil(action.travel_m / b.station_step_m) + 1)
    du = action.travel_m / (n_st - 1)
    n_lat = max(1, math.ceil(b.width_m / b.lateral_step_m))
    dv = b.width_m / n_lat
    rows, cols = _sweep_cells(world.height_m.shape[0], action.entry_x_m, action.entry_y_m, ch, sh, n_st, du, n_lat, dv,
                              b.width_m, world.cell_size_m)
    return rows, cols, du, dv


def _sample_resistance(world: World, rows: np.ndarray, cols: np.ndarray, cfg: MiniSlopeConfig) -> np.ndarray:
    """(n_st, n_lat) cutting resistance under each sweep sample [kPa] (0 off the world): the cell's
    resistance times (1 - loose_cutting_drop) ** loosened, log-linear between firm and fully loose
    ground, so a given change of loosening scales the resistance by the same factor everywhere."""
    return _resistance_kernel(world.cutting_kpa, world.loosened, rows, cols, math.log1p(-cfg.material.loose_cutting_drop))


@njit(cache=True)
def _resistance_kernel(kmap, loos, rows, cols, log_keep):
    """``_sample_resistance``: exp(L log_keep) by its Taylor series (|L log_keep| <= 2.3 for drops up to
    0.9; 24 terms leave < 1e-16 relative), multiplies and divides only, so every CPU gives the same bits.
    Firm cells (L = 0: factor exactly 1) and fully loose ones (L = 1: one shared factor) skip the
    series; the rest run it term by term across all samples at once, which the compiler vectorises
    (element-wise IEEE operations give the same bits at any vector width)."""
    n = rows.size
    out = np.zeros(n)
    idx = np.empty(n, np.int64)
    x = np.empty(n)
    full = 1.0
    term = 1.0
    for j in range(1, 25):
        term = term * log_keep / j
        full += term
    count = 0
    for i in range(n):
        r = rows.flat[i]
        if r < 0:
            continue
        c = cols.flat[i]
        lv = loos[r, c]
        if lv == 0.0:
            out[i] = kmap[r, c]
        elif lv == 1.0:
            out[i] = kmap[r, c] * full
        else:
            idx[count] = i
            x[count] = lv * log_keep
            count += 1
    term_v = np.ones(count)
    total = np.ones(count)
    xs = x[:count]
    for j in range(1, 25):
        for k in range(count):
            term_v[k] = term_v[k] * xs[k] / j
            total[k] += term_v[k]
    for k in range(count):
        i = idx[k]
        out[i] = kmap[rows.flat[i], cols.flat[i]] * total[k]
    return out.reshape(rows.shape)


def _entry_failure_height_m(world: World, rows: np.ndarray, cols: np.ndarray) -> float:
    """Mean failure height of the undisturbed ground under the sweep samples [m] (0 if none on the world)."""
    count, c = _gather_mean(world.cohesion_kpa, rows, cols)
    if count == 0:
        return 0.0
    gamma_kn_m3 = world.material.density_kg_m3 * GRAVITY_MPS2 / 1000.0
    return 4.0 * c / gamma_kn_m3 * math.tan(math.radians(world.material.failure_angle_deg))


@njit(cache=True, inline="always")
def _pairwise_leaf(a, i0, n):
    """numpy's pairwise sum of a[i0:i0 + n] for n <= 128: eight partial sums, then the rest in order."""
    if n < 8:
        res = -0.0
        for i in range(i0, i0 + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[i0], a[i0 + 1], a[i0 + 2], a[i0 + 3]
    r4, r5, r6, r7 = a[i0 + 4], a[i0 + 5], a[i0 + 6], a[i0 + 7]
    i = 8
    while i < n - n % 8:
        j = i0 + i
        r0, r1, r2, r3 = r0 + a[j], r1 + a[j + 1], r2 + a[j + 2], r3 + a[j + 3]
        r4, r5, r6, r7 = r4 + a[j + 4], r5 + a[j + 5], r6 + a[j + 6], r7 + a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i0 + i]
        i += 1
    return res


@njit(cache=True)
def _pairwise_sum(a, n):
    """Sum of a[:n] in numpy's pairwise order (halves cut to multiples of 8 down to blocks of 128), so
    a mean computed here has the bits ``np.mean`` gives. Iterative: numba's cache cannot hold a
    self-recursive function (loading one crashed the process)."""
    start = np.empty(128, np.int64)
    size = np.empty(128, np.int64)
    done = np.zeros(128, np.bool_)
    part = np.empty(128)
    top, parts = 0, 0
    start[0], size[0] = 0, n
    while top >= 0:
        i0, m = start[top], size[top]
        if m <= 128:
            part[parts] = _pairwise_leaf(a, i0, m)
            parts += 1
            top -= 1
        elif done[top]:
            part[parts - 2] = part[parts - 2] + part[parts - 1]  # left half + right half
            parts -= 1
            top -= 1
        else:
            done[top] = True
            m2 = m // 2
            m2 -= m2 % 8
            start[top + 1], size[top + 1], done[top + 1] = i0 + m2, m - m2, False  # right: evaluated second
            start[top + 2], size[top + 2], done[top + 2] = i0, m2, False
            top += 2
    return part[0]


@njit(cache=True)
def _gather_mean(field, rows, cols):
    """(count, mean) of ``field`` at the sweep samples on the world (rows >= 0), in sample order."""
    buf = np.empty(rows.size)
    count = 0
    for k in range(rows.shape[0]):
        for m in range(rows.shape[1]):
            if rows[k, m] >= 0:
                buf[count] = field[rows[k, m], cols[k, m]]
                count += 1
    if count == 0:
        return 0, 0.0
    return count, _pairwise_sum(buf, count) / count


def _cut(world: World, action: Action, cfg: MiniSlopeConfig) -> _Cut:
    """Geometric removal along the sweep with the breakout-force lift; labels footprint, lip and crop cells."""
    m, b, sn = world.material, cfg.bucket, cfg.sensing
    h, cell, n = world.height_m, world.cell_size_m, world.height_m.shape[0]
    ch, sh = math.cos(action.heading_rad), math.sin(action.heading_rad)
    rows, cols, du, dv = _sweep(world, action, cfg)
    capacity = bucket_capacity_m3(action.curl_deg, m.repose_deg, cfg, _entry_failure_height_m(world, rows, cols))
    rho_g_kn = m.density_kg_m3 * GRAVITY_MPS2 / 1000.0
    labels = np.zeros((n, n), np.uint8)
    crop_box = _label_crop(labels, action.entry_x_m, action.entry_y_m, ch, sh, cell, sn.u0_m, sn.u0_m + sn.length_m,
                           sn.v0_m, sn.v0_m + sn.width_m)
    l_curl = b.curl_lift_frac * action.travel_m * action.curl_deg / CURL_MAX_DEG
    zb, ok = _lip_path(h, rows, cols, du, action.travel_m, action.depth_m, b.penetration_m, l_curl)
    if not ok:
        return _Cut(labels, 0.0, np.zeros(1), 0.0, 0.0, capacity, (0, 0, 0, 0), math.inf, crop_box, rows, cols, 0.0, 0.0)
    sf = 1.0 + b.speed_force_gain_s_per_m * action.speed_mps
    force, f_last, lift, engaged = _station_forces(
        h, world.support_m, _sample_resistance(world, rows, cols, cfg), rows, cols, zb, du, dv, sf,
        b.breakout_force_kn, b.force_overshoot_frac, rho_g_kn, capacity)
    removed, loose, fr0, fr1, fc0, fc1, hmin = _remove(h, world.support_m, world.loosened, labels, rows, cols, zb, du,
                                                       action.travel_m, b.spill_length_m, m.swell)
    label_box = (min(fr0, crop_box[0]), max(fr1, crop_box[1]), min(fc0, crop_box[2]), max(fc1, crop_box[3]))
    return _Cut(labels, removed * cell * cell, force, f_last, lift, capacity, (fr0, fr1, fc0, fc1), hmin, label_box,
                rows, cols, engaged, loose * cell * cell)


def _pocket(world: World, cut: _Cut, cfg: MiniSlopeConfig, dry: bool = False) -> _Pocket:
    """Run-out of the hidden loose pockets the sweep opened (``_pocket_kernel``)."""
    if cut.box[1] <= cut.box[0] or not _any_nonzero(world.pocket_m):
        return _Pocket(0.0, 0.0, 0.0, 0.0, (0, 0, 0, 0))
    reach = int(math.floor(cfg.material.pocket_reach_m / world.cell_size_m))
    # the pocket runs once the lip has passed: its material lands on the trench floor, not in the bucket
    out = _pocket_kernel(world.height_m, world.support_m, world.loosened, world.pocket_m, world.pocket_id, cut.labels,
                         cut.rows, cut.cols, reach, 0.0, dry)
    moved, captured, q_fp, q_crop, br0, br1, bc0, bc1 = out
    a = world.cell_size_m**2
    return _Pocket(moved * a, captured * a, q_fp * a, q_crop * a, (br0, br1, bc0, bc1))


@njit(cache=True)
def _any_nonzero(a):
    """``a.any()`` for a 2-D float array, stopping at the first non-zero cell."""
    for r in range(a.shape[0]):
        for c in range(a.shape[1]):
            if a[r, c] != 0.0:
                return True
    return False


def pocket_runout_m3(world: World, action: Action, cfg: MiniSlopeConfig) -> float:
    """Pocket volume that would run into the trench if ``action`` were executed now [m3] (hidden
    connectivity oracle; the world is not changed). Counts every pocket under the sweep's cells."""
    n = world.height_m.shape[0]
    rows, cols, _, _ = _sweep(world, action, cfg)
    labels = np.zeros((n, n), np.uint8)
    on = rows >= 0
    labels[rows[on], cols[on]] = FOOTPRINT
    if not on.any() or not _any_nonzero(world.pocket_m):
        return 0.0
    reach = int(math.floor(cfg.material.pocket_reach_m / world.cell_size_m))
    out = _pocket_kernel(world.height_m, world.support_m, world.loosened, world.pocket_m, world.pocket_id, labels,
                         rows, cols, reach, 0.0, True)
    return float(out[0]) * world.cell_size_m**2


def _fail(world: World, cut: _Cut, cfg: MiniSlopeConfig) -> _Fail:
    """Localized failure of faces around the footprint that are taller than the hidden failure height."""
    fr0, fr1, fc0, fc1 = cut.box
    if fr1 <= fr0:
        return _Fail(0.0, 0.0, 0.0, 0.0, (0, 0, 0, 0))
    n, mg, cell, mat = world.height_m.shape[0], cfg.failure.margin_cells, world.cell_size_m, world.material
    out = _fail_kernel(
        world.height_m, world.support_m, world.loosened, cut.labels,
        max(0, fr0 - mg), min(n, fr1 + mg), max(0, fc0 - mg), min(n, fc1 + mg),
        world.cohesion_kpa, world.failure_height_per_kpa, cfg.material.loose_cohesion_drop,
        math.tan(math.radians(mat.failure_angle_deg)),
        math.tan(math.radians(mat.repose_deg)), cell, cfg.failure.path_cells, cfg.bucket.capture_frac, True, cut.hmin_m, fr0, fr1, fc0, fc1,
    )  # fmt: skip
    moved, captured, q_fp, q_crop, br0, br1, bc0, bc1 = out
    a = cell * cell
    return _Fail(moved * a, captured * a, q_fp * a, q_crop * a, (br0, br1, bc0, bc1))


def _load_m3(world: World, cut: _Cut, pocket: _Pocket, fail: _Fail) -> tuple[float, float]:
    """(bank, loose) volume that entered the bucket before spilling [m3]; failed blocks break up and swell."""
    captured = pocket.captured_m3 + fail.captured_m3
    return cut.cut_m3 + captured, cut.cut_loose_m3 + captured * world.material.swell


def _spill(world: World, cut: _Cut, pocket: _Pocket, fail: _Fail) -> float:
    """Return loose load above capacity to the lip cells; returns the spilled bank volume [m3] (the
    height map carries bank volume, so the spill lands at the load's mean bank / loose ratio)."""
    bank, loose = _load_m3(world, cut, pocket, fail)
    excess = loose - cut.capacity_m3
    if excess <= 0.0 or loose <= 0.0:
        return 0.0
    excess_bank = excess * bank / loose
    fr0, fr1, fc0, fc1 = cut.box
    cell = world.cell_size_m
    if not _spill_kernel(world.height_m, world.loosened, cut.labels, fr0, fr1, fc0, fc1, excess_bank / (cell * cell)):
        return 0.0
    return excess_bank


def _relax(world: World, cut: _Cut, pocket: _Pocket, fail: _Fail, cfg: MiniSlopeConfig) -> _Relax:
    """Critical-slope relaxation starting from the cells the cut, pocket run-out, failure and spill changed."""
    n = world.height_m.shape[0]
    fr0, fr1, fc0, fc1 = cut.box
    if fr1 <= fr0:
        return _Relax(RelaxStats(0, 0, True, 0.0, (0, 0, 0, 0)), 0.0, 0.0)
    br0, br1, bc0, bc1 = fail.box
    if pocket.box[1] > pocket.box[0]:
        pr0, pr1, pc0, pc1 = pocket.box
        if br1 > br0:
            br0, br1, bc0, bc1 = min(br0, pr0), max(br1, pr1), min(bc0, pc0), max(bc1, pc1)
        else:
            br0, br1, bc0, bc1 = pr0, pr1, pc0, pc1
    r0, r1 = max(0, min(fr0, br0) - 1), min(n, max(fr1, br1) + 1)
    c0, c1 = max(0, min(fc0, bc0) - 1), min(n, max(fc1, bc1) + 1)
    mg = cfg.failure.margin_cells
    loose_box = (max(0, fr0 - mg), min(n, fr1 + mg), max(0, fc0 - mg), min(n, fc1 + mg))
    rc, mat = cfg.relax, world.material
    crit, tol = _relax_quanta(mat.repose_deg, world.cell_size_m, rc.tol_m)
    drop = cfg.material.loose_repose_drop_deg
    crit2 = _relax_quanta(max(mat.repose_deg - drop, 1.0), world.cell_size_m, rc.tol_m)[0] if drop > 0.0 else crit
    g = _SLUMP_BAND_CELLS
    band = (max(0, fr0 - g), min(n, fr1 + g), max(0, fc0 - g), min(n, fc1 + g))
    # the volume change of the labelled regions is the net edge-flux ledger (antisymmetric fluxes telescope)
    out = _relax_stage_kernel(world.height_m, world.support_m, world.loosened, cut.labels, cut.label_box, loose_box,
                              (r0, r1, c0, c1), band, crit, crit2, _half_gain(rc.flux_gain), tol, rc.max_sweeps,
                              world.floor_m, _REGION_MARGIN, cfg.material.loosen_threshold_m, drop > 0.0)
    sweeps, updates, converged, left, ur0, ur1, uc0, uc1, fp0, crop0, fp1, crop1 = out
    a = world.cell_size_m**2
    stats = RelaxStats(sweeps, updates, converged, left * QUANTUM_M * a, (ur0, ur1, uc0, uc1))
    return _Relax(stats, (fp1 - fp0) * a, (crop1 - crop0) * a)


def _measure(
    world: World, cut: _Cut, pocket: _Pocket, fail: _Fail, spilled_m3: float, rel: _Relax, cfg: MiniSlopeConfig,
    rng: np.random.Generator,
) -> ScoopResult:
    """Outcomes [V, F, q, R] from the stage results, with measurement noise on V and F."""
    m, b, ms = world.material, cfg.bucket, cfg.measure
    captured = fail.captured_m3 + pocket.captured_m3
    bank, loose = _load_m3(world, cut, pocket, fail)
    bucket_bank = bank - spilled_m3
    # V is the payload in the bucket's loose measure, as a bucket-volume estimate measures it
    v_true = loose * bucket_bank / bank if bank > 0.0 else 0.0
    rho_g_kn = m.density_kg_m3 * GRAVITY_MPS2 / 1000.0
    f_end = cut.final_cut_force_kn + rho_g_kn * (min(bucket_bank, cut.capacity_m3) + b.failure_load_factor * captured)
    f_true = max(float(cut.station_force_kn.max(initial=0.0)), f_end)
    q_fp = pocket.q_fp_m3 + fail.q_fp_m3 + rel.q_fp_m3
    q_crop = pocket.q_crop_m3 + fail.q_crop_m3 + rel.q_crop_m3
    z_v, z_f = (min(max(float(z), -ms.noise_clip_sigma), ms.noise_clip_sigma) for z in rng.standard_normal(2))
    v_meas = max(0.0, v_true * (1.0 + ms.volume_noise_rel * z_v))
    f_meas = max(0.0, f_true * (1.0 + ms.force_noise_rel * z_f))
    ledger = ScoopLedger(
        cut_m3=cut.cut_m3, captured_m3=captured, spilled_m3=spilled_m3, bucket_m3=bucket_bank,
        left_world_m3=rel.stats.left_world_m3, failure_m3=fail.moved_m3 + pocket.moved_m3, q_footprint_m3=q_fp,
        q_crop_m3=q_crop, capacity_m3=cut.capacity_m3, max_lift_m=cut.max_lift_m, pocket_m3=pocket.moved_m3,
        engaged_m=cut.engaged_m,
    )  # fmt: skip
    return ScoopResult(
        bucket_volume_m3=v_meas, peak_force_kn=f_meas, boundary_flow_m3=q_fp if ms.q_region == "footprint" else q_crop,
        failure_volume_m3=fail.moved_m3 + pocket.moved_m3, bucket_volume_true_m3=v_true, peak_force_true_kn=f_true, ledger=ledger,
        footprint=(cut.labels & FOOTPRINT).view(np.bool_), relax=rel.stats,
    )  # fmt: skip


def scoop(world: World, action: Action, cfg: MiniSlopeConfig, rng: np.random.Generator) -> ScoopResult:
    """Simulate one scoop on ``world`` in place and return its outcomes (module docstring)."""
    cut = _cut(world, action, cfg)
    pocket = _pocket(world, cut, cfg)
    fail = _fail(world, cut, cfg)
    spilled = _spill(world, cut, pocket, fail)
    rel = _relax(world, cut, pocket, fail, cfg)
    return _measure(world, cut, pocket, fail, spilled, rel, cfg, rng)


def settle(world: World, cfg: MiniSlopeConfig, passes: int = 3) -> RelaxStats:
    """Bring the whole world to equilibrium: failure everywhere, then full relaxation (repeated)."""
    n, cell, mat = world.height_m.shape[0], world.cell_size_m, world.material
    labels = np.zeros((n, n), np.uint8)
    tan_beta = math.tan(math.radians(mat.failure_angle_deg))
    sweeps = updates = 0
    left = 0.0
    stats = RelaxStats(0, 0, True, 0.0, (0, 0, 0, 0))
    for _ in range(passes):
        hmin = float(world.height_m.min())
        out = _fail_kernel(world.height_m, world.support_m, world.loosened, labels, 0, n, 0, n,
                           world.cohesion_kpa, world.failure_height_per_kpa, cfg.material.loose_cohesion_drop, tan_beta,
                           math.tan(math.radians(mat.repose_deg)), cell,
                           cfg.failure.path_cells, 0.0, False, hmin, 0, n, 0, n)
        stats = relax(world.height_m, world.support_m, mat.repose_deg, cell, None, cfg.relax.flux_gain,
                      cfg.relax.tol_m, cfg.relax.max_sweeps, world.floor_m)
        sweeps, updates, left = sweeps + stats.sweeps, updates + stats.cell_updates, left + stats.left_world_m3
        if out[0] == 0.0:
            break
    return RelaxStats(sweeps, updates, stats.converged, left, stats.changed_box)


def backfill(world: World, grade_m: np.ndarray, volume_m3: float, cfg: MiniSlopeConfig) -> RelaxStats:
    """Backfill the cells below ``grade_m`` (N, N) (the surface before the dig) with ``volume_m3`` of loose
    spoil, each cell in proportion to its deficit (to grade when the volume suffices); the filled cells
    become loosened and lose their pockets; then relax from their box. The surface looks nearly as
    before the dig, the ground below is now loose fill (hidden). Adds exactly ``volume_m3``."""
    if grade_m.shape != world.height_m.shape:
        raise ValueError(f"grade_m must have shape {world.height_m.shape}, got {grade_m.shape}")
    deficit = np.maximum(grade_m - world.height_m, 0.0)
    total = float(deficit.sum()) * world.cell_size_m**2
    if total <= 0.0 or volume_m3 <= 0.0:
        raise ValueError("backfill needs cells below grade and a positive volume")
    cells = deficit > 0.0
    fill = deficit * min(1.0, volume_m3 / total)
    surplus = volume_m3 - float(fill.sum()) * world.cell_size_m**2
    if surplus > 0.0:
        fill[cells] += surplus / (cells.sum() * world.cell_size_m**2)
    world.height_m += fill
    world.loosened[cells] = 1.0
    world.pocket_m[cells] = 0.0
    rows, cols = np.nonzero(cells)
    n = world.height_m.shape[0]
    box = (max(0, rows.min() - 1), min(n, rows.max() + 2), max(0, cols.min() - 1), min(n, cols.max() + 2))
    return world.settle_region(cfg, box)


_CENTRES: dict[tuple[int, float], np.ndarray] = {}


def _cell_centres(n: int, cell: float) -> np.ndarray:
    """(2, n, n) read-only cell-centre coordinates (y, x) [m], cached per grid."""
    out = _CENTRES.get((n, cell))
    if out is None:
        out = (np.mgrid[0:n, 0:n] + 0.5) * cell
        out.flags.writeable = False
        _CENTRES[(n, cell)] = out
    return out


def sample_action(world: World, cfg: MiniSlopeConfig, rng: np.random.Generator, min_material_m: float = 0.25,
                  near_xy_m: tuple[float, float] | None = None, near_radius_m: float = 3.0,
                  on_pile_m: float = 0.15, avoid: np.ndarray | None = None) -> Action:
    """A random feasible action with the typical ranges (travel 1.5-3.5 m, depth 0.2-0.8 m,
    speed 0.5-2.5 m/s, curl 0-60 deg).

    The entry is a cell with more than ``min_material_m`` above the support, at least 4 m from
    the world edge, within ``near_radius_m`` of ``near_xy_m`` if given, and preferably on the
    pile (``on_pile_m`` above the floor), and not where ``avoid`` (N, N) bool is True; the
    heading points up the slope measured over +-1 m, +-0.5 rad."""
    cell = world.cell_size_m
    h = world.height_m
    n = h.shape[0]
    ok = h - world.support_m > min_material_m
    margin = int(4.0 / cell)
    ok[:margin] = ok[-margin:] = False
    ok[:, :margin] = ok[:, -margin:] = False
    if near_xy_m is not None:
        yy, xx = _cell_centres(n, cell)
        ok &= (xx - near_xy_m[0]) ** 2 + (yy - near_xy_m[1]) ** 2 <= near_radius_m**2
    if avoid is not None:
        ok &= ~avoid
    on_pile = ok & (h > world.floor_m + on_pile_m)
    idx = np.flatnonzero(on_pile if on_pile.any() else ok)
    if idx.size == 0:
        idx = np.flatnonzero(h > world.support_m) if np.any(h > world.support_m) else np.arange(n * n)
    r, c = divmod(int(idx[rng.integers(idx.size)]), n)
    d = int(round(1.0 / cell))
    gx = h[r, min(c + d, n - 1)] - h[r, max(c - d, 0)]
    gy = h[min(r + d, n - 1), c] - h[max(r - d, 0), c]
    heading = math.atan2(gy, gx) + rng.uniform(-0.5, 0.5)
    return Action(
        entry_x_m=(c + 0.5) * cell, entry_y_m=(r + 0.5) * cell, heading_rad=heading,
        travel_m=rng.uniform(1.5, 3.5), depth_m=rng.uniform(0.2, 0.8), speed_mps=rng.uniform(0.5, 2.5),
        curl_deg=rng.uniform(0.0, 60.0),
    )  # fmt: skip
