"""MiniSlope configuration: one nested, frozen dataclass per run (SPEC §5, paper Sec. 5.1).

``MiniSlopeConfig`` groups the world grid and geometry family, the per-world material
ranges, the bucket, relaxation, failure, measurement and sensing settings. Every field
has its unit in its name and a docstring; ``__post_init__`` validates with messages like
``ValueError("depth_m must be in (0, 1.2], got 3.0")``. ``to_dict()`` gives JSON-able
nested dicts (tuples become lists) and ``from_dict()`` rebuilds the config, raising on
unknown keys (both from ``pbdata.config.Config``), so the final config can be stored with every dataset.

Range fields are ``(low, high)`` pairs; a world draws its value uniformly from the range.
"""

from __future__ import annotations

import dataclasses

from pbdata.config import Config
from pbdata.config import check_in as _in
from pbdata.config import check_range as _range

GEOMETRY_KINDS = ("heap", "ramp", "ridge", "face")
Q_REGIONS = ("footprint", "crop")


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """World grid and the seeded pile-geometry family (heaps, ramps, ridges, dug faces)."""

    cell_count: int = 120
    """Cells per side of the square world map [-]; 120 x 0.25 m = 30 m (paper App. A.2)."""
    cell_size_m: float = 0.25
    """World cell size [m] (paper App. A.2)."""
    floor_m: float = 0.0
    """Elevation of the flat ground around the pile and of the open boundary outside the world [m]."""
    geometry_kinds: tuple[str, ...] = GEOMETRY_KINDS
    """Geometry kinds ``make_world`` draws from when none is given."""
    pile_height_m: tuple[float, float] = (1.2, 3.0)
    """Range of the pile's crest height above the floor [m]."""
    pile_slope_deg: tuple[float, float] = (18.0, 34.0)
    """Range of the pile's flank slope [deg]; loose cover on flanks steeper than the repose angle slides at creation."""
    pile_offset_m: float = 2.0
    """Largest offset of the pile centre from the world centre along x and y [m]."""
    face_height_m: tuple[float, float] = (0.5, 1.8)
    """Range of the height of the bench face cut into 'face' piles [m]."""
    dig_count: tuple[int, int] = (1, 4)
    """Range of the number of earlier trenches (with spoil deposits) on each pile [-]."""
    dig_depth_m: tuple[float, float] = (0.15, 0.5)
    """Range of the depth of earlier trenches below the surface [m]."""
    deposit_height_m: tuple[float, float] = (0.15, 0.5)
    """Range of the crest height of loose spoil deposits left beside earlier trenches [m]."""
    roughness_m: float = 0.03
    """Standard deviation of the smooth surface roughness [m]."""
    roughness_corr_m: float = 1.0
    """Correlation length of the surface roughness [m]."""

    def __post_init__(self) -> None:
        _in("cell_count", self.cell_count, 8, 4096, lo_open=False)
        if int(self.cell_count) != self.cell_count:
            raise ValueError(f"cell_count must be an integer, got {self.cell_count!r}")
        _in("cell_size_m", self.cell_size_m, 0.0, 10.0)
        _in("floor_m", self.floor_m, -1e3, 1e3, lo_open=False)
        unknown = [k for k in self.geometry_kinds if k not in GEOMETRY_KINDS]
        if not self.geometry_kinds or unknown:
            raise ValueError(f"geometry_kinds must be a non-empty subset of {GEOMETRY_KINDS}, got {self.geometry_kinds!r}")
        _range("pile_height_m", self.pile_height_m, 0.0, 20.0, lo_open=True)
        _range("pile_slope_deg", self.pile_slope_deg, 1.0, 60.0)
        _in("pile_offset_m", self.pile_offset_m, 0.0, 0.25 * self.cell_count * self.cell_size_m, lo_open=False)
        _range("face_height_m", self.face_height_m, 0.0, 10.0, lo_open=True)
        _range("dig_count", self.dig_count, 0, 32)
        _range("dig_depth_m", self.dig_depth_m, 0.0, 2.0, lo_open=True)
        _range("deposit_height_m", self.deposit_height_m, 0.0, 2.0, lo_open=True)
        _in("roughness_m", self.roughness_m, 0.0, 1.0, lo_open=False)
        _in("roughness_corr_m", self.roughness_corr_m, 0.0, 30.0)

    @property
    def size_m(self) -> float:
        """Side of the square world [m]."""
        return self.cell_count * self.cell_size_m


@dataclasses.dataclass(frozen=True)
class MaterialConfig:
    """Ranges of the hidden per-world material response and hidden fields (SPEC §5)."""

    repose_deg: tuple[float, float] = (30.0, 40.0)
    """Range of the angle of repose of movable material [deg]; sets the critical slope."""
    cohesion_kpa: tuple[float, float] = (0.3, 3.0)
    """Range of the cohesion [kPa]; sets the failure height 4 c / (rho g) tan(45 + phi / 2) (Rankine)."""
    cutting_kpa: tuple[float, float] = (60.0, 480.0)
    """Range of the world-mean specific cutting resistance of undisturbed ground [kPa = kN/m2 of cut
    cross-section], drawn log-uniformly: loose sand (~60) to stiff clay and cemented gravel (~480)."""
    material_field_std: float = 0.15
    """Standard deviation of log cutting resistance and log cohesion about their world means [-]."""
    material_corr_m: tuple[float, float] = (6.0, 14.0)
    """Range of the correlation length of the cutting-resistance and cohesion fields [m]: what a scoop
    meets predicts what the next scoop a few metres away meets."""
    density_kg_m3: tuple[float, float] = (1400.0, 1850.0)
    """Range of the bulk density [kg/m3] (the Newton/MPM reference densities, App. C)."""
    swell: tuple[float, float] = (1.05, 1.45)
    """Range of the swell factor, loose over bank volume of excavated undisturbed ground [-]
    (earthmoving tables: clean sand ~1.1, common earth ~1.25, clay ~1.35, blasted rock > 1.5)."""
    support_depth_m: tuple[float, float] = (0.35, 0.65)
    """Range of the per-world mean depth of the hard support layer below the initial surface [m]; keep it within scoop depths."""
    support_depth_std_m: float = 0.08
    """Standard deviation of the support depth about its world mean [m]."""
    support_corr_m: tuple[float, float] = (5.0, 12.0)
    """Range of the correlation length of the support-depth field [m]."""
    support_depth_min_m: float = 0.05
    """Smallest support depth below the initial surface [m]."""
    loosened_mean: tuple[float, float] = (0.0, 1.0)
    """Range of the world-mean loosened fraction of the initial ground [-] (1 = fully loosened)."""
    loosened_mode_width: float = 0.1
    """Width of each of the two modes of the world-mean loosened fraction, as a share of ``loosened_mean`` [-]:
    below 1, a world's ground is either nearly virgin (the lower end of the range) or reworked fill (the
    upper end), equally often; 1 draws the mean uniformly over the whole range."""
    spoil_loose_depth_m: float = 0.5
    """Cut depth over which a spoil deposit's thickness sets its column's loosened fraction [m]: the column
    is 1 - (1 - L) (1 - min(1, deposit / depth)) loosened, so a thin skin of spoil over firm ground adds
    little; 0: every column under more than 1 cm of spoil is fully loosened."""
    loosened_corr_m: float = 6.0
    """Correlation length of the initial loosened field [m]."""
    loosened_std: float = 0.05
    """Standard deviation of the initial loosened field about its world mean (before clipping to [0, 1]) [-]."""
    loose_cutting_drop: float = 0.7
    """Fraction of the cutting resistance lost in fully loosened ground [-]; partly loosened ground
    (fraction L) keeps (1 - drop) ** L of it."""
    loose_cohesion_drop: float = 0.7
    """Fraction of the failure height lost in fully loosened ground [-]."""
    loose_repose_drop_deg: float = 8.0
    """How much lower the repose angle of loosened ground (loosened >= 0.5) is [deg]: next to a fresh cut it
    slumps on into the trench (uncompacted ground stands at its loose, not its dense, friction angle)."""
    loosen_threshold_m: float = 0.005
    """Height change by relaxation above which a cell counts as loosened [m]."""
    pocket_fraction: tuple[float, float] = (0.0, 0.25)
    """Range of the share of the world's ground that holds loose running pockets [-]."""
    pocket_thickness_m: tuple[float, float] = (0.03, 0.12)
    """Range of the per-world peak thickness of the pocket material above the firm ground [m]."""
    pocket_corr_m: float = 1.5
    """Correlation length of the field whose upper tail forms the pockets [m]; pockets link over metres."""
    pocket_reach_m: float = 2.5
    """Farthest distance from the cut over which a cut pocket runs into the trench [m]."""

    def __post_init__(self) -> None:
        _range("repose_deg", self.repose_deg, 5.0, 60.0)
        _range("cohesion_kpa", self.cohesion_kpa, 0.0, 100.0, lo_open=True)
        _range("cutting_kpa", self.cutting_kpa, 0.0, 5000.0, lo_open=True)
        _range("density_kg_m3", self.density_kg_m3, 100.0, 5000.0)
        _range("swell", self.swell, 1.0, 3.0)
        _range("support_depth_m", self.support_depth_m, 0.0, 5.0, lo_open=True)
        _in("support_depth_std_m", self.support_depth_std_m, 0.0, 5.0, lo_open=False)
        _range("support_corr_m", self.support_corr_m, 0.0, 30.0, lo_open=True)
        _in("support_depth_min_m", self.support_depth_min_m, 0.0, 5.0, lo_open=False)
        _range("loosened_mean", self.loosened_mean, 0.0, 1.0)
        _in("loosened_mode_width", self.loosened_mode_width, 0.0, 1.0)
        _in("spoil_loose_depth_m", self.spoil_loose_depth_m, 0.0, 5.0, lo_open=False)
        _in("loosened_corr_m", self.loosened_corr_m, 0.0, 30.0)
        _in("loosened_std", self.loosened_std, 0.0, 5.0, lo_open=False)
        _in("loose_cutting_drop", self.loose_cutting_drop, 0.0, 0.9, lo_open=False)
        _in("loose_cohesion_drop", self.loose_cohesion_drop, 0.0, 1.0, lo_open=False, hi_open=True)
        _in("loosen_threshold_m", self.loosen_threshold_m, 0.0, 1.0)
        _in("loose_repose_drop_deg", self.loose_repose_drop_deg, 0.0, 30.0, lo_open=False)
        _in("material_field_std", self.material_field_std, 0.0, 3.0, lo_open=False)
        _range("material_corr_m", self.material_corr_m, 0.0, 30.0, lo_open=True)
        _range("pocket_fraction", self.pocket_fraction, 0.0, 0.9)
        _range("pocket_thickness_m", self.pocket_thickness_m, 0.0, 2.0)
        _in("pocket_corr_m", self.pocket_corr_m, 0.0, 30.0)
        _in("pocket_reach_m", self.pocket_reach_m, 0.0, 30.0, lo_open=False)


@dataclasses.dataclass(frozen=True)
class BucketConfig:
    """Bucket geometry, capacity and force model."""

    width_m: float = 1.35
    """Cutting width of the bucket [m]."""
    struck_capacity_m3: float = 1.6
    """Struck (level-full) capacity at zero curl [m3]."""
    curl_capacity_gain: float = 0.35
    """Fractional capacity gained at full curl (60 deg) [-]."""
    heap_capacity_m3: float = 0.5
    """Heaped volume above the strike plane per unit tan(repose) [m3]; makes capacity material-dependent."""
    penetration_m: float = 0.4
    """Along-track distance over which the lip reaches full depth [m]."""
    curl_lift_frac: float = 0.4
    """Fraction of the travel over which the lip curls out at full curl [-]."""
    speed_force_gain_s_per_m: float = 0.3
    """Cutting-force increase per unit speed: speed factor = 1 + gain * speed [s/m]."""
    breakout_force_kn: float = 70.0
    """Machine force limit; above it the lip lifts until cutting plus load force equals it [kN]. 70 kN
    is the bucket breakout force of a 12-15 t excavator; with this bucket the limit binds in about
    half the scoops, so how deep the lip gets is decided by the (hidden) ground, as in hard digging."""
    force_overshoot_frac: float = 0.3
    """Share of the demanded force above the limit that the peak still carries before the relief valve
    lifts the lip [-]: the recorded peak is limit + frac x (demand - limit), so F keeps measuring stiffness."""
    heap_cohesion_gain: float = 0.5
    """Heaped-capacity gain per metre of failure height (capped at 1 m) [1/m]: cohesive material heaps higher."""
    capture_frac: float = 0.6
    """Fraction of failed material landing in the swept footprint that falls into the bucket [-]."""
    failure_load_factor: float = 2.0
    """Dynamic factor on the weight of failed material falling into the bucket [-]."""
    spill_length_m: float = 0.75
    """Length of the end of the sweep over which over-capacity material spills back [m]."""
    station_step_m: float = 0.125
    """Along-track spacing of the sweep stations [m] (half a world cell)."""
    lateral_step_m: float = 0.125
    """Lateral spacing of the sweep samples across the bucket width [m] (half a world cell)."""

    def __post_init__(self) -> None:
        _in("width_m", self.width_m, 0.0, 5.0)
        _in("struck_capacity_m3", self.struck_capacity_m3, 0.0, 50.0)
        _in("curl_capacity_gain", self.curl_capacity_gain, 0.0, 5.0, lo_open=False)
        _in("heap_capacity_m3", self.heap_capacity_m3, 0.0, 50.0, lo_open=False)
        _in("penetration_m", self.penetration_m, 0.0, 5.0)
        _in("curl_lift_frac", self.curl_lift_frac, 0.0, 1.0, lo_open=False)
        _in("speed_force_gain_s_per_m", self.speed_force_gain_s_per_m, 0.0, 10.0, lo_open=False)
        _in("breakout_force_kn", self.breakout_force_kn, 0.0, 1e5)
        _in("force_overshoot_frac", self.force_overshoot_frac, 0.0, 1.0, lo_open=False, hi_open=True)
        _in("heap_cohesion_gain", self.heap_cohesion_gain, 0.0, 10.0, lo_open=False)
        _in("capture_frac", self.capture_frac, 0.0, 1.0, lo_open=False)
        _in("failure_load_factor", self.failure_load_factor, 0.0, 10.0, lo_open=False)
        _in("spill_length_m", self.spill_length_m, 0.0, 5.0)
        _in("station_step_m", self.station_step_m, 0.0, 1.0)
        _in("lateral_step_m", self.lateral_step_m, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class RelaxConfig:
    """Critical-slope relaxation (sandpile cellular automaton after Spinelli et al.)."""

    flux_gain: float = 1.0
    """Fraction of an edge's excess drop moved per toppling; 1 levels the pair exactly to the critical slope.
    Fixed: it changes results, so it is not a speed knob (SPEC §5 lessons)."""
    tol_m: float = 1e-4
    """An edge topples only if its drop exceeds the critical drop by more than this [m]."""
    max_sweeps: int = 20000
    """Safety cap on relaxation sweeps per call [-]; hitting it sets ``converged = False``."""

    def __post_init__(self) -> None:
        _in("flux_gain", self.flux_gain, 0.0, 1.0)
        _in("tol_m", self.tol_m, 0.0, 0.1)
        _in("max_sweeps", self.max_sweeps, 1, 10**8, lo_open=False)


@dataclasses.dataclass(frozen=True)
class FailureConfig:
    """Localized failure of faces taller than the hidden failure height."""

    path_cells: int = 12
    """Longest steepest-descent path searched from a face cell to its toe [cells]."""
    margin_cells: int = 8
    """Band around the swept footprint searched for failing faces [cells]."""

    def __post_init__(self) -> None:
        _in("path_cells", self.path_cells, 1, 256, lo_open=False)
        _in("margin_cells", self.margin_cells, 0, 256, lo_open=False)


@dataclasses.dataclass(frozen=True)
class MeasureConfig:
    """Outcome measurement: noise on V and F, and which boundary q is measured across."""

    volume_noise_rel: float = 0.08
    """Standard deviation of the multiplicative measurement noise on bucket volume V [-] (SPEC: 5-15 %)."""
    force_noise_rel: float = 0.08
    """Standard deviation of the multiplicative measurement noise on peak force F [-] (SPEC: 5-15 %)."""
    noise_clip_sigma: float = 2.5
    """Standard-normal noise draws are clipped to +- this many sigma [-]."""
    q_region: str = "footprint"
    """Region whose boundary q is measured across: "footprint" (swept cells) or "crop" (5 x 5 m view)."""

    def __post_init__(self) -> None:
        _in("volume_noise_rel", self.volume_noise_rel, 0.0, 0.5, lo_open=False)
        _in("force_noise_rel", self.force_noise_rel, 0.0, 0.5, lo_open=False)
        _in("noise_clip_sigma", self.noise_clip_sigma, 0.0, 10.0)
        if self.q_region not in Q_REGIONS:
            raise ValueError(f"q_region must be one of {Q_REGIONS}, got {self.q_region!r}")


@dataclasses.dataclass(frozen=True)
class SensingConfig:
    """Action-frame crop (paper App. A.1) and the simulated scanner."""

    along_count: int = 33
    """Along-track crop samples A [-]."""
    lateral_count: int = 25
    """Lateral crop samples L [-]."""
    u0_m: float = -1.0
    """Along-track coordinate of crop row a = 0 [m] (entry at u = 0)."""
    length_m: float = 5.0
    """Along-track extent of the crop, first to last sample [m]."""
    v0_m: float = -2.5
    """Lateral coordinate of crop column l = 0 [m] (left of the heading is +v)."""
    width_m: float = 5.0
    """Lateral extent of the crop, first to last sample [m]."""
    sensor_back_m: float = 3.0
    """Distance of the scanner behind the entry along -u [m]."""
    sensor_height_m: float = 3.0
    """Scanner height above the surface below it [m]."""
    los_step_m: float = 0.5
    """Step of the line-of-sight march from sample to scanner [m]."""
    los_margin_m: float = 0.02
    """Terrain must rise this far above the sight line to occlude [m]."""
    scan_window_m: float = 9.0
    """Side of the default square scan window [m]."""

    def __post_init__(self) -> None:
        _in("along_count", self.along_count, 2, 1024, lo_open=False)
        _in("lateral_count", self.lateral_count, 2, 1024, lo_open=False)
        _in("u0_m", self.u0_m, -50.0, 50.0, lo_open=False)
        _in("length_m", self.length_m, 0.0, 100.0)
        _in("v0_m", self.v0_m, -50.0, 50.0, lo_open=False)
        _in("width_m", self.width_m, 0.0, 100.0)
        _in("sensor_back_m", self.sensor_back_m, 0.0, 100.0, lo_open=False)
        _in("sensor_height_m", self.sensor_height_m, 0.0, 100.0)
        _in("los_step_m", self.los_step_m, 0.0, 10.0)
        _in("los_margin_m", self.los_margin_m, 0.0, 10.0, lo_open=False)
        _in("scan_window_m", self.scan_window_m, 0.0, 1000.0)

    @property
    def du_m(self) -> float:
        """Along-track sample spacing [m] (5 / 32 by default)."""
        return self.length_m / (self.along_count - 1)

    @property
    def dv_m(self) -> float:
        """Lateral sample spacing [m] (5 / 24 by default)."""
        return self.width_m / (self.lateral_count - 1)

    @property
    def crop_shape(self) -> tuple[int, int]:
        """(A, L) crop shape."""
        return (self.along_count, self.lateral_count)


@dataclasses.dataclass(frozen=True)
class MiniSlopeConfig(Config):
    """Everything that defines a MiniSlope run; stored with every dataset made from it."""

    world: WorldConfig = dataclasses.field(default_factory=WorldConfig)
    """World grid and pile-geometry family."""
    material: MaterialConfig = dataclasses.field(default_factory=MaterialConfig)
    """Ranges of the hidden material response and hidden fields."""
    bucket: BucketConfig = dataclasses.field(default_factory=BucketConfig)
    """Bucket geometry, capacity and forces."""
    relax: RelaxConfig = dataclasses.field(default_factory=RelaxConfig)
    """Critical-slope relaxation."""
    failure: FailureConfig = dataclasses.field(default_factory=FailureConfig)
    """Localized face failure."""
    measure: MeasureConfig = dataclasses.field(default_factory=MeasureConfig)
    """Outcome measurement noise and q boundary."""
    sensing: SensingConfig = dataclasses.field(default_factory=SensingConfig)
    """Action-frame crop and scanner."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, f.default_factory):  # type: ignore[misc]
                raise ValueError(f"{f.name} must be a {f.default_factory.__name__}, got {type(value).__name__}")
