"""MiniSlope scoop physics (paper Sec. 5.1): cut, fail, spill, relax, measure.

State (see ``world.py``): surface ``height_m`` and hard ``support_m`` elevation, both
(N, N) float64 indexed ``[row = y, col = x]``; cell (r, c) has its centre at
x = (c + 0.5) * cell, y = (r + 0.5) * cell. Material above the support is movable; the
support is never cut and never moves. Heights are float64 so volume sums (sum of
heights x cell area) are exact to round-off.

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
   of the excess (gain 1 levels the pair exactly to critical), at most the movable material
   above the support of the higher cell, as one antisymmetric flux. Gauss-Seidel over four
   disjoint edge classes (y-edges of even / odd rows, x-edges of even / odd columns), in
   symmetric order (forward on odd sweeps, reversed on even ones); each class is in-place
   and vectorizable. The box re-fits every sweep to the cells changed in the last one plus
   one cell, so work follows the avalanche and stops when a sweep moves nothing (median ~12
   sweeps per scoop). Cells moved by more than ``loosen_threshold_m`` become loosened. Open
   world boundary: a ghost ring at ``floor_m`` absorbs what flows out (``left_world_m3``).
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
import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit, prange

from pbdata.generators.minislope.config import MiniSlopeConfig

if TYPE_CHECKING:
    from pbdata.generators.minislope.world import World

GRAVITY_MPS2 = 9.81
CURL_MAX_DEG = 60.0  # paper App. A.1 action normalizer
TRAVEL_MAX_M = 5.0  # paper App. A.1 action normalizer
DEPTH_MAX_M = 1.2  # paper App. A.1 action normalizer
SPEED_MAX_MPS = 2.5  # paper App. A.1 action normalizer

_REGION_MARGIN = 3  # cells around the relaxation box copied into the kernel's split layout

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
    cells_evaluated: int = -1
    """Cells whose edges the compiled kernel actually evaluated, summed over sweeps (<= ``cell_updates``:
    edge rows known to move nothing are skipped); -1 where not tracked (numpy reference) [-]."""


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
    """Volume removed from the world into the bucket = cut + captured - spilled (= noise-free V) [m3]."""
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
# relaxation kernels
# --------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _edges(xa, xb, sa_, sb_, fb, crit, half_gain, tol):
    """Topple the disjoint edges (xa[k], xb[k]) in place (contiguous views); fb[k] = flux; count toppled.

    The higher cell gives ``half_gain`` x (excess drop), at most its movable material, if the
    excess exceeds ``tol``; the clamps keep both cells on or above their supports (they bind
    only by round-off, when the whole movable layer leaves). Written so LLVM vectorizes it:
    views (non-negative indices), no float reduction (an int count instead)."""
    cnt = 0
    for k in range(xa.shape[0]):
        a = xa[k]
        b = xb[k]
        sa = sa_[k]
        sb = sb_[k]
        d = a - b
        ex = abs(d) - crit
        pos = d > 0.0
        mov = (a - sa) if pos else (b - sb)
        f = min(half_gain * ex, mov)
        f = f if ex > tol else 0.0
        f = max(f, 0.0)
        fs = f if pos else -f
        xa[k] = max(a - fs, sa)
        xb[k] = max(b + fs, sb)
        fb[k] = f
        cnt += f > 0.0
    return cnt


@njit(cache=True, inline="always")
def _edge_run(hs, ss, ia, ib, m, fb, col, dx, box, crit, half_gain, tol):
    """Topple the edges (hs[ia + k], hs[ib + k]), k < m, of the flat split arrays; widen ``box``.

    Edge k joins the cells of columns col + 2k and col + 2k + dx. If any toppled, only the
    columns outside the sweep's running column range box[2:4] are scanned (from the ends),
    so tracking the changed box costs one store per edge. Returns the count toppled."""
    if m <= 0:
        return 0
    cnt = _edges(hs[ia : ia + m], hs[ib : ib + m], ss[ia : ia + m], ss[ib : ib + m], fb[:m], crit, half_gain, tol)
    if cnt > 0:
        for k in range(m):
            if col + 2 * k >= box[2]:
                break
            if fb[k] > 0.0:
                box[2] = col + 2 * k
                break
        for k in range(m - 1, -1, -1):
            if col + 2 * k + dx <= box[3]:
                break
            if fb[k] > 0.0:
                box[3] = col + 2 * k + dx
                break
    return cnt


# per region row bookkeeping of the skip rule (``_relax_kernel``): columns of ``rs``
_STAMP, _EVX, _XC0, _XC1, _EVY, _YC0, _YC1 = 0, 1, 2, 3, 4, 5, 6


@njit(cache=True)
def _row_state(rows):
    """(rows, 7) int64: stamp 0 (last topple touching the row), evaluation clocks -1 (never evaluated)."""
    rs = np.zeros((rows, 7), np.int64)
    rs[:, _EVX] = -1
    rs[:, _EVY] = -1
    return rs


@njit(cache=True, inline="always")
def _y_block(hs, ss, fb, box, rs, ck, r0, r1, c0, c1, first, R0, C0, W, crit, half_gain, tol):
    """Both y-edge classes of the box, rows of parity ``first`` first; widens the changed ``box``.

    Each region row is [E | O]: E[j] is column C0 + 2j, O[j] is column C0 + 2j + 1; a y-edge
    row pairs E with E and O with O of rows r and r + 1. Fused in one pass over the rows: at
    each row r of parity ``first`` the first-class edge row (r, r + 1) is toppled, then the
    second-class edge row (r - 1, r), whose cells the first class has then finished with;
    this equals running the two classes one after the other. An edge row is skipped when it
    is known to move nothing (``_relax_kernel``: skip rule)."""
    we = (W + 1) >> 1
    e0, e1 = (c0 - C0 + 1) >> 1, (c1 - C0 + 1) >> 1
    o0, o1 = (c0 - C0) >> 1, (c1 - C0) >> 1
    for r in range(r0 + ((r0 + first) & 1), r1, 2):
        for second in range(2):
            rr = r - second
            if rr < r0 or rr + 1 >= r1:
                continue
            i = rr - R0
            ev = rs[i, _EVY]
            if rs[i, _STAMP] < ev and rs[i + 1, _STAMP] < ev and c0 >= rs[i, _YC0] and c1 <= rs[i, _YC1]:
                continue
            ck[0] += 1
            rs[i, _EVY], rs[i, _YC0], rs[i, _YC1] = ck[0], c0, c1
            ck[1] += c1 - c0
            a, b = (rr - R0) * W, (rr + 1 - R0) * W
            n1 = _edge_run(hs, ss, a + e0, b + e0, e1 - e0, fb, C0 + 2 * e0, 0, box, crit, half_gain, tol)
            n1 += _edge_run(hs, ss, a + we + o0, b + we + o0, o1 - o0, fb, C0 + 2 * o0 + 1, 0, box, crit, half_gain,
                            tol)
            if n1 > 0:
                box[0], box[1] = min(box[0], rr), max(box[1], rr + 1)
                rs[i, _STAMP] = rs[i + 1, _STAMP] = ck[0]


@njit(cache=True, inline="always")
def _x_block(hs, ss, fb, box, rs, ck, r0, r1, c0, c1, first_odd, R0, C0, W, crit, half_gain, tol):
    """Both x-edge classes of the box, the ``first_odd`` class first, row by row (rows are independent).

    Edges (c, c + 1) pair E[j] with O[j] for even c and O[j] with E[j + 1] for odd c. A row is
    skipped when it is known to move nothing (``_relax_kernel``: skip rule)."""
    we = (W + 1) >> 1
    jo0, jo1 = (c0 - C0) >> 1, (c1 - C0 - 1) >> 1
    je0, je1 = (c0 - C0 + 1) >> 1, (c1 - C0) >> 1
    for r in range(r0, r1):
        i = r - R0
        if rs[i, _STAMP] < rs[i, _EVX] and c0 >= rs[i, _XC0] and c1 <= rs[i, _XC1]:
            continue
        ck[0] += 1
        rs[i, _EVX], rs[i, _XC0], rs[i, _XC1] = ck[0], c0, c1
        ck[1] += c1 - c0
        a = (r - R0) * W
        n1 = 0
        for t in range(2):
            odd = first_odd if t == 0 else not first_odd
            if odd:
                n1 += _edge_run(hs, ss, a + we + jo0, a + 1 + jo0, jo1 - jo0, fb, C0 + 2 * jo0 + 1, 1, box, crit,
                                half_gain, tol)
            else:
                n1 += _edge_run(hs, ss, a + je0, a + we + je0, je1 - je0, fb, C0 + 2 * je0, 1, box, crit, half_gain,
                                tol)
        if n1 > 0:
            box[0], box[1] = min(box[0], r), max(box[1], r)
            rs[i, _STAMP] = ck[0]


@njit(cache=True)
def _sink_pass(hs, ss, r0, r1, c0, c1, nr, nc, R0, C0, W, crit, half_gain, tol, floor_m):
    """Open boundary: a ghost ring at ``floor_m`` absorbs what topples out of the box's world-edge cells.

    Sides in the order top, bottom, left, right. Returns (outflow height sum m, changed box)."""
    big = 1 << 30
    cr0, cr1, cc0, cc1 = big, -1, big, -1
    we = (W + 1) >> 1
    left = 0.0
    for side in range(4):
        if side == 0 and r0 == 0:
            n_cells, fixed = c1 - c0, 0
        elif side == 1 and r1 == nr:
            n_cells, fixed = c1 - c0, nr - 1
        elif side == 2 and c0 == 0:
            n_cells, fixed = r1 - r0, 0
        elif side == 3 and c1 == nc:
            n_cells, fixed = r1 - r0, nc - 1
        else:
            continue
        for i in range(n_cells):
            r, c = (fixed, c0 + i) if side < 2 else (r0 + i, fixed)
            idx = (r - R0) * W + ((c - C0) >> 1) + (we if (c - C0) & 1 else 0)
            a = hs[idx]
            sa = ss[idx]
            ex = (a - floor_m) - crit
            f = min(half_gain * ex, a - sa)
            f = f if ex > tol else 0.0
            f = max(f, 0.0)
            if f > 0.0:
                hs[idx] = max(a - f, sa)
                left += f
                cr0, cr1, cc0, cc1 = min(cr0, r), max(cr1, r), min(cc0, c), max(cc1, c)
    return left, (cr0, cr1, cc0, cc1)


@njit(cache=True)
def _to_split(src, dst, r0, r1, R0, C0, W):
    """Copy rows [r0, r1) of src[:, C0:C0 + W] into the split region rows [E | O] (E = even, O = odd columns)."""
    we = (W + 1) >> 1
    for r in range(r0, r1):
        row = src[r]
        out = dst[(r - R0) * W : (r - R0 + 1) * W]
        for k in range(W >> 1):
            out[k] = row[C0 + 2 * k]
            out[we + k] = row[C0 + 2 * k + 1]
        if W & 1:
            out[we - 1] = row[C0 + W - 1]


@njit(cache=True)
def _from_split(dst, src, r0, r1, R0, C0, W):
    """Inverse of ``_to_split`` for rows [r0, r1)."""
    we = (W + 1) >> 1
    for r in range(r0, r1):
        row = dst[r]
        inp = src[(r - R0) * W : (r - R0 + 1) * W]
        for k in range(W >> 1):
            row[C0 + 2 * k] = inp[k]
            row[C0 + 2 * k + 1] = inp[we + k]
        if W & 1:
            row[C0 + W - 1] = inp[we - 1]


@njit(cache=True, fastmath={"nnan", "ninf"})  # finite inputs: exact; lets LLVM use min/max instructions
def _relax_kernel(h, s, crit, half_gain, tol, r0, r1, c0, c1, max_sweeps, floor_m, margin):
    """Relax ``h`` in place from the box [r0, r1) x [c0, c1), re-fitting the box every sweep.

    Work runs on a copy of a region (box + ``margin``, regrown when the box reaches its edge)
    with each row stored as [even columns | odd columns], so all four edge classes are
    contiguous, in-place pairs: y-edges pair a row with the next; x-edges (c, c + 1) pair
    E[k] with O[k] for even c and O[k] with E[k + 1] for odd c (column parity is absolute;
    the region starts on an even column). Only edges with both cells in the box are touched,
    so the region is a storage window and results do not depend on ``margin``. Skip rule: an
    edge's update is a function of its two cells only, so an edge row whose last evaluation
    moved nothing, over a column range covering the current one, and none of whose cells has
    changed since (per-row clocks ``rs``) would move nothing again; it is skipped, which
    leaves every result bit-identical. Returns
    (sweeps, cell_updates, converged, left_sum_m, ur0, ur1, uc0, uc1, cells_evaluated): cell_updates sums the
    box area over sweeps, left_sum_m the summed outflow through the world boundary, u* the
    half-open box of all changed cells, and cells_evaluated the cells whose edges were
    evaluated (about half the summed widths of the x- and y-edge rows evaluated)."""
    nr, nc = h.shape
    big = 1 << 30
    ur0, ur1, uc0, uc1 = big, -1, big, -1
    sweeps = 0
    updates = 0
    evaluated = 0
    left = 0.0
    converged = False
    if r1 - r0 < 1 or c1 - c0 < 1:
        return 0, 0, True, 0.0, 0, 0, 0, 0, 0
    grow = margin
    R0, R1 = max(0, r0 - grow), min(nr, r1 + grow)
    C0, C1 = max(0, c0 - grow), min(nc, c1 + grow)
    C0 -= C0 & 1
    W = C1 - C0
    hs = np.empty((R1 - R0) * W)
    ss = np.empty((R1 - R0) * W)
    fb = np.empty(W)
    rs = _row_state(R1 - R0)
    ck = np.zeros(2, np.int64)  # clock, summed widths of the edge rows evaluated
    _to_split(h, hs, R0, R1, R0, C0, W)
    _to_split(s, ss, R0, R1, R0, C0, W)
    while sweeps < max_sweeps:
        sweeps += 1
        updates += (r1 - r0) * (c1 - c0)
        box = np.array([big, -1, big, -1])  # changed rows / columns, inclusive
        # symmetric ordering: odd sweeps y-even y-odd x-even x-odd, even sweeps the reverse
        forward = (sweeps & 1) == 1
        for q in range(2):
            if (q == 0) == forward:
                _y_block(hs, ss, fb, box, rs, ck, r0, r1, c0, c1, 0 if forward else 1, R0, C0, W, crit, half_gain, tol)
            else:
                _x_block(hs, ss, fb, box, rs, ck, r0, r1, c0, c1, not forward, R0, C0, W, crit, half_gain, tol)
        cr0, cr1, cc0, cc1 = box[0], box[1], box[2], box[3]
        if r0 == 0 or c0 == 0 or r1 == nr or c1 == nc:
            out, sb = _sink_pass(hs, ss, r0, r1, c0, c1, nr, nc, R0, C0, W, crit, half_gain, tol, floor_m)
            left += out
            cr0, cr1, cc0, cc1 = min(cr0, sb[0]), max(cr1, sb[1]), min(cc0, sb[2]), max(cc1, sb[3])
            if sb[1] >= 0:  # the rows whose boundary cells drained changed (a superset is safe)
                ck[0] += 1
                rs[sb[0] - R0 : sb[1] + 1 - R0, _STAMP] = ck[0]
        if cr1 < 0:
            converged = True
            break
        ur0, ur1, uc0, uc1 = min(ur0, cr0), max(ur1, cr1 + 1), min(uc0, cc0), max(uc1, cc1 + 1)
        # next box: cells changed in this sweep, dilated by one (the edges touching them)
        r0, r1 = max(0, cr0 - 1), min(nr, cr1 + 2)
        c0, c1 = max(0, cc0 - 1), min(nc, cc1 + 2)
        if r0 < R0 or r1 > R1 or c0 < C0 or c1 > C1:
            # the avalanche reached the region edge: write back, double the margin, re-split
            _from_split(h, hs, R0, R1, R0, C0, W)
            grow *= 2
            R0, R1 = max(0, min(r0, ur0) - grow), min(nr, max(r1, ur1) + grow)
            C0, C1 = max(0, min(c0, uc0) - grow), min(nc, max(c1, uc1) + grow)
            C0 -= C0 & 1
            W = C1 - C0
            hs = np.empty((R1 - R0) * W)
            ss = np.empty((R1 - R0) * W)
            fb = np.empty(W)
            rs = _row_state(R1 - R0)
            _to_split(h, hs, R0, R1, R0, C0, W)
            _to_split(s, ss, R0, R1, R0, C0, W)
    evaluated += ck[1] // 2
    if ur1 < 0:
        return sweeps, updates, converged, left, 0, 0, 0, 0, evaluated
    _from_split(h, hs, ur0, ur1, R0, C0, W)
    return sweeps, updates, converged, left, ur0, ur1, uc0, uc1, evaluated


@njit(cache=True, parallel=True)
def _relax_batch_kernel(h, s, crit, half_gain, tol, boxes, max_sweeps, floor_m, margin, out):
    """``_relax_kernel`` on B independent worlds h[b], s[b] (B, N, N), spread over the threads (prange).

    Each world runs exactly the serial kernel, so results equal B separate ``relax`` calls.
    out[b] = (sweeps, cell_updates, converged, left_sum_m, ur0, ur1, uc0, uc1, cells_evaluated) as float64."""
    for b in prange(h.shape[0]):
        sw, up, cv, lf, a0, a1, a2, a3, ev = _relax_kernel(h[b], s[b], crit[b], half_gain, tol, boxes[b, 0],
                                                           boxes[b, 1], boxes[b, 2], boxes[b, 3], max_sweeps,
                                                           floor_m[b], margin)
        out[b, 0], out[b, 1], out[b, 2], out[b, 3] = sw, up, cv, lf
        out[b, 4], out[b, 5], out[b, 6], out[b, 7], out[b, 8] = a0, a1, a2, a3, ev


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
    invariant between scoops) and ``height_m >= support_m`` everywhere. Compiled kernel; see the
    module docstring for the rule."""
    _check_field("height_m", height_m)
    _check_field("support_m", support_m, height_m.shape)
    if np.any(height_m < support_m):
        raise ValueError("height_m must be >= support_m everywhere (material cannot lie below the support)")
    r0, r1, c0, c1 = _box(box, height_m.shape)
    crit = cell_size_m * math.tan(math.radians(repose_deg))
    out = _relax_kernel(height_m, support_m, crit, 0.5 * flux_gain, tol_m, r0, r1, c0, c1, int(max_sweeps), floor_m,
                        _REGION_MARGIN)
    sweeps, updates, converged, left, ur0, ur1, uc0, uc1, evaluated = out
    return RelaxStats(int(sweeps), int(updates), bool(converged), float(left) * cell_size_m**2, (ur0, ur1, uc0, uc1),
                      int(evaluated))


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
    crit = cell_size_m * np.tan(np.radians(np.broadcast_to(np.asarray(repose_deg, np.float64), (nb,))))
    floor = np.ascontiguousarray(np.broadcast_to(np.asarray(floor_m, np.float64), (nb,)))
    out = np.zeros((nb, 9))
    _relax_batch_kernel(height_m, support_m, np.ascontiguousarray(crit), 0.5 * flux_gain, tol_m, bx, int(max_sweeps),
                        floor, _REGION_MARGIN, out)
    area = cell_size_m**2
    return [RelaxStats(int(o[0]), int(o[1]), bool(o[2]), float(o[3]) * area, (int(o[4]), int(o[5]), int(o[6]), int(o[7])),
                       int(o[8])) for o in out]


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
    """REFERENCE ONLY (tests, benchmarks): plain-numpy relaxation with the same update rule.

    Same edge classes, order, box re-fitting and boundary as ``relax``; each class is one
    vectorized numpy update. Returns (stats, ledger_m3) where ledger_m3 sums the signed
    edge fluxes into the cells where ``ledger_mask`` (N, N) bool is True, edge by edge."""
    _check_field("height_m", height_m)
    _check_field("support_m", support_m, height_m.shape)
    h, s = height_m, support_m
    nr, nc = h.shape
    r0, r1, c0, c1 = _box(box, h.shape)
    crit = cell_size_m * math.tan(math.radians(repose_deg))
    half_gain = 0.5 * flux_gain
    w = np.zeros(h.shape) if ledger_mask is None else ledger_mask.astype(np.float64)
    ledger = 0.0
    big = 1 << 30
    ur0, ur1, uc0, uc1 = big, -1, big, -1
    sweeps = updates = 0
    left = 0.0
    converged = False

    def topple(a, b, sa, sb):
        d = a - b
        ex = np.abs(d) - crit
        pos = d > 0.0
        f = np.minimum(half_gain * ex, np.where(pos, a - sa, b - sb))
        f = np.maximum(np.where(ex > tol_m, f, 0.0), 0.0)
        fs = np.where(pos, f, -f)
        return np.maximum(a - fs, sa), np.maximum(b + fs, sb), f > 0.0, fs

    while sweeps < max_sweeps:
        if r1 - r0 < 1 or c1 - c0 < 1:
            converged = True
            break
        sweeps += 1
        updates += (r1 - r0) * (c1 - c0)
        chg = np.zeros(h.shape, bool)
        for q in range(4):
            k = q if (sweeps & 1) == 1 else 3 - q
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
            na, nb, act, f_ab = topple(h[ia], h[ib], s[ia], s[ib])
            h[ia], h[ib] = na, nb
            chg[ia] |= act
            chg[ib] |= act
            ledger += float(np.sum(f_ab * (w[ib] - w[ia])))
        if r0 == 0 or c0 == 0 or r1 == nr or c1 == nc:
            sides = ((r0 == 0, (0, slice(c0, c1))), (r1 == nr, (nr - 1, slice(c0, c1))),
                     (c0 == 0, (slice(r0, r1), 0)), (c1 == nc, (slice(r0, r1), nc - 1)))
            for on, idx in sides:
                if not on:
                    continue
                a, sa = h[idx], s[idx]
                ex = (a - floor_m) - crit
                f = np.maximum(np.where(ex > tol_m, np.minimum(half_gain * ex, a - sa), 0.0), 0.0)
                act = f > 0.0
                h[idx] = np.where(act, np.maximum(a - f, sa), a)
                left += float(np.sum(f))
                ledger -= float(np.sum(f * w[idx]))
                chg[idx] |= act
        rows, cols = np.nonzero(chg)
        if rows.size == 0:
            converged = True
            break
        cr0, cr1, cc0, cc1 = rows.min(), rows.max(), cols.min(), cols.max()
        ur0, ur1, uc0, uc1 = min(ur0, cr0), max(ur1, cr1 + 1), min(uc0, cc0), max(uc1, cc1 + 1)
        r0, r1 = max(0, cr0 - 1), min(nr, cr1 + 2)
        c0, c1 = max(0, cc0 - 1), min(nc, cc1 + 2)
    if ur1 < 0:
        ur0, ur1, uc0, uc1 = 0, 0, 0, 0
    area = cell_size_m**2
    stats = RelaxStats(int(sweeps), int(updates), bool(converged), left * area, (int(ur0), int(ur1), int(uc0), int(uc1)))
    return stats, ledger * area


def max_excess_m(height_m: np.ndarray, support_m: np.ndarray, repose_deg: float, cell_size_m: float) -> float:
    """Largest drop above the critical drop over all edges whose higher cell has movable material [m]."""
    crit = cell_size_m * math.tan(math.radians(repose_deg))
    worst = -np.inf
    for a, b, sa, sb in (
        (height_m[:-1], height_m[1:], support_m[:-1], support_m[1:]),
        (height_m[:, :-1], height_m[:, 1:], support_m[:, :-1], support_m[:, 1:]),
    ):
        d = a - b
        movable = np.where(d > 0, a - sa, b - sb) > 0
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
def _cross_section(h, s, loos, rows, cols, k, z, drop):
    """Cut depth summed over the lateral samples of station k for lip elevation z: (plain, resistance-weighted)."""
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
            aw += d * (1.0 - drop * loos[r, c])
    return a, aw


@njit(cache=True)
def _station_forces(h, s, loos, rows, cols, zb, du, dv, k_cut, loose_cut_drop, sf, breakout_kn, rho_g_kn, capacity):
    """Force at each station (cutting + load weight); lifts zb in place where it would exceed breakout.

    The cut cross-section is taken on the pre-scoop surface; the load is the swept volume so
    far, capped at the capacity. Returns (force_kn (n_st,), last cutting force kN, max lift m)."""
    n_st, n_lat = rows.shape
    load = 0.0
    force = np.zeros(n_st)
    max_lift = 0.0
    f_cut = 0.0
    for k in range(n_st):
        a, aw = _cross_section(h, s, loos, rows, cols, k, zb[k], loose_cut_drop)
        w_kn = rho_g_kn * min(load, capacity)
        f_cut = k_cut * aw * dv * sf
        if f_cut + w_kn > breakout_kn:
            allow = breakout_kn - w_kn
            lo = 0.0
            hi = 0.0
            for m in range(n_lat):
                if rows[k, m] >= 0:
                    hi = max(hi, h[rows[k, m], cols[k, m]] - zb[k])
            for _ in range(20):  # bisection on the lift
                mid = 0.5 * (lo + hi)
                _, aw2 = _cross_section(h, s, loos, rows, cols, k, zb[k] + mid, loose_cut_drop)
                if k_cut * aw2 * dv * sf > allow:
                    lo = mid
                else:
                    hi = mid
            zb[k] += hi
            max_lift = max(max_lift, hi)
            a, aw = _cross_section(h, s, loos, rows, cols, k, zb[k], loose_cut_drop)
            f_cut = k_cut * aw * dv * sf
        force[k] = f_cut + w_kn
        load += a * dv * du
    return force, f_cut, max_lift


@njit(cache=True)
def _remove(h, s, loos, labels, rows, cols, zb, du, travel, spill_len):
    """Lower every swept cell to the lowest lip elevation that passed it (not below support).

    Labels footprint (bit 1) and lip-zone (bit 2) cells and marks them loosened. Returns
    (removed height sum m, footprint box fr0, fr1, fc0, fc1, lowest footprint height m)."""
    n = h.shape[0]
    removed = 0.0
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
    return removed, fr0, fr1, fc0, fc1, hmin


@njit(cache=True)
def _label_crop(labels, ex, ey, ch, sh, cell, u0, u1, v0, v1):
    """Set bit 4 on cells whose centre lies in the crop rectangle [u0, u1] x [v0, v1]; returns its box."""
    n = labels.shape[0]
    ext = max(abs(u0), abs(u1)) + max(abs(v0), abs(v1))
    r0 = max(0, int(math.floor((ey - ext) / cell)))
    r1 = min(n, int(math.ceil((ey + ext) / cell)) + 1)
    c0 = max(0, int(math.floor((ex - ext) / cell)))
    c1 = min(n, int(math.ceil((ex + ext) / cell)) + 1)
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
def _fail_kernel(h, s, loos, labels, r0, r1, c0, c1, h_fail, loose_coh_drop, tan_beta, tan_phi, cell, path_cells,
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
            hf = h_fail * (1.0 - loose_coh_drop * loos[r, c])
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


def bucket_capacity_m3(curl_deg: float, repose_deg: float, cfg: MiniSlopeConfig) -> float:
    """Capacity = struck x (1 + curl gain x curl / 60) + heaped volume x tan(repose) [m3]."""
    b = cfg.bucket
    return b.struck_capacity_m3 * (1.0 + b.curl_capacity_gain * curl_deg / CURL_MAX_DEG) + (
        b.heap_capacity_m3 * math.tan(math.radians(repose_deg))
    )


def _cut(world: World, action: Action, cfg: MiniSlopeConfig) -> _Cut:
    """Geometric removal along the sweep with the breakout-force lift; labels footprint, lip and crop cells."""
    m, b, sn = world.material, cfg.bucket, cfg.sensing
    h, cell, n = world.height_m, world.cell_size_m, world.height_m.shape[0]
    ch, sh = math.cos(action.heading_rad), math.sin(action.heading_rad)
    n_st = max(2, math.ceil(action.travel_m / b.station_step_m) + 1)
    du = action.travel_m / (n_st - 1)
    n_lat = max(1, math.ceil(b.width_m / b.lateral_step_m))
    dv = b.width_m / n_lat
    capacity = bucket_capacity_m3(action.curl_deg, m.repose_deg, cfg)
    rho_g_kn = m.density_kg_m3 * GRAVITY_MPS2 / 1000.0
    labels = np.zeros((n, n), np.uint8)
    crop_box = _label_crop(labels, action.entry_x_m, action.entry_y_m, ch, sh, cell, sn.u0_m, sn.u0_m + sn.length_m,
                           sn.v0_m, sn.v0_m + sn.width_m)
    rows, cols = _sweep_cells(n, action.entry_x_m, action.entry_y_m, ch, sh, n_st, du, n_lat, dv, b.width_m, cell)
    l_curl = b.curl_lift_frac * action.travel_m * action.curl_deg / CURL_MAX_DEG
    zb, ok = _lip_path(h, rows, cols, du, action.travel_m, action.depth_m, b.penetration_m, l_curl)
    if not ok:
        return _Cut(labels, 0.0, np.zeros(1), 0.0, 0.0, capacity, (0, 0, 0, 0), math.inf, crop_box)
    sf = 1.0 + b.speed_force_gain_s_per_m * action.speed_mps
    force, f_last, lift = _station_forces(h, world.support_m, world.loosened, rows, cols, zb, du, dv, m.cutting_kpa,
                                          cfg.material.loose_cutting_drop, sf, b.breakout_force_kn, rho_g_kn, capacity)
    removed, fr0, fr1, fc0, fc1, hmin = _remove(h, world.support_m, world.loosened, labels, rows, cols, zb, du,
                                                action.travel_m, b.spill_length_m)
    label_box = (min(fr0, crop_box[0]), max(fr1, crop_box[1]), min(fc0, crop_box[2]), max(fc1, crop_box[3]))
    return _Cut(labels, removed * cell * cell, force, f_last, lift, capacity, (fr0, fr1, fc0, fc1), hmin, label_box)


def _fail(world: World, cut: _Cut, cfg: MiniSlopeConfig) -> _Fail:
    """Localized failure of faces around the footprint that are taller than the hidden failure height."""
    fr0, fr1, fc0, fc1 = cut.box
    if fr1 <= fr0:
        return _Fail(0.0, 0.0, 0.0, 0.0, (0, 0, 0, 0))
    n, mg, cell, mat = world.height_m.shape[0], cfg.failure.margin_cells, world.cell_size_m, world.material
    out = _fail_kernel(
        world.height_m, world.support_m, world.loosened, cut.labels,
        max(0, fr0 - mg), min(n, fr1 + mg), max(0, fc0 - mg), min(n, fc1 + mg),
        mat.failure_height_m, cfg.material.loose_cohesion_drop, math.tan(math.radians(mat.failure_angle_deg)),
        math.tan(math.radians(mat.repose_deg)), cell, cfg.failure.path_cells, cfg.bucket.capture_frac, True, cut.hmin_m, fr0, fr1, fc0, fc1,
    )  # fmt: skip
    moved, captured, q_fp, q_crop, br0, br1, bc0, bc1 = out
    a = cell * cell
    return _Fail(moved * a, captured * a, q_fp * a, q_crop * a, (br0, br1, bc0, bc1))


def _spill(world: World, cut: _Cut, fail: _Fail) -> float:
    """Return load above capacity to the lip cells; returns the spilled volume [m3]."""
    excess = cut.cut_m3 + fail.captured_m3 - cut.capacity_m3
    if excess <= 0.0:
        return 0.0
    fr0, fr1, fc0, fc1 = cut.box
    cell = world.cell_size_m
    if not _spill_kernel(world.height_m, world.loosened, cut.labels, fr0, fr1, fc0, fc1, excess / (cell * cell)):
        return 0.0
    return excess


def _relax(world: World, cut: _Cut, fail: _Fail, cfg: MiniSlopeConfig) -> _Relax:
    """Critical-slope relaxation starting from the cells the cut, failure and spill changed."""
    n = world.height_m.shape[0]
    fr0, fr1, fc0, fc1 = cut.box
    if fr1 <= fr0:
        return _Relax(RelaxStats(0, 0, True, 0.0, (0, 0, 0, 0)), 0.0, 0.0)
    br0, br1, bc0, bc1 = fail.box
    r0, r1 = max(0, min(fr0, br0) - 1), min(n, max(fr1, br1) + 1)
    c0, c1 = max(0, min(fc0, bc0) - 1), min(n, max(fc1, bc1) + 1)
    mg = cfg.failure.margin_cells
    loose_box = (max(0, fr0 - mg), min(n, fr1 + mg), max(0, fc0 - mg), min(n, fc1 + mg))
    rc = cfg.relax
    crit = world.cell_size_m * math.tan(math.radians(world.material.repose_deg))
    h = world.height_m
    # the volume change of the labelled regions is the net edge-flux ledger (antisymmetric fluxes telescope)
    fp0, crop0 = _region_sums(h, cut.labels, *cut.label_box)
    lr0, lr1, lc0, lc1 = loose_box
    before = h[lr0:lr1, lc0:lc1].copy()
    out = _relax_kernel(h, world.support_m, crit, 0.5 * rc.flux_gain, rc.tol_m, r0, r1, c0, c1, rc.max_sweeps,
                        world.floor_m, _REGION_MARGIN)
    _mark_loosened(h, before, lr0, lc0, world.loosened, cfg.material.loosen_threshold_m)
    fp1, crop1 = _region_sums(h, cut.labels, *cut.label_box)
    sweeps, updates, converged, left, ur0, ur1, uc0, uc1, evaluated = out
    a = world.cell_size_m**2
    stats = RelaxStats(sweeps, updates, converged, left * a, (ur0, ur1, uc0, uc1), evaluated)
    return _Relax(stats, (fp1 - fp0) * a, (crop1 - crop0) * a)


def _measure(
    world: World, cut: _Cut, fail: _Fail, spilled_m3: float, rel: _Relax, cfg: MiniSlopeConfig,
    rng: np.random.Generator,
) -> ScoopResult:
    """Outcomes [V, F, q, R] from the stage results, with measurement noise on V and F."""
    m, b, ms = world.material, cfg.bucket, cfg.measure
    v_true = cut.cut_m3 + fail.captured_m3 - spilled_m3
    rho_g_kn = m.density_kg_m3 * GRAVITY_MPS2 / 1000.0
    f_end = cut.final_cut_force_kn + rho_g_kn * (min(v_true, cut.capacity_m3) + b.failure_load_factor * fail.captured_m3)
    f_true = max(float(cut.station_force_kn.max(initial=0.0)), f_end)
    q_fp = fail.q_fp_m3 + rel.q_fp_m3
    q_crop = fail.q_crop_m3 + rel.q_crop_m3
    z = np.clip(rng.standard_normal(2), -ms.noise_clip_sigma, ms.noise_clip_sigma)
    v_meas = max(0.0, v_true * (1.0 + ms.volume_noise_rel * z[0]))
    f_meas = max(0.0, f_true * (1.0 + ms.force_noise_rel * z[1]))
    ledger = ScoopLedger(
        cut_m3=cut.cut_m3, captured_m3=fail.captured_m3, spilled_m3=spilled_m3, bucket_m3=v_true,
        left_world_m3=rel.stats.left_world_m3, failure_m3=fail.moved_m3, q_footprint_m3=q_fp, q_crop_m3=q_crop,
        capacity_m3=cut.capacity_m3, max_lift_m=cut.max_lift_m,
    )  # fmt: skip
    return ScoopResult(
        bucket_volume_m3=v_meas, peak_force_kn=f_meas, boundary_flow_m3=q_fp if ms.q_region == "footprint" else q_crop,
        failure_volume_m3=fail.moved_m3, bucket_volume_true_m3=v_true, peak_force_true_kn=f_true, ledger=ledger,
        footprint=(cut.labels & FOOTPRINT).view(np.bool_), relax=rel.stats,
    )  # fmt: skip


def scoop(world: World, action: Action, cfg: MiniSlopeConfig, rng: np.random.Generator) -> ScoopResult:
    """Simulate one scoop on ``world`` in place and return its outcomes (module docstring)."""
    cut = _cut(world, action, cfg)
    fail = _fail(world, cut, cfg)
    spilled = _spill(world, cut, fail)
    rel = _relax(world, cut, fail, cfg)
    return _measure(world, cut, fail, spilled, rel, cfg, rng)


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
                           mat.failure_height_m, cfg.material.loose_cohesion_drop, tan_beta,
                           math.tan(math.radians(mat.repose_deg)), cell,
                           cfg.failure.path_cells, 0.0, False, hmin, 0, n, 0, n)
        stats = relax(world.height_m, world.support_m, mat.repose_deg, cell, None, cfg.relax.flux_gain,
                      cfg.relax.tol_m, cfg.relax.max_sweeps, world.floor_m)
        sweeps, updates, left = sweeps + stats.sweeps, updates + stats.cell_updates, left + stats.left_world_m3
        if out[0] == 0.0:
            break
    return RelaxStats(sweeps, updates, stats.converged, left, stats.changed_box)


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
                  on_pile_m: float = 0.15) -> Action:
    """A random feasible action with the typical ranges (travel 1.5-3.5 m, depth 0.2-0.8 m,
    speed 0.5-2.5 m/s, curl 0-60 deg).

    The entry is a cell with more than ``min_material_m`` above the support, at least 4 m from
    the world edge, within ``near_radius_m`` of ``near_xy_m`` if given, and preferably on the
    pile (``on_pile_m`` above the floor); the heading points up the slope measured over
    +-1 m, +-0.5 rad."""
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
