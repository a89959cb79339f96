"""Newton/MPM generator configuration: one nested, frozen dataclass per run (SPEC §5, paper App. C).

``MpmConfig`` groups the solver numerics, the scene family, the bucket, the scripted
controller, the active-region rule and the collection table. Every field carries its unit
in its name and a docstring; ``__post_init__`` validates with messages naming the field and
its bad value. ``to_dict()`` gives JSON-able nested dicts and ``from_dict()`` rebuilds the
config, raising on unknown keys (both from ``pbdata.config.Config``), so the exact config is
stored with every dataset.

``config_for_scale(scale)`` returns the preset of ``--scale smoke|paper|large`` (``PRESETS``).
Range fields are ``(low, high)`` pairs; a scene or scoop draws uniformly from the range.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from pbdata.config import Config
from pbdata.config import check_in as _in
from pbdata.config import check_range as _range
from pbdata.generators.mpm.materials import GROUPS
from pbdata.scale import Scale


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Newton ``SolverImplicitMPM`` numerics (paper App. C.5: 0.1 m grid, 240 Hz)."""

    voxel_m: float = 0.1
    """MPM grid voxel size [m] (paper App. C.5)."""
    rate_hz: float = 240.0
    """Simulation frequency [Hz]; dt = 1 / rate_hz (paper App. C.5)."""
    particle_volume_l: float = 0.7787
    """Volume of one reference particle [L] (paper App. C.5); lattice spacing = cube root [m]."""
    max_iterations: int = 250
    """Rheology solver iteration cap per step [-] (Newton default)."""
    tolerance: float = 1.0e-4
    """Rheology solver tolerance [-] (Newton default)."""
    collider_basis: str = "Q1"
    """Collider basis; Q1 measured fastest of the collider bases (S2 is Newton's default)."""
    strain_basis: str = "P0"
    """Strain basis (Newton default)."""
    ground_friction: float = 0.5
    """Coulomb friction of the rigid floor against the material [-]."""
    bucket_friction: float = 0.4
    """Coulomb friction of the steel bucket against the material [-]."""
    rigid_plastic: bool = False
    """Run every group rigid-plastic (E = 1e15 Pa, Newton's inelastic limit: 2-3x faster on CPU);
    the group's stiffness is then not simulated (hidden/young_modulus_pa records the effective E)."""
    project_outside: bool = True
    """Project particles out of the colliders after each step (Newton's granular example does)."""
    device: str = ""
    """Warp device ("cpu", "cuda:0"); empty = warp's default (a GPU when there is one)."""

    def __post_init__(self) -> None:
        _in("voxel_m", self.voxel_m, 0.0, 1.0)
        _in("rate_hz", self.rate_hz, 1.0, 1e4)
        _in("particle_volume_l", self.particle_volume_l, 0.0, 1e3)
        _in("max_iterations", self.max_iterations, 0, 1e5)
        _in("tolerance", self.tolerance, 0.0, 1.0)
        _in("ground_friction", self.ground_friction, 0.0, 2.0, lo_open=False)
        _in("bucket_friction", self.bucket_friction, 0.0, 2.0, lo_open=False)
        if self.collider_basis not in ("Q1", "S2", "S3") and not self.collider_basis.startswith("pic"):
            raise ValueError(f"collider_basis must be Q1, S2, S3 or picN, got {self.collider_basis!r}")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def spacing_m(self) -> float:
        """Particle lattice spacing [m]: cube root of the reference particle volume."""
        return (self.particle_volume_l * 1e-3) ** (1.0 / 3.0)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Seeded pile family: union of conical heaps built just below their angle of repose."""

    task_side_m: float = 10.0
    """Side of the square task region centred in the 30 m world [m] (paper App. C.4: 10 or 15 m)."""
    heap_count: tuple[int, int] = (2, 4)
    """Range of the number of dumped heaps that make the pile [-]."""
    heap_height_m: tuple[float, float] = (0.9, 1.5)
    """Range of a heap's crest height [m]."""
    slope_frac: tuple[float, float] = (0.80, 0.92)
    """Range of the built flank slope as a fraction of tan(repose angle) [-]: near repose, still stable."""
    crest_flat_m: tuple[float, float] = (0.3, 1.0)
    """Range of the radius of a heap's flat crest [m]."""
    edge_clear_m: float = 0.5
    """Bare floor kept between the pile toe and the task-region edge [m]."""
    settle_min_s: float = 0.5
    """Shortest settling time before the first scoop [s]."""
    settle_max_s: float = 10.0
    """Longest settling time; a pile that has not settled by then raises [s]. The paper-scale
    pile (H200) still had its 99.9 % speed quantile at 0.072 m/s after 4 s."""
    settle_force_tol: float = 0.01
    """Settled when the 0.1 s mean floor force is within this fraction of M g [-]."""
    settle_speed_mps: float = 0.05
    """... and the settle_speed_quantile of particle speeds is below this [m/s]."""
    settle_speed_quantile: float = 0.999
    """Quantile of particle speeds held to settle_speed_mps [-]: a large pile always has a few
    surface grains still rolling (seen on GPU at paper scale: max 0.14 m/s after 4 s while the
    floor carried 0.9994 M g), so the strict maximum would never settle."""
    settle_deadline_quantile: float = 0.99
    """At settle_max_s the speed test falls back to this quantile [-]: a pile whose floor carries
    M g and whose 99 % of grains are at rest is settled; only a few surface grains still creep."""

    def __post_init__(self) -> None:
        _in("task_side_m", self.task_side_m, 1.0, 30.0)
        _range("heap_count", self.heap_count, 1, 16)
        _range("heap_height_m", self.heap_height_m, 0.05, 5.0)
        _range("slope_frac", self.slope_frac, 0.05, 1.0)
        _range("crest_flat_m", self.crest_flat_m, 0.0, 10.0)
        _in("edge_clear_m", self.edge_clear_m, 0.0, 5.0, lo_open=False)
        _in("settle_min_s", self.settle_min_s, 0.0, 60.0, lo_open=False)
        _in("settle_max_s", self.settle_max_s, self.settle_min_s, 120.0)
        _in("settle_force_tol", self.settle_force_tol, 0.0, 1.0)
        _in("settle_speed_mps", self.settle_speed_mps, 0.0, 10.0)
        _in("settle_speed_quantile", self.settle_speed_quantile, 0.0, 1.0, lo_open=False, hi_open=False)
        _in("settle_deadline_quantile", self.settle_deadline_quantile, 0.0, self.settle_speed_quantile,
            lo_open=False, hi_open=False)


@dataclasses.dataclass(frozen=True)
class BucketConfig:
    """Watertight box bucket on a kinematic body; origin at the hinge (top of the back wall).

    Bucket frame: x toward the lip, y lateral, z up at zero pitch. Cavity: x in [0, L],
    |y| <= W / 2, z in [-H, 0]; open at the front (x = L) and the top (z = 0). Interior
    0.83 x 0.80 x 0.40 m = 0.2656 m3, the paper's proxy counting-box volume (App. C.1).
    """

    inner_length_m: float = 0.83
    """Floor length from the back wall to the lip [m]."""
    inner_width_m: float = 0.80
    """Inner width between the side walls [m]."""
    inner_height_m: float = 0.40
    """Back-wall height above the floor [m]."""
    wall_m: float = 0.12
    """Wall, floor and back plate thickness [m]; >= one voxel, or particles leak through (docs/mpm.md, "Physics")."""
    count_pad_m: float = 0.05
    """Counting box = cavity grown by this into the walls, about half a voxel: particles can sit in the wall's outer voxel [m]."""

    def __post_init__(self) -> None:
        for name in ("inner_length_m", "inner_width_m", "inner_height_m"):
            _in(name, getattr(self, name), 0.05, 5.0)
        _in("wall_m", self.wall_m, 0.0, 1.0)
        _in("count_pad_m", self.count_pad_m, 0.0, self.wall_m, lo_open=False)

    @property
    def proxy_volume_m3(self) -> float:
        """Geometric cavity volume [m3] (paper: 0.2656 m3)."""
        return self.inner_length_m * self.inner_width_m * self.inner_height_m


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Scripted scoop controller: planned-action ranges and the fixed motion parameters.

    Phases: approach (lip-first, to the surface at the entry), penetration (down to depth),
    drag (along the heading at depth, following the pre-scoop surface), curl (rotation about
    the hinge), lift, hold (static weighing), retreat. Each phase follows a trapezoidal
    speed profile with the acceleration limits below; drag ends early when the payload
    estimate reaches ``curl_load_frac`` of the density-derived target load.
    """

    travel_m: tuple[float, float] = (0.8, 1.6)
    """Range of the planned drag travel [m] (action feature)."""
    depth_m: tuple[float, float] = (0.20, 0.45)
    """Range of the planned lip depth below the pre-scoop surface [m] (action feature)."""
    speed_mps: tuple[float, float] = (0.50, 0.90)
    """Range of the planned drag speed [m/s] (action feature)."""
    curl_deg: tuple[float, float] = (60.0, 90.0)
    """Range of the planned curl about the hinge [deg] (action feature)."""
    heading_spread_deg: float = 35.0
    """Scoop headings spread +- this about the segment's working direction [deg]."""
    lateral_spread_m: float = 1.2
    """Entry points spread +- this across the working direction [m]."""
    entry_height_m: tuple[float, float] = (0.25, 0.6)
    """Range of the surface height at which the lip enters the face [m]."""
    approach_distance_m: float = 0.3
    """Lip start distance behind the entry [m]."""
    approach_height_m: float = 0.15
    """Lip start height above the entry surface [m]."""
    approach_speed_mps: float = 0.8
    """Approach speed of the lip [m/s]."""
    attack_deg: float = 30.0
    """Floor pitch below horizontal during approach, lip first [deg]."""
    penetration_deg: float = 35.0
    """Angle of the penetration path below horizontal [deg]."""
    penetration_speed_mps: float = 0.6
    """Penetration speed of the lip [m/s]."""
    drag_pitch_deg: float = 8.0
    """Floor pitch below horizontal during drag [deg]."""
    curl_rate_dps: float = 120.0
    """Curl rate [deg/s]."""
    lift_m: float = 0.8
    """Lift of the hinge after the curl [m]; enough to clear the trench, so the hold weighs the load alone."""
    lift_speed_mps: float = 1.0
    """Lift speed [m/s]."""
    hold_s: float = 0.25
    """Static hold for weighing after the lift [s]."""
    retreat_m: float = 0.6
    """Retreat of the hinge back along the heading (and up by a third of it) [m]."""
    retreat_speed_mps: float = 1.0
    """Retreat speed [m/s]."""
    accel_mps2: float = 3.0
    """Linear acceleration limit of every translation phase [m/s2]."""
    accel_dps2: float = 360.0
    """Angular acceleration limit of the curl [deg/s2]."""
    min_floor_clear_m: float = 0.10
    """Gap kept between the bucket's outer floor plate and the rigid floor [m]; a thinner gap traps a
    particle layer that plate and floor crush, which shows as force spikes of 100+ kN."""
    target_fill_m3: float = 0.22
    """Target payload volume; target load = rho_ref g V (density-derived, hidden from models) [m3]."""
    curl_load_frac: float = 0.8
    """Drag ends when the payload estimate reaches this fraction of the target load [-]."""
    load_check_steps: int = 6
    """Steps between payload / retreat-force checks (25 ms at 240 Hz) [-]."""
    retreat_force_limit_kn: float = 6.0
    """Retreat aborts (incomplete_retreat) when the 50 ms-smoothed horizontal force exceeds this [kN]."""
    post_settle_s: float = 0.2
    """Settling after unloading, bucket parked, before the post-scoop scan [s]."""
    force_smooth_s: float = 0.05
    """Moving-average window of the stored peak force [s]."""

    def __post_init__(self) -> None:
        _range("travel_m", self.travel_m, 0.05, 10.0)
        _range("depth_m", self.depth_m, 0.01, 2.0)
        _range("speed_mps", self.speed_mps, 0.01, 5.0)
        _range("curl_deg", self.curl_deg, 0.0, 150.0)
        _range("entry_height_m", self.entry_height_m, 0.0, 5.0)
        for name in ("approach_speed_mps", "penetration_speed_mps", "lift_speed_mps", "retreat_speed_mps",
                     "accel_mps2", "accel_dps2", "curl_rate_dps", "force_smooth_s"):
            _in(name, getattr(self, name), 0.0, 1e4)
        for name in ("approach_distance_m", "approach_height_m", "lift_m", "retreat_m", "hold_s", "post_settle_s",
                     "min_floor_clear_m", "heading_spread_deg", "lateral_spread_m"):
            _in(name, getattr(self, name), 0.0, 100.0, lo_open=False)
        _in("attack_deg", self.attack_deg, -90.0, 90.0)
        _in("penetration_deg", self.penetration_deg, 0.0, 90.0)
        _in("drag_pitch_deg", self.drag_pitch_deg, -90.0, 90.0)
        _in("target_fill_m3", self.target_fill_m3, 0.0, 10.0)
        _in("curl_load_frac", self.curl_load_frac, 0.0, 10.0)
        _in("load_check_steps", self.load_check_steps, 0, 1000)
        _in("retreat_force_limit_kn", self.retreat_force_limit_kn, 0.0, 1e6, lo_open=False)


@dataclasses.dataclass(frozen=True)
class ActiveConfig:
    """Active-region rule: simulate only the material the scoop can move.

    Per scoop, particles within ``margin_m`` of the bucket's planned swept rectangle are
    dynamic; the next ``shell_m`` ring is kinematic (density 0 in Newton: a rigid, rough
    boundary at rest); farther particles are inactive (skipped by the solver, kept as
    terrain for the scans). The margin covers the Rankine wedge behind the tallest face in
    the region, h / tan(45 + phi / 2) <= 1.5 m * 0.5, plus the spill apron.
    """

    enabled: bool = True
    """False simulates every particle every step."""
    margin_m: float = 1.5
    """Dynamic margin around the swept rectangle [m]."""
    shell_m: float = 0.25
    """Width of the kinematic ring outside the dynamic region [m] (>= two voxels)."""
    watch_m: float = 0.3
    """Dynamic particles within this of the shell are watched for boundary motion [m]."""

    def __post_init__(self) -> None:
        _in("margin_m", self.margin_m, 0.0, 30.0, lo_open=False)
        _in("shell_m", self.shell_m, 0.0, 5.0)
        _in("watch_m", self.watch_m, 0.0, 5.0)


@dataclasses.dataclass(frozen=True)
class SegmentSpec:
    """One continuous segment of the collection (one work unit)."""

    source: str
    """Source label, e.g. "mpm-10m-a" (task region side in the name)."""
    scenario: str
    """Scenario label within the source."""
    material_group: int
    """Reference density label [kg/m3], one of pbdata.generators.mpm.materials.GROUPS."""
    collection: str
    """Collection wave label."""
    scene_index: int
    """Scene number within the source; segments with the same (source, scene_index) share a pile seed."""
    scoop_count: int
    """Scoops in the segment [-]."""
    task_side_m: float
    """Task-region side of the source [m]."""


@dataclasses.dataclass(frozen=True)
class MpmConfig(Config):
    """Everything one ``pbdata generate mpm`` run needs; stored in the store's attributes."""

    scale: Scale = Scale.PAPER
    """Preset this config came from (a name is parsed into a ``Scale``)."""
    seed: int = 0
    """Generation seed: scene seeds and scoop draws derive from it."""
    solver: SolverConfig = SolverConfig()
    scene: SceneConfig = SceneConfig()
    bucket: BucketConfig = BucketConfig()
    controller: ControllerConfig = ControllerConfig()
    active: ActiveConfig = ActiveConfig()
    segments: tuple[SegmentSpec, ...] = ()
    """The collection: one entry per segment, in episode order."""
    record_timing: bool = False
    """Store per-scoop wall time in hidden/scoop_wall_s (breaks bit-identical content hashes)."""
    scenes_per_batch: int = 1
    """Consecutive segments simulated together in one Newton model, stepped in lockstep (one work
    unit; ``--scenes``). They share the solver's per-step overhead (on an H100, measured in an earlier probe: 8 scenes
    at once ~2.5x the scene-steps/s of one) and cannot touch (each in its own 30 m tile). Records
    equal a run of one scene at a time in actions and in load and surface, not grain by grain
    (granular flow is chaotic; the solver's convergence test spans the whole model)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", Scale.parse(self.scale))
        if not isinstance(self.seed, int) or self.seed < 0:  # numpy SeedSequence entropy is non-negative
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        if not isinstance(self.scenes_per_batch, int) or not 1 <= self.scenes_per_batch <= 64:
            raise ValueError(f"scenes_per_batch must be an integer in [1, 64], got {self.scenes_per_batch!r}")
        for i, s in enumerate(self.segments):
            if s.material_group not in GROUPS:
                raise ValueError(f"segments[{i}].material_group must be one of {tuple(GROUPS)}, got {s.material_group}")
            if s.scoop_count < 1:
                raise ValueError(f"segments[{i}].scoop_count must be >= 1, got {s.scoop_count}")
            _in(f"segments[{i}].task_side_m", s.task_side_m, 1.0, 30.0)

    def batches(self) -> list[tuple[int, ...]]:
        """The work units: consecutive segment numbers, ``scenes_per_batch`` at a time."""
        n, k = len(self.segments), self.scenes_per_batch
        return [tuple(range(b, min(b + k, n))) for b in range(0, n, k)]


def paper_segments() -> tuple[SegmentSpec, ...]:
    """The paper-scale collection: 338 scoops in 37 segments, 35 scene groups (paper App. C.1).

    Wave "initial" (20 segments) covers all seven groups on the two 10 m sources; wave
    "added" (17 segments) concentrates on 1400 (the 15 m source, 11 scenes, occurs only
    there) and one 1475 segment, as in App. C.3-C.4. Two added segments revisit a pile of
    the same source and group, giving 35 source/scenario/seed groups.
    """
    rows: list[tuple[str, int, str, int, int]] = []  # (source, group, wave, scene_index, scoops)
    initial = [(1400, 4, 10), (1475, 5, 8), (1550, 3, 8), (1625, 2, 9), (1700, 2, 7), (1775, 2, 6), (1850, 2, 6)]
    scene = {"mpm-10m-a": 0, "mpm-10m-b": 0}
    for group, n_seg, scoops in initial:
        for k in range(n_seg):
            src = "mpm-10m-a" if k % 2 == 0 else "mpm-10m-b"
            rows.append((src, group, "initial", scene[src], scoops))
            scene[src] += 1
    # 1625 has 9 + 8 scoops so the collection totals 338.
    i1625 = [i for i, r in enumerate(rows) if r[1] == 1625][1]
    rows[i1625] = rows[i1625][:4] + (8,)
    added = [("mpm-15m", 1400, 11) for _ in range(11)]
    added += [(src, 1400, 10) for src in ("mpm-10m-a", "mpm-10m-b", "mpm-10m-a", "mpm-10m-b", "mpm-10m-a")]
    scene15 = 0
    first_1400_a = next(r[3] for r in rows if r[0] == "mpm-10m-a" and r[1] == 1400)
    first_1475_b = next(r[3] for r in rows if r[0] == "mpm-10m-b" and r[1] == 1475)
    for j, (src, group, scoops) in enumerate(added):
        if src == "mpm-15m":
            rows.append((src, group, "added", scene15, scoops))
            scene15 += 1
        elif j == 11:  # revisits the first 1400 pile of source a
            rows.append((src, group, "added", first_1400_a, scoops))
        else:
            rows.append((src, group, "added", scene[src], scoops))
            scene[src] += 1
    rows.append(("mpm-10m-b", 1475, "added", first_1475_b, 8))  # revisits a 1475 pile
    side = {"mpm-10m-a": 10.0, "mpm-10m-b": 10.0, "mpm-15m": 15.0}
    return tuple(SegmentSpec(src, "sequential", g, w, si, n, side[src]) for src, g, w, si, n in rows)


def smoke_segments() -> tuple[SegmentSpec, ...]:
    """Two short segments on tiny piles, one per collection wave and two material groups."""
    return (
        SegmentSpec("mpm-smoke", "sequential", 1700, "initial", 0, 2, 2.8),
        SegmentSpec("mpm-smoke", "sequential", 1850, "added", 1, 2, 2.8),
    )


def _smoke_config(seed: int) -> MpmConfig:
    """Tiny piles, rigid-plastic, two short segments: CPU minutes."""
    return MpmConfig(
        scale=Scale.SMOKE,
        seed=seed,
        solver=SolverConfig(rigid_plastic=True),
        scene=SceneConfig(task_side_m=2.8, heap_count=(1, 1), heap_height_m=(0.6, 0.6), crest_flat_m=(0.15, 0.2),
                          edge_clear_m=0.3, settle_min_s=0.3, settle_max_s=3.0),
        controller=ControllerConfig(travel_m=(0.5, 0.7), depth_m=(0.2, 0.3), speed_mps=(0.8, 1.0),
                                    curl_deg=(70.0, 80.0), entry_height_m=(0.2, 0.3), heading_spread_deg=20.0,
                                    lateral_spread_m=0.3, approach_distance_m=0.15, approach_speed_mps=1.0,
                                    penetration_speed_mps=0.8, curl_rate_dps=200.0, lift_m=0.5,
                                    lift_speed_mps=1.0, hold_s=0.15, retreat_m=0.25, retreat_speed_mps=1.0,
                                    accel_mps2=6.0, accel_dps2=1000.0, post_settle_s=0.1),
        segments=smoke_segments(),
    )


def _paper_config(seed: int) -> MpmConfig:
    """The App. C collection with the default numerics."""
    return MpmConfig(scale=Scale.PAPER, seed=seed, segments=paper_segments())


def _large_config(seed: int) -> MpmConfig:
    """Ten copies of the paper collection on fresh piles (scene indices offset by 1000 per copy)."""
    base = paper_segments()
    segs = tuple(dataclasses.replace(s, scene_index=s.scene_index + 1000 * k) for k in range(10) for s in base)
    return MpmConfig(scale=Scale.LARGE, seed=seed, segments=segs)


PRESETS: dict[Scale, Callable[[int], MpmConfig]] = {
    Scale.SMOKE: _smoke_config, Scale.PAPER: _paper_config, Scale.LARGE: _large_config}


def config_for_scale(scale: Scale | str, seed: int = 0, **overrides: Any) -> MpmConfig:
    """The preset of ``--scale``: smoke (tiny piles, CPU, minutes), paper (App. C sizes), large (10x)."""
    cfg = PRESETS[Scale.parse(scale)](seed)
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
