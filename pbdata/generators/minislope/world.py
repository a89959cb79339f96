"""MiniSlope world state and the seeded pile-geometry family (SPEC §5, paper Sec. 5.1).

Conventions: world arrays are (N, N) = (120, 120) float64 indexed ``[row = y, col = x]``;
cell (r, c) has its centre at x = (c + 0.5) * cell, y = (r + 0.5) * cell, cell = 0.25 m.

State:
- ``height_m``: surface elevation [m] (visible where scanned).
- ``support_m``: elevation of the hidden hard support layer [m]; the bucket cannot cut below
  it and it never moves; ``support_m <= height_m`` everywhere. Drawn as the initial surface
  minus a smooth random depth field (mean ~0.5 m, metres of correlation length).
- ``loosened``: hidden loosened fraction in [0, 1] (1 where earlier scoops cut, spilled,
  failed or moved material); loosened ground cuts easier and stands less tall.
- ``material``: hidden per-world scalars (repose angle, cohesion, cutting resistance,
  density) held for the episode.

``make_world`` draws geometry (heap, ramp, ridge or bench face, with earlier trenches and
spoil deposits), then the hidden fields and material, in a fixed order from ``rng``, and
settles the result (failure + relaxation) so every world starts in equilibrium.
For matched groups: pass the base world's ``geometry`` (and, optionally, ``material``)
to ``make_world`` with another ``rng`` to get variants that differ in hidden fields; run
their own earlier scoops; then ``overwrite_heights`` with the base's visible cells.
"""

from __future__ import annotations

import dataclasses
import math
import statistics

import numpy as np

from pbdata.generators import portable_math
from pbdata.generators.minislope.config import MiniSlopeConfig
from pbdata.generators.minislope.physics import GRAVITY_MPS2, settle
from pbdata.generators.minislope.relax import RelaxStats, relax


@dataclasses.dataclass(frozen=True)
class Material:
    """Hidden material response of one world (held for the episode)."""

    repose_deg: float
    """Angle of repose [deg]: the critical slope of relaxation."""
    cohesion_kpa: float
    """Cohesion [kPa]: sets the failure height."""
    cutting_kpa: float
    """Specific cutting resistance of undisturbed ground [kPa = kN per m2 of cut cross-section]."""
    density_kg_m3: float
    """Bulk density [kg/m3]: load weight."""
    swell: float = 1.0
    """Swell factor [-]: loose volume in the bucket per bank volume cut from undisturbed ground."""

    @property
    def failure_angle_deg(self) -> float:
        """Rankine active failure-plane angle 45 + phi / 2 [deg]."""
        return 45.0 + 0.5 * self.repose_deg

    @property
    def failure_height_m(self) -> float:
        """Critical unsupported face height 4 c / (rho g) tan(45 + phi / 2) (Terzaghi) [m]."""
        gamma_kn_m3 = self.density_kg_m3 * GRAVITY_MPS2 / 1000.0
        return 4.0 * self.cohesion_kpa / gamma_kn_m3 * math.tan(math.radians(self.failure_angle_deg))

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Parameters of one visible pile geometry; ``render_geometry`` turns it into heights."""

    kind: str
    """One of heap, ramp, ridge, face."""
    center_x_m: float
    """Pile centre x [m]."""
    center_y_m: float
    """Pile centre y [m]."""
    height_m: float
    """Crest height above the floor [m]."""
    slope_deg: float
    """Flank slope [deg]."""
    orientation_rad: float
    """Long-axis direction, counter-clockwise from +x [rad]."""
    half_length_m: float
    """Half length of the crest (ridge), plateau (ramp) or elongation (heap) [m]."""
    face_height_m: float
    """Bench face height ('face' only) [m]."""
    face_offset_m: float
    """Signed offset of the bench face line from the centre along the long axis [m]."""
    digs: tuple[tuple[float, ...], ...]
    """Earlier trenches: (x_m, y_m, heading_rad, length_m, width_m, depth_m) each."""
    deposits: tuple[tuple[float, ...], ...]
    """Loose spoil deposits: (x_m, y_m, radius_m, height_m) each."""
    roughness_seed: int
    """Seed of the smooth roughness field."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["digs"] = [list(t) for t in self.digs]
        d["deposits"] = [list(t) for t in self.deposits]
        return d


@dataclasses.dataclass
class World:
    """MiniSlope state. Arrays are (N, N) float64 [row = y, col = x]; see the module docstring."""

    height_m: np.ndarray
    """(N, N) surface elevation [m]."""
    support_m: np.ndarray
    """(N, N) hidden support-layer elevation [m] (never cut, never moves; <= height_m)."""
    loosened: np.ndarray
    """(N, N) hidden loosened fraction [-] in [0, 1]."""
    material: Material
    """Hidden material scalars."""
    cell_size_m: float = 0.25
    """Cell size [m]."""
    floor_m: float = 0.0
    """Elevation of the open boundary outside the world [m]."""
    geometry: Geometry | None = None
    """The visible geometry this world was made from (None if built by hand)."""
    cutting_kpa: np.ndarray | None = None
    """(N, N) hidden specific cutting resistance of undisturbed ground [kPa]; None: ``material.cutting_kpa`` everywhere."""
    cohesion_kpa: np.ndarray | None = None
    """(N, N) hidden cohesion [kPa]; None: ``material.cohesion_kpa`` everywhere."""
    pocket_m: np.ndarray | None = None
    """(N, N) hidden thickness of loose running-pocket material [m] (0 outside pockets); None: no pockets."""
    pocket_id: np.ndarray | None = None
    """(N, N) int32 connected-pocket label (0 outside pockets); cutting one cell of a pocket mobilises all of it
    within reach. None: computed from ``pocket_m``."""

    def __post_init__(self) -> None:
        n = self.height_m.shape
        if self.cutting_kpa is None:
            self.cutting_kpa = np.full(n, float(self.material.cutting_kpa))
        if self.cohesion_kpa is None:
            self.cohesion_kpa = np.full(n, float(self.material.cohesion_kpa))
        if self.pocket_m is None:
            self.pocket_m = np.zeros(n)
        for name in ("height_m", "support_m", "loosened", "cutting_kpa", "cohesion_kpa", "pocket_m"):
            a = getattr(self, name)
            if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 2 and a.flags.c_contiguous):
                raise ValueError(f"{name} must be a C-contiguous 2-D float64 array")
            if a.shape != self.height_m.shape or a.shape[0] != a.shape[1]:
                raise ValueError(f"{name} must have the square shape {self.height_m.shape}, got {a.shape}")
        if self.pocket_id is None:
            self.pocket_id = label_pockets(self.pocket_m)
        if self.pocket_id.shape != n or self.pocket_id.dtype != np.int32:
            raise ValueError(f"pocket_id must be an int32 array of shape {n}")

    @property
    def cell_count(self) -> int:
        return self.height_m.shape[0]

    @property
    def support_depth_m(self) -> np.ndarray:
        """(N, N) depth of the support below the surface [m]."""
        return self.height_m - self.support_m

    @property
    def failure_height_per_kpa(self) -> float:
        """Failure height per kPa of cohesion, 4 / (rho g) tan(45 + phi / 2) [m/kPa]."""
        gamma_kn_m3 = self.material.density_kg_m3 * GRAVITY_MPS2 / 1000.0
        return 4.0 / gamma_kn_m3 * math.tan(math.radians(self.material.failure_angle_deg))

    @property
    def failure_height_m(self) -> np.ndarray:
        """(N, N) critical unsupported face height 4 c / (rho g) tan(45 + phi / 2) of undisturbed ground [m]."""
        return self.cohesion_kpa * self.failure_height_per_kpa

    def copy(self) -> World:
        """Independent copy (the mutable arrays are copied; material fields, labels and geometry are not mutated)."""
        return World(self.height_m.copy(), self.support_m.copy(), self.loosened.copy(), self.material,
                     self.cell_size_m, self.floor_m, self.geometry, self.cutting_kpa, self.cohesion_kpa,
                     self.pocket_m.copy(), self.pocket_id)

    def volume_m3(self) -> float:
        """Sum of surface heights x cell area [m3] (relative to z = 0; conserved by relaxation)."""
        return float(self.height_m.sum()) * self.cell_size_m**2

    def overwrite_heights(self, mask: np.ndarray, height_m: np.ndarray) -> None:
        """Set ``height_m`` where ``mask`` (N, N) bool is True to ``height_m[mask]`` (same shape as the world).

        Keeps the invariant support <= height by lowering the support where a new height lies
        below it (the hard layer is then exposed there). The seam with the cells not
        overwritten may exceed the critical slope; a later scoop relaxes it where its
        avalanche reaches, ``settle_region`` does so explicitly."""
        if mask.shape != self.height_m.shape or height_m.shape != self.height_m.shape:
            raise ValueError(f"mask and height_m must have shape {self.height_m.shape}")
        self.height_m[mask] = height_m[mask]
        np.minimum(self.support_m, self.height_m, out=self.support_m)

    def settle_region(self, cfg: MiniSlopeConfig, box: tuple[int, int, int, int] | None = None) -> RelaxStats:
        """Relax the surface starting from ``box`` (r0, r1, c0, c1) half-open (default: whole world)."""
        rc = cfg.relax
        return relax(self.height_m, self.support_m, self.material.repose_deg, self.cell_size_m, box, rc.flux_gain,
                     rc.tol_m, rc.max_sweeps, self.floor_m)


def hidden_params(world: World) -> dict[str, np.ndarray | float]:
    """Everything a model must not receive: material scalars and the hidden (N, N) fields.

    ``height_m`` is included because only the scanned crop of it is observed."""
    m = world.material
    return {
        "repose_deg": float(m.repose_deg),
        "cohesion_kpa": float(m.cohesion_kpa),
        "cutting_kpa": float(m.cutting_kpa),
        "density_kg_m3": float(m.density_kg_m3),
        "swell": float(m.swell),
        "failure_height_m": float(m.failure_height_m),
        "failure_angle_deg": float(m.failure_angle_deg),
        "support_m": world.support_m.copy(),
        "support_depth_m": world.support_depth_m,
        "loosened": world.loosened.copy(),
        "cutting_kpa_map": world.cutting_kpa.copy(),
        "cohesion_kpa_map": world.cohesion_kpa.copy(),
        "pocket_m": world.pocket_m.copy(),
        "height_m": world.height_m.copy(),
    }


def label_pockets(pocket_m: np.ndarray) -> np.ndarray:
    """(N, N) int32 labels of the 8-connected pockets (``pocket_m`` > 0), 0 elsewhere."""
    from scipy import ndimage

    labels, _ = ndimage.label(pocket_m > 0.0, structure=np.ones((3, 3), bool))
    return np.ascontiguousarray(labels, dtype=np.int32)


# --------------------------------------------------------------------------------------
# random fields and geometry
# --------------------------------------------------------------------------------------


def _gaussian_filter(m: int, cell_size_m: float, corr_m: float) -> np.ndarray:
    """(m, m) Fourier filter exp(-(kx^2 + ky^2) c^2 / 4) of an m-point grid, built from its two 1-D
    factors (separable: 2 m instead of m^2 evaluations of the portable exp)."""
    k = 2.0 * math.pi * np.fft.fftfreq(m, d=cell_size_m)
    g = portable_math.exp(-0.25 * k**2 * corr_m**2)
    return g[:, None] * g[None, :]


def smooth_field_pair(rng: np.random.Generator, n: int, cell_size_m: float, corr_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Two independent fields of ``smooth_field``'s law from one complex transform: the filter is real and
    even, so filtering noise_a + i noise_b gives field_a + i field_b."""
    pad = int(math.ceil(2.0 * corr_m / cell_size_m))
    m = n + 2 * pad
    noise = rng.standard_normal((2, m, m))
    spec = np.fft.fft2(noise[0] + 1j * noise[1])
    spec *= _gaussian_filter(m, cell_size_m, corr_m)
    both = np.fft.ifft(np.fft.ifft(spec, axis=1)[:, pad : pad + n], axis=0)[pad : pad + n]
    out = []
    for part in (np.ascontiguousarray(both.real), np.ascontiguousarray(both.imag)):
        std = part.std()
        out.append((part - part.mean()) / (std if std > 0 else 1.0))
    return out[0], out[1]


def smooth_field(rng: np.random.Generator, n: int, cell_size_m: float, corr_m: float) -> np.ndarray:
    """(n, n) zero-mean, unit-std Gaussian random field with Gaussian covariance of length ``corr_m`` [m].

    White noise filtered in Fourier space (``_gaussian_filter``) on a grid padded by 2 correlation
    lengths (no wrap-around)."""
    pad = int(math.ceil(2.0 * corr_m / cell_size_m))
    m = n + 2 * pad
    noise = rng.standard_normal((m, m))
    spec = np.fft.fft2(noise)
    spec *= _gaussian_filter(m, cell_size_m, corr_m)
    # ifft2 = ifft over the last axis, then over the first; the first-axis pass runs only on the
    # kept columns (1-D transforms are independent per line, so this is bit-identical); the result
    # lands in an (m, m) buffer so mean and std reduce over the same memory layout as before
    buf = np.empty((m, m), np.complex128)
    np.fft.ifft(np.fft.ifft(spec, axis=1)[:, pad : pad + n], axis=0, out=buf[:, pad : pad + n])
    field = buf.real[pad : pad + n, pad : pad + n]
    std = field.std()
    return (field - field.mean()) / (std if std > 0 else 1.0)


def sample_geometry(cfg: MiniSlopeConfig, rng: np.random.Generator, kind: str | None = None) -> Geometry:
    """Draw one geometry of the family (``kind`` None: uniform over ``cfg.world.geometry_kinds``)."""
    w = cfg.world
    if kind is None:
        kind = w.geometry_kinds[int(rng.integers(len(w.geometry_kinds)))]
    if kind not in ("heap", "ramp", "ridge", "face"):
        raise ValueError(f"kind must be one of heap, ramp, ridge, face, got {kind!r}")
    size = w.size_m
    cx = 0.5 * size + rng.uniform(-w.pile_offset_m, w.pile_offset_m)
    cy = 0.5 * size + rng.uniform(-w.pile_offset_m, w.pile_offset_m)
    height = rng.uniform(*w.pile_height_m)
    slope = rng.uniform(*w.pile_slope_deg)
    orient = rng.uniform(-math.pi, math.pi)
    half_len = {"heap": rng.uniform(0.0, 1.5), "ridge": rng.uniform(2.0, 4.0), "ramp": rng.uniform(1.5, 3.0),
                "face": rng.uniform(0.0, 2.0)}[kind]
    # keep the toe 2 m inside the world: shrink the height if the footprint would not fit
    # (a ramp climbs at half the flank slope, so it runs twice as far)
    reach = 0.5 * size - w.pile_offset_m - 2.0 - half_len
    height = min(height, reach * math.tan(math.radians(slope)) / (2.0 if kind == "ramp" else 1.0))
    face_h = rng.uniform(*w.face_height_m) if kind == "face" else 0.0
    face_off = rng.uniform(-0.3, 0.6) * half_len if kind == "face" else 0.0
    run = height / math.tan(math.radians(slope))
    digs, deposits = [], []
    for _ in range(int(rng.integers(w.dig_count[0], w.dig_count[1] + 1))):
        ang = rng.uniform(-math.pi, math.pi)
        rad = rng.uniform(0.3, 0.9) * (run + half_len)
        x, y = cx + rad * math.cos(ang), cy + rad * math.sin(ang)
        head = math.atan2(cy - y, cx - x) + rng.uniform(-0.6, 0.6)
        length, width, depth = rng.uniform(1.5, 3.5), rng.uniform(1.2, 1.5), rng.uniform(*w.dig_depth_m)
        digs.append((x, y, head, length, width, depth))
        # spoil beside the trench, 0.8-2 m to one side of its start
        side = 1.0 if rng.random() < 0.5 else -1.0
        off = rng.uniform(0.8, 2.0)
        deposits.append((x - side * off * math.sin(head), y + side * off * math.cos(head), rng.uniform(0.6, 1.2),
                         rng.uniform(*w.deposit_height_m)))
    return Geometry(kind, cx, cy, height, slope, orient, half_len, face_h, face_off, tuple(digs), tuple(deposits),
                    int(rng.integers(2**31)))


def render_geometry(geom: Geometry, cfg: MiniSlopeConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(height_m, deposit_m, trench) (N, N): surface incl. deposits, the loose-deposit thickness, and the
    mask of earlier trench floors. Deterministic in ``geom``."""
    w = cfg.world
    n, cell = w.cell_count, w.cell_size_m
    yy, xx = (np.mgrid[0:n, 0:n] + 0.5) * cell  # (N, N) each
    co, so = math.cos(geom.orientation_rad), math.sin(geom.orientation_rad)
    p = (xx - geom.center_x_m) * co + (yy - geom.center_y_m) * so  # along the long axis
    q = -(xx - geom.center_x_m) * so + (yy - geom.center_y_m) * co  # across it
    t = math.tan(math.radians(geom.slope_deg))
    r0 = 1.0  # crest rounding radius [m]
    if geom.kind == "ramp":
        # driveable ramp at half the flank slope up to a plateau; flanks on the other sides
        along = np.minimum(0.5 * t * (p + geom.half_length_m + 2.0 * geom.height_m / t), geom.height_m)
        along = np.minimum(along, geom.height_m - t * (p - geom.half_length_m))
        z = np.minimum(along, geom.height_m - t * (np.abs(q) - 2.0))
    else:
        dp = np.maximum(np.abs(p) - geom.half_length_m, 0.0)
        rr = np.sqrt(dp**2 + q**2)
        z = geom.height_m - t * (np.sqrt(rr**2 + r0**2) - r0)
    z = np.maximum(z, 0.0)
    if geom.kind == "face":
        # bench cut by earlier digging: the part beyond the face line is lowered by the face height
        z = np.where(p > geom.face_offset_m, np.maximum(z - geom.face_height_m, 0.0), z)
    rough_rng = np.random.default_rng(geom.roughness_seed)
    z = z + w.roughness_m * smooth_field(rough_rng, n, cell, w.roughness_corr_m) * (z > 0.0)
    trench = np.zeros((n, n), bool)
    for x, y, head, length, width, depth in geom.digs:
        ch, sh = math.cos(head), math.sin(head)
        a = (xx - x) * ch + (yy - y) * sh
        b = -(xx - x) * sh + (yy - y) * ch
        inside = (a >= 0.0) & (a <= length) & (np.abs(b) <= 0.5 * width)
        z = np.where(inside, z - depth, z)
        trench |= inside
    deposit = np.zeros((n, n))
    for x, y, radius, hgt in geom.deposits:
        d2 = (xx - x) ** 2 + (yy - y) ** 2
        deposit += hgt * portable_math.exp(-0.5 * d2 / radius**2) * (d2 < 9.0 * radius**2)
    return w.floor_m + z + deposit, deposit, trench


_RENDER_CACHE: dict = {}
_RENDER_CACHE_SIZE = 8


def _render_cached(geom: Geometry, cfg: MiniSlopeConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``render_geometry`` with a small per-process cache (copies out): matched groups render one
    geometry for the base and every variant; the render is deterministic in (geometry, world config)."""
    key = (geom, cfg.world)
    try:
        hit = _RENDER_CACHE.get(key)
    except TypeError:  # unhashable config: render directly
        return render_geometry(geom, cfg)
    if hit is None:
        hit = render_geometry(geom, cfg)
        for a in hit:
            a.flags.writeable = False
        if len(_RENDER_CACHE) >= _RENDER_CACHE_SIZE:
            _RENDER_CACHE.pop(next(iter(_RENDER_CACHE)))
        _RENDER_CACHE[key] = hit
    return hit[0].copy(), hit[1].copy(), hit[2].copy()


def sample_material(cfg: MiniSlopeConfig, rng: np.random.Generator) -> Material:
    """Draw the hidden material scalars uniformly from the config ranges (fixed draw order)."""
    mc = cfg.material
    lo, hi = mc.cutting_kpa
    return Material(
        repose_deg=float(rng.uniform(*mc.repose_deg)),
        cohesion_kpa=float(rng.uniform(*mc.cohesion_kpa)),
        # log-uniform: resistances span an order of magnitude from loose sand to stiff clay
        cutting_kpa=float(math.exp(rng.uniform(math.log(lo), math.log(hi)))),
        density_kg_m3=float(rng.uniform(*mc.density_kg_m3)),
        swell=float(rng.uniform(*mc.swell)),
    )


def reference_material(cfg: MiniSlopeConfig) -> Material:
    """The neutral material every world of a geometry is settled with before its own material acts:
    the lowest repose of the range (slopes no variant can hold relax) and the mid-range cohesion and
    density. A variant with weaker ground keeps faces taller than it can hold; they stand until a
    scoop disturbs them (hidden, and revealed by acting)."""
    mc = cfg.material
    return Material(repose_deg=mc.repose_deg[0], cohesion_kpa=0.5 * sum(mc.cohesion_kpa),
                    cutting_kpa=math.sqrt(mc.cutting_kpa[0] * mc.cutting_kpa[1]),
                    density_kg_m3=0.5 * sum(mc.density_kg_m3))


def make_world(
    cfg: MiniSlopeConfig,
    rng: np.random.Generator,
    geometry: Geometry | str | None = None,
    material: Material | None = None,
    support_depth_mean_m: float | None = None,
) -> World:
    """Make a settled world: geometry (given, of a given kind, or drawn), then material, support-depth
    field and loosened field drawn from ``rng`` in that order (always drawn, so overriding
    ``material`` or ``support_depth_mean_m`` leaves the other hidden fields unchanged)."""
    mc, w = cfg.material, cfg.world
    if not isinstance(geometry, Geometry):
        geometry = sample_geometry(cfg, rng, geometry)
    height, deposit, trench = _render_cached(geometry, cfg)
    drawn = sample_material(cfg, rng)
    material = drawn if material is None else material
    depth_mean = rng.uniform(*mc.support_depth_m)
    if support_depth_mean_m is not None:
        depth_mean = support_depth_mean_m
    corr = rng.uniform(*mc.support_corr_m)
    n, cell = w.cell_count, w.cell_size_m
    depth = depth_mean + mc.support_depth_std_m * smooth_field(rng, n, cell, corr)
    depth = np.maximum(depth, mc.support_depth_min_m)
    support = np.ascontiguousarray(height - deposit - depth)
    loosened = _initial_loosened(mc, rng, cell, deposit, trench)
    # material zones: log-normal fields about the world means, metres of correlation length
    mat_corr = rng.uniform(*mc.material_corr_m)
    cutting_f, cohesion_f = smooth_field_pair(rng, n, cell, mat_corr)
    cutting = material.cutting_kpa * portable_math.exp(mc.material_field_std * cutting_f)
    cohesion = material.cohesion_kpa * portable_math.exp(mc.material_field_std * cohesion_f)
    # running pockets: the upper tail of a smooth field, thickest at its peaks
    frac = rng.uniform(*mc.pocket_fraction)
    thick = rng.uniform(*mc.pocket_thickness_m)
    pocket_field = smooth_field(rng, n, cell, mc.pocket_corr_m)
    # the initial surface is shaped by the neutral material alone, so every world of one geometry starts
    # from the same heights whatever is hidden below (support, material and pockets act from the first scoop)
    height = np.ascontiguousarray(height)
    settle_neutral(height, cfg)
    support = np.ascontiguousarray(np.minimum(support, height))
    pocket = np.zeros((n, n))
    if frac > 0.0:
        thr = statistics.NormalDist().inv_cdf(1.0 - frac)
        pocket = thick * np.clip((pocket_field - thr) / 0.5, 0.0, 1.0)
        pocket = np.where(pocket > 0.02, np.minimum(pocket, height - support), 0.0)
        pocket = np.ascontiguousarray(np.where(pocket > 0.02, pocket, 0.0))
    return World(height, support, np.ascontiguousarray(loosened), material, cell, w.floor_m, geometry,
                 np.ascontiguousarray(cutting), np.ascontiguousarray(cohesion), pocket)


def _initial_loosened(mc, rng: np.random.Generator, cell: float, deposit_m: np.ndarray,
                      trench: np.ndarray) -> np.ndarray:
    """(N, N) initial loosened fraction: a world mean (``loosened_mean``, bimodal when
    ``loosened_mode_width`` < 1), a smooth field about it, earlier trench floors fully loosened, and the
    loose spoil of the deposits (fully loose where any, or by its share of ``spoil_loose_depth_m``)."""
    lo, hi = mc.loosened_mean
    if mc.loosened_mode_width >= 1.0:
        loose_mean = rng.uniform(lo, hi)
    else:  # virgin or reworked ground: the lower or the upper end of the range, equally often
        u = rng.uniform()
        half = 0.5 * mc.loosened_mode_width * (hi - lo)
        loose_mean = lo + 2.0 * u * half if u < 0.5 else hi - 2.0 * (1.0 - u) * half
    field = smooth_field(rng, deposit_m.shape[0], cell, mc.loosened_corr_m)
    loosened = np.clip(loose_mean + mc.loosened_std * field, 0.0, 1.0)
    if mc.spoil_loose_depth_m > 0.0:
        # the bucket's cut meets spoil over its thickness and the ground below over the rest
        spoil = np.minimum(deposit_m / mc.spoil_loose_depth_m, 1.0)
        loosened = 1.0 - (1.0 - loosened) * (1.0 - spoil)
    else:
        loosened[deposit_m > 0.01] = 1.0
    loosened[trench] = 1.0
    return loosened


def settle_neutral(height_m: np.ndarray, cfg: MiniSlopeConfig) -> None:
    """Settle ``height_m`` (N, N) in place with the reference material and no support: failure of faces
    above its failure height, then relaxation to its repose angle (``reference_material``)."""
    w = cfg.world
    ref = reference_material(cfg)
    ground = np.minimum(height_m, w.floor_m)
    tmp = World(height_m, np.ascontiguousarray(ground), np.zeros_like(height_m), ref, w.cell_size_m, w.floor_m)
    settle(tmp, cfg)
