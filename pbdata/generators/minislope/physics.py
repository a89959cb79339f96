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
4. ``_relax`` - volume-conserving critical-slope relaxation (``relax.py``: whole height quanta,
   so volume changes by exactly what left the world), started from the cells the earlier stages
   changed; cells moved by more than ``loosen_threshold_m`` become loosened, and the loosened
   walls of the cut slump on to the lower loose repose angle for ``_SLUMP_SWEEPS`` sweeps.
5. ``_measure`` - outcomes r = [V, F, q, R] from the simulated state: V the bucket
   volume, F the peak over stations of cutting + load force (and the final load with the
   dynamic weight of failed material), q the net volume that crossed into the footprint
   (or the crop, ``MeasureConfig.q_region``) during failure and relaxation, R the failed
   volume; V and F get multiplicative Gaussian measurement noise (seeded ``rng``).

Ledger: q is the net edge-flux ledger of the region. Because every flux is antisymmetric, the
net flux into a region telescopes to the region's volume change; ``_relax`` accumulates it that
way (exact to round-off); ``relax.relax_numpy_reference(..., ledger_mask=...)`` sums the fluxes
edge by edge and the tests check the two agree.

The compiled kernels of the stages are in ``kernels.py`` (cut, resistance, pocket, failure,
spill) and ``relax.py`` (relaxation); this module holds the stages that call them.

Deterministic given (world, action, rng state): the only random draws are the two noise
samples. ``scoop`` mutates the world in place; copy it first (``World.copy()``) to simulate
several candidate actions from one pre-action state.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from pbdata.generators.minislope.config import MiniSlopeConfig
from pbdata.generators.minislope.kernels import (
    CROP,
    FOOTPRINT,
    _any_nonzero,
    _fail_kernel,
    _gather_mean,
    _label_crop,
    _lip_path,
    _pocket_kernel,
    _remove,
    _resistance_kernel,
    _spill_kernel,
    _station_forces,
    _sweep_cells,
)
from pbdata.generators.minislope.relax import (
    _REGION_MARGIN,
    QUANTUM_M,
    RelaxStats,
    _half_gain,
    _relax_quanta,
    _relax_stage_kernel,
    relax,
)

if TYPE_CHECKING:
    from pbdata.generators.minislope.world import World

GRAVITY_MPS2 = 9.81
CURL_MAX_DEG = 60.0  # paper App. A.1 action normalizer
TRAVEL_MAX_M = 5.0  # paper App. A.1 action normalizer
DEPTH_MAX_M = 1.2  # paper App. A.1 action normalizer
SPEED_MAX_MPS = 2.5  # paper App. A.1 action normalizer

_SLUMP_BAND_CELLS = 3  # loosened ground this near the footprint (0.75 m: the trench walls) slumps on
_SLUMP_SWEEPS = 24  # the walls slump for this many sweeps (the scoop's own time; later scoops' relaxation goes on)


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
class _Moved:
    """What a pocket run-out or a failure moved."""

    moved_m3: float
    captured_m3: float  # the part that fell into the bucket
    q_fp_m3: float  # net volume into the footprint
    q_crop_m3: float  # net volume into the crop
    box: tuple[int, int, int, int]  # changed cells

    @classmethod
    def none(cls) -> _Moved:
        return cls(0.0, 0.0, 0.0, 0.0, (0, 0, 0, 0))

    @classmethod
    def from_kernel(cls, out: tuple, cell_m: float) -> _Moved:
        """From a kernel's (moved, captured, q_fp, q_crop as height sums [m], r0, r1, c0, c1)."""
        a = cell_m * cell_m
        return cls(out[0] * a, out[1] * a, out[2] * a, out[3] * a, tuple(out[4:8]))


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


def _entry_failure_height_m(world: World, rows: np.ndarray, cols: np.ndarray) -> float:
    """Mean failure height of the undisturbed ground under the sweep samples [m] (0 if none on the world)."""
    count, c = _gather_mean(world.cohesion_kpa, rows, cols)
    if count == 0:
        return 0.0
    gamma_kn_m3 = world.material.density_kg_m3 * GRAVITY_MPS2 / 1000.0
    return 4.0 * c / gamma_kn_m3 * math.tan(math.radians(world.material.failure_angle_deg))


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


def _pocket(world: World, cut: _Cut, cfg: MiniSlopeConfig, dry: bool = False) -> _Moved:
    """Run-out of the hidden loose pockets the sweep opened (``_pocket_kernel``)."""
    if cut.box[1] <= cut.box[0] or not _any_nonzero(world.pocket_m):
        return _Moved.none()
    reach = int(math.floor(cfg.material.pocket_reach_m / world.cell_size_m))
    # the pocket runs once the lip has passed: its material lands on the trench floor, not in the bucket
    out = _pocket_kernel(world.height_m, world.support_m, world.loosened, world.pocket_m, world.pocket_id, cut.labels,
                         cut.rows, cut.cols, reach, 0.0, dry)
    return _Moved.from_kernel(out, world.cell_size_m)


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


def _fail(world: World, cut: _Cut, cfg: MiniSlopeConfig) -> _Moved:
    """Localized failure of faces around the footprint that are taller than the hidden failure height."""
    fr0, fr1, fc0, fc1 = cut.box
    if fr1 <= fr0:
        return _Moved.none()
    n, mg, cell, mat = world.height_m.shape[0], cfg.failure.margin_cells, world.cell_size_m, world.material
    out = _fail_kernel(
        world.height_m, world.support_m, world.loosened, cut.labels,
        max(0, fr0 - mg), min(n, fr1 + mg), max(0, fc0 - mg), min(n, fc1 + mg),
        world.cohesion_kpa, world.failure_height_per_kpa, cfg.material.loose_cohesion_drop,
        math.tan(math.radians(mat.failure_angle_deg)),
        math.tan(math.radians(mat.repose_deg)), cell, cfg.failure.path_cells, cfg.bucket.capture_frac, True, cut.hmin_m, fr0, fr1, fc0, fc1,
    )  # fmt: skip
    return _Moved.from_kernel(out, cell)


def _load_m3(world: World, cut: _Cut, pocket: _Moved, fail: _Moved) -> tuple[float, float]:
    """(bank, loose) volume that entered the bucket before spilling [m3]; failed blocks break up and swell."""
    captured = pocket.captured_m3 + fail.captured_m3
    return cut.cut_m3 + captured, cut.cut_loose_m3 + captured * world.material.swell


def _spill(world: World, cut: _Cut, pocket: _Moved, fail: _Moved) -> float:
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


def _relax(world: World, cut: _Cut, pocket: _Moved, fail: _Moved, cfg: MiniSlopeConfig) -> _Relax:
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
                              world.floor_m, _REGION_MARGIN, cfg.material.loosen_threshold_m, drop > 0.0,
                              _SLUMP_SWEEPS, FOOTPRINT, CROP)
    sweeps, updates, converged, left, ur0, ur1, uc0, uc1, fp0, crop0, fp1, crop1 = out
    a = world.cell_size_m**2
    stats = RelaxStats(sweeps, updates, converged, left * QUANTUM_M * a, (ur0, ur1, uc0, uc1))
    return _Relax(stats, (fp1 - fp0) * a, (crop1 - crop0) * a)


def _measure(
    world: World, cut: _Cut, pocket: _Moved, fail: _Moved, spilled_m3: float, rel: _Relax, cfg: MiniSlopeConfig,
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
