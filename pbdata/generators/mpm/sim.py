"""Newton ``SolverImplicitMPM`` scenes: settled granular piles, the floor, kinematic buckets.

``MpmBatch`` owns one Newton model holding one or more scenes (segments) stepped in
lockstep: each scene's particles, its own bucket body and its share of the rigid floor sit
in its own 30 m tile of the plane (``scene.batch_offsets``), so scenes never touch while
they share the solver's per-step overhead (the GPU's fixed cost per step dominates at paper
size). ``MpmScene`` is one scene of a batch, in its own world frame, with the verbs the
collection needs: ``settle``, ``scoop`` (one complete scoop with its measurements) and
``scan``. ``scoop`` runs named stages: ``_activate`` (active region), ``_drive``
(controller + solver steps + per-step force and sweep records), ``_unload``, ``_relax``
(bucket parked) and ``_measure``.

Lockstep: a scene's stages are generators that yield once per solver step (``settle_proc``,
``scoop_proc``); ``MpmBatch.drive`` advances every scene's generator between two steps of
the shared model, so each scene runs its own schedule (settle, scoops of its own length)
while one ``solver.step`` moves them all. A scene whose generator has ended is frozen (all
its particles inactive) while the others go on. ``settle()`` and ``scoop()`` are the same
stages driven alone.

Force on a bucket = sum of its collider impulses / dt (``collect_collider_impulses``); the
floor force of a scene = the floor collider's impulses at nodes in its tile; both reduced
on the device every step. Payload = mass of the scene's live particles in the counting box
(bucket frame, pose at the end of the step) / reference density.

This module imports warp and newton when a batch is built; pbdata imports it only inside
functions.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Generator, Mapping, Sequence
from pathlib import Path

import numpy as np

from pbdata.generators.mpm.config import MpmConfig
from pbdata.generators.mpm.controller import G_MPS2, ScoopPlan, Trajectory
from pbdata.generators.mpm.materials import Material
from pbdata.generators.mpm.scene import (
    DYNAMIC,
    INACTIVE,
    KINEMATIC,
    REMOVED,
    action_frame,
    active_status,
    batch_offsets,
    crop_scan,
    world_scan,
)
from pbdata.schema import CropGrid

RIGID_PLASTIC_E_PA = 1.0e15
"""Young's modulus of the inelastic limit [Pa]. Newton treats E >= 1e12 as rigid, but 1e12 in float32
is 999999995904 < 1e12 and would still take the (slower) compliant path; Newton's default is 1e15."""

CHECKPOINT_ARRAYS = ("particle_q", "particle_qd", "mpm.particle_qd_grad", "mpm.particle_elastic_strain",
                     "mpm.particle_Jp")
"""Per-particle State arrays a scene snapshot keeps: what the next step reads. Left out: the
stress (an output the solver recomputes each step; with PIC integration and grid warm starts it
feeds nothing), the rendering frame ``particle_transform`` and the external force ``particle_f``
(always zero here)."""

Proc = Generator[None, None, object]
"""A scene's stage as a generator: it yields once per solver step it needs (bucket pose and
force recording set before the yield) and returns its result."""


def default_cache_dir() -> str:
    """Warp kernel cache: $WARP_CACHE_PATH, else <repo>/.warp_cache for a source checkout."""
    if os.environ.get("WARP_CACHE_PATH"):
        return os.environ["WARP_CACHE_PATH"]
    root = Path(__file__).resolve().parents[3]
    if (root / "pyproject.toml").is_file():
        return str(root / ".warp_cache")
    return str(Path.home() / ".cache" / "pilebelief" / "warp")


def setup_warp(cache_dir: str | None = None):
    """Import and initialise warp with an explicit kernel cache directory; return the module."""
    import warp as wp

    if hasattr(wp, "LOG_WARNING"):  # warp >= 1.19: no banner, no per-module load lines
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    else:
        wp.config.quiet = True
    if wp.config.kernel_cache_dir is None:  # honoured by wp.init(); kept if the caller set one
        wp.config.kernel_cache_dir = os.path.realpath(cache_dir or default_cache_dir())
    wp.init()
    return wp


@dataclasses.dataclass
class ScoopResult:
    """Measurements of one scoop (SI units; outcome channels NaN when the scoop failed)."""

    valid: bool
    failure_reason: str
    bucket_volume_m3: float
    peak_force_kn: float
    """Peak of the 50 ms moving-average force magnitude on the bucket [kN]."""
    peak_force_raw_kn: float
    """Peak of the per-step force magnitude [kN]."""
    boundary_flow_m3: float
    failure_volume_m3: float
    hold_load_kg: float
    """Mass in the counting box at the end of the hold [kg]."""
    hold_force_z_kn: float
    """Mean downward force on the bucket over the second half of the hold [kN]."""
    hull_load_kg: float
    """Mass within a voxel of the bucket (cavity, walls, material resting on them) at the end of the hold [kg]."""
    drag_travel_m: float
    unloaded_m3: float
    """Volume removed from the scene when the bucket was emptied [m3]."""
    dynamic_count: int
    boundary_motion_m: float
    """Largest displacement of dynamic particles near the kinematic shell [m]."""
    steps: int
    solver_s: float
    """Wall time inside Newton's step and project_outside [s]."""
    wall_s: float
    """Wall time of the whole scoop, measurement included [s]."""
    force_n: np.ndarray
    """(steps, 3) per-step force of the material on the bucket [N]."""
    phase: np.ndarray
    """(steps,) index into Trajectory.PHASES of each step."""




@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What one scene of a batch is built from."""

    material: Material
    positions_m: np.ndarray
    """(N, 3) particle centres in the scene's own world frame [m]."""
    side_m: float
    """Task-region side [m] (scans are NaN outside it)."""


class MpmBatch:
    """One Newton model holding several scenes in disjoint tiles, stepped in lockstep."""

    def __init__(self, cfg: MpmConfig, scenes: Sequence[SceneSpec], cache_dir: str | None = None):
        if not scenes:
            raise ValueError("scenes must hold at least one SceneSpec, got 0")
        wp = setup_warp(cache_dir)
        import newton
        from newton.solvers import SolverImplicitMPM

        from pbdata.generators.mpm import _kernels

        self._wp, self._newton, self._k = wp, newton, _kernels
        self.cfg = cfg
        sc = cfg.solver
        self.dt = sc.dt_s
        self.device = wp.get_device(sc.device or None)
        self.pitch_m = CropGrid().world_size_m
        offsets = batch_offsets(len(scenes), self.pitch_m)
        radius = 0.5 * sc.spacing_m  # Newton volume = 8 r^3 = spacing^3

        builder = newton.ModelBuilder()
        SolverImplicitMPM.register_custom_attributes(builder)
        ranges = []
        for spec, off in zip(scenes, offsets):
            n = len(spec.positions_m)
            if n == 0:
                raise ValueError("positions_m must hold at least one particle, got 0")
            begin = builder.particle_count
            builder.add_particles(
                pos=[tuple(p) for p in (spec.positions_m + off).tolist()],
                vel=[(0.0, 0.0, 0.0)] * n,
                mass=[spec.material.density_kg_m3 * sc.spacing_m**3] * n,
                radius=[radius] * n,
            )
            ranges.append((begin, begin + n))
        bodies = []
        shape_cfg = newton.ModelBuilder.ShapeConfig(mu=sc.bucket_friction, density=0.0)
        for k, off in enumerate(offsets):
            hinge, yaw, pitch = MpmScene.PARK
            body = builder.add_body(xform=wp.transform(wp.vec3(*map(float, hinge + off)), wp.quat(*_quat(yaw, pitch))),
                                    com=wp.vec3(0.0, 0.0, 0.0), lock_inertia=True, is_kinematic=True,
                                    label="bucket" if len(scenes) == 1 else f"bucket{k}")
            for centre, half in bucket_plates(cfg):
                builder.add_shape_box(body, xform=wp.transform(wp.vec3(*centre), wp.quat_identity()),
                                      hx=half[0], hy=half[1], hz=half[2], cfg=shape_cfg)
            bodies.append(body)
        builder.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=sc.ground_friction))
        model = builder.finalize(device=self.device)
        per_particle = {"friction": [], "young_modulus": [], "poisson_ratio": [], "yield_stress": []}
        for spec, (b, e) in zip(scenes, ranges):
            m = spec.material
            values = {"friction": m.friction_mu, "young_modulus": RIGID_PLASTIC_E_PA if sc.rigid_plastic else
                      m.young_modulus_pa, "poisson_ratio": m.poisson_ratio, "yield_stress": m.yield_stress_pa}
            for name, v in values.items():
                per_particle[name].append(np.full(e - b, v, np.float32))
        for name, parts in per_particle.items():
            getattr(model.mpm, name).assign(np.concatenate(parts))
        model.mpm.tensile_yield_ratio.fill_(0.0)
        self.model = model

        mc = SolverImplicitMPM.Config()
        mc.voxel_size = sc.voxel_m
        mc.max_iterations = sc.max_iterations
        mc.tolerance = sc.tolerance
        mc.collider_basis = sc.collider_basis
        mc.strain_basis = sc.strain_basis
        self.solver = SolverImplicitMPM(model, mc)
        self.state_0, self.state_1 = model.state(), model.state()
        index = self.solver.collider_body_index.numpy()
        ground = int(np.nonzero(index == -1)[0][0])
        self._body_q0 = np.zeros((len(scenes), 7), np.float32)  # bucket poses at the start of the next step
        self._body_q1 = np.zeros((len(scenes), 7), np.float32)  # ... and at its end
        self._body_qd = np.zeros((len(scenes), 6), np.float32)
        self.scenes = [MpmScene(self, k, spec, ranges[k], offsets[k], bodies[k],
                                int(np.nonzero(index == bodies[k])[0][0]), ground)
                       for k, spec in enumerate(scenes)]
        self.timing_sync = False
        """Synchronise the device around each solver call, so its wall time is the GPU's (perf)."""
        self.last_solver_s = 0.0
        """Wall time of the last step's solver calls [s]."""
        self.steps = 0
        self.solver_s = 0.0
        self.particle_steps = 0
        """Sum over steps of the particles the solver handled (dynamic + kinematic)."""
        self.step_wall_s: float | None = None
        """Moving average (over ~50 rounds) of the wall time of one lockstep round (step + every
        scene's work) [s], None before the first; the time budget plans with it."""

    @property
    def n(self) -> int:
        return int(self.model.particle_count)

    # ------------------------------------------------------------------- steps
    def step(self) -> float:
        """One solver step of every scene (and projection out of colliders); per-scene force
        histories for the scenes that record. Returns the solver's wall time [s]."""
        wp = self._wp
        self.state_0.body_q.assign(self._body_q0)
        self.state_0.body_qd.assign(self._body_qd)
        self.state_1.body_q.assign(self._body_q1)
        self.state_1.body_qd.assign(self._body_qd)
        t0 = time.perf_counter()
        self.solver.step(self.state_0, self.state_1, None, None, self.dt)
        if self.cfg.solver.project_outside:
            self.solver.project_outside(self.state_1, self.state_1, self.dt)
        if self.timing_sync:
            wp.synchronize_device(self.device)
        t1 = time.perf_counter()
        recording = [s for s in self.scenes if s._recording]
        if recording:
            imp, pos, ids = self.solver.collect_collider_impulses(self.state_1)
            m = imp.shape[0]
            for s in recording if m else ():
                wp.launch(self._k.accumulate_collider_force, dim=m, device=self.device,
                          inputs=[imp, ids, s.bucket_collider, 1.0 / self.dt, s._slot, s._force])
                wp.launch(self._k.accumulate_collider_force_in_tile, dim=m, device=self.device,
                          inputs=[imp, pos, ids, s.ground_collider, s._tile_lo, s._tile_hi, 1.0 / self.dt, s._slot,
                                  s._ground])
        self.state_0, self.state_1 = self.state_1, self.state_0
        self.last_solver_s = t1 - t0
        self.steps += 1
        self.solver_s += self.last_solver_s
        self.particle_steps += sum(s.simulated_count for s in self.scenes)
        return self.last_solver_s

    def drive(self, procs: Mapping[int, Proc]) -> dict[int, object]:
        """Run scene stages in lockstep until all have returned: {scene index: generator}.

        Between two steps of the model every live generator advances to its next yield; a
        generator that returns is done, and its scene is frozen while others still step.
        Returns {scene index: the generator's return value}.
        """
        results: dict[int, object] = {}
        alive: dict[int, Proc] = dict(procs)
        t_round = None
        while True:
            ended = []
            for k, proc in list(alive.items()):
                try:
                    next(proc)
                except StopIteration as done:
                    del alive[k]
                    results[k] = done.value
                    ended.append(k)
            if not alive:
                return results
            for k in ended:  # the others step on: hold these scenes still meanwhile
                self.scenes[k].freeze()
            now = time.perf_counter()
            if t_round is not None:  # one round: the step and every scene's work around it
                wall = now - t_round
                self.step_wall_s = wall if self.step_wall_s is None else 0.98 * self.step_wall_s + 0.02 * wall
            t_round = now
            self.step()

    # ------------------------------------------------------------ bucket poses
    def _set_body(self, k: int, q0: np.ndarray, q1: np.ndarray, qd: np.ndarray) -> None:
        self._body_q0[k], self._body_q1[k], self._body_qd[k] = q0, q1, qd


class MpmScene:
    """One pile of one material group with its kinematic bucket: a scene of an ``MpmBatch``.

    Everything it takes and returns is in the scene's own world frame (x, y in [0, 30] m);
    ``offset`` places it in the shared model.
    """

    PARK = (np.array([15.0, 15.0, 12.0]), 0.0, 0.0)
    """Bucket pose between scoops, far above the task region: no grid node near it, so the collider costs nothing."""

    def __init__(self, batch: MpmBatch, index: int, spec: SceneSpec, particle_range: tuple[int, int],
                 offset: np.ndarray, body: int, bucket_collider: int, ground_collider: int):
        wp = batch._wp
        self.batch, self.index = batch, index
        self._wp, self._newton, self._k = batch._wp, batch._newton, batch._k
        self.cfg, self.material, self.side_m = batch.cfg, spec.material, spec.side_m
        sc = self.cfg.solver
        self.dt = sc.dt_s
        self.spacing = sc.spacing_m
        self.radius = 0.5 * self.spacing
        self.particle_mass = spec.material.density_kg_m3 * self.spacing**3
        self.begin, self.end = particle_range
        self.n = self.end - self.begin
        self.offset = np.asarray(offset, np.float64)
        self.device = batch.device
        self.body, self.bucket_collider, self.ground_collider = body, bucket_collider, ground_collider
        lo = self.offset[:2]
        self._tile_lo = wp.vec2(float(lo[0]), float(lo[1]))  # floor nodes of this scene: its tile
        self._tile_hi = wp.vec2(float(lo[0] + batch.pitch_m), float(lo[1] + batch.pitch_m))
        self.park = self.PARK

        self.status = np.full(self.n, DYNAMIC, np.int8)
        self.simulated_count = self.n
        """Particles the solver handles in this scene (dynamic + kinematic)."""
        self._mass_true = wp.full(self.n, self.particle_mass, dtype=float, device=self.device)
        self._live = wp.ones(self.n, dtype=wp.int32, device=self.device)
        self._inside = wp.zeros(self.n, dtype=wp.int32, device=self.device)
        self._swept = wp.zeros(self.n, dtype=wp.int32, device=self.device)
        self._total = wp.zeros(1, dtype=float, device=self.device)
        self._force = wp.zeros(1, dtype=wp.vec3, device=self.device)
        self._ground = wp.zeros(1, dtype=wp.vec3, device=self.device)
        self._slot = 0
        self._recording = False
        """Accumulate this scene's bucket and floor forces into slot ``_slot`` at the next step."""
        self._pose = self.park
        self._set_bucket(self.park, self.park)

    # ---------------------------------------------------------------- geometry
    def count_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Counting box (lo, hi) in the bucket frame: the cavity grown by count_pad_m into the walls."""
        b = self.cfg.bucket
        p = b.count_pad_m
        lo = np.array([-p, -0.5 * b.inner_width_m - p, -b.inner_height_m - p])
        hi = np.array([b.inner_length_m, 0.5 * b.inner_width_m + p, 0.0])
        return lo, hi

    def hull_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The bucket's bounding box grown by one voxel (sweep marking, unloading)."""
        b, v = self.cfg.bucket, self.cfg.solver.voxel_m
        lo = np.array([-b.wall_m - v, -0.5 * b.inner_width_m - b.wall_m - v, -b.inner_height_m - b.wall_m - v])
        hi = np.array([b.inner_length_m + v, 0.5 * b.inner_width_m + b.wall_m + v, v])
        return lo, hi

    def _world_to_box(self):
        """Model-frame -> bucket-frame transform at the current pose."""
        wp = self._wp
        hinge, yaw, pitch = self._pose
        return wp.transform_inverse(wp.transform(wp.vec3(*map(float, hinge + self.offset)), wp.quat(*_quat(yaw, pitch))))

    def _set_bucket(self, pose0, pose1) -> None:
        """Bucket at pose0 at the start of the next step, moving to pose1 by its end (body_q, body_qd)."""
        (h0, yaw0, p0), (h1, _yaw1, p1) = pose0, pose1
        q0 = np.concatenate([h0 + self.offset, _quat(yaw0, p0)])
        q1 = np.concatenate([h1 + self.offset, _quat(yaw0, p1)])
        axis = np.array([-math.sin(yaw0), math.cos(yaw0), 0.0])
        qd = np.concatenate([(h1 - h0) / self.dt, axis * (p1 - p0) / self.dt])
        self.batch._set_body(self.index, q0.astype(np.float32), q1.astype(np.float32), qd.astype(np.float32))
        self._pose = pose1

    # ------------------------------------------------------------------ access
    def _view(self, array):
        """This scene's rows of a per-particle model or state array (a warp view, no copy)."""
        return array[self.begin:self.end]

    def positions(self) -> np.ndarray:
        """(N, 3) particle positions in the scene frame [m], a copy."""
        return self._view(self.batch.state_0.particle_q).numpy().astype(np.float64) - self.offset

    def velocities(self) -> np.ndarray:
        return self._view(self.batch.state_0.particle_qd).numpy().astype(np.float64, copy=True)

    def terrain(self) -> np.ndarray:
        """Positions of the particles still in the scene (not unloaded)."""
        return self.positions()[self.status != REMOVED]

    def scan(self, transform: np.ndarray, grid: CropGrid | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(33, 25) crop height map and validity at ``transform`` (see scene.crop_scan)."""
        return crop_scan(self.terrain(), self.radius, transform, self.side_m, grid)

    def world_map(self, grid: CropGrid | None = None) -> np.ndarray:
        return world_scan(self.terrain(), self.radius, grid)

    @property
    def dynamic_mass_kg(self) -> float:
        return float((self.status == DYNAMIC).sum()) * self.particle_mass

    # ------------------------------------------------------------ measurement
    def _alloc_history(self, steps: int) -> None:
        wp = self._wp
        if self._force.shape[0] < steps:
            self._force = wp.zeros(steps, dtype=wp.vec3, device=self.device)
            self._ground = wp.zeros(steps, dtype=wp.vec3, device=self.device)
        else:
            self._force.zero_()
            self._ground.zero_()
        self._slot = 0

    def _box_mass(self, lo: np.ndarray, hi: np.ndarray, mask: bool = False) -> tuple[float, np.ndarray | None]:
        """Mass of live particles in a bucket-frame box at the current pose [kg], and (if asked) the mask."""
        wp = self._wp
        self._total.zero_()
        wp.launch(self._k.box_mass, dim=self.n, device=self.device,
                  inputs=[self._view(self.batch.state_0.particle_q), self._mass_true, self._live, self._world_to_box(),
                          wp.vec3(*lo), wp.vec3(*hi)],
                  outputs=[self._inside, self._total])
        total = float(self._total.numpy()[0])
        return total, (self._inside.numpy().astype(bool, copy=True) if mask else None)

    def _mark_swept(self) -> None:
        wp = self._wp
        lo, hi = self._hull
        wp.launch(self._k.mark_in_box, dim=self.n, device=self.device,
                  inputs=[self._view(self.batch.state_0.particle_q), self._world_to_box(), wp.vec3(*lo), wp.vec3(*hi),
                          self._swept])

    def set_status(self, status: np.ndarray) -> None:
        """Apply per-particle DYNAMIC / KINEMATIC / INACTIVE / REMOVED (see ActiveConfig).

        A particle that is not dynamic is at rest: its velocity and velocity gradient are zeroed.
        """
        newton, model, state = self._newton, self.batch.model, self.batch.state_0
        self.status = status.astype(np.int8, copy=True)
        self.simulated_count = int(((status == DYNAMIC) | (status == KINEMATIC)).sum())
        mass = np.where(status == DYNAMIC, self.particle_mass, 0.0).astype(np.float32)
        active = int(newton.ParticleFlags.ACTIVE)
        flags = self._view(model.particle_flags).numpy().copy()
        off = (status == INACTIVE) | (status == REMOVED)
        flags = np.where(off, flags & ~active, flags | active).astype(np.int32)
        self._view(model.particle_mass).assign(mass)
        self._view(model.particle_inv_mass).assign(
            np.where(mass > 0, 1.0 / np.maximum(mass, 1e-30), 0.0).astype(np.float32))
        self._view(model.particle_flags).assign(flags)
        still = status != DYNAMIC
        for array in (state.particle_qd, state.mpm.particle_qd_grad):
            values = self._view(array).numpy().copy()
            values[still] = 0.0
            self._view(array).assign(values)
        self._live.assign((status != REMOVED).astype(np.int32))
        self.batch.solver.notify_model_changed(newton.ModelFlags.MODEL_PROPERTIES)

    def freeze(self) -> None:
        """Hold the whole scene still (every particle inactive, bucket parked) while others step."""
        self._recording = False
        self._set_bucket(self.park, self.park)
        frozen = np.where(self.status == REMOVED, REMOVED, INACTIVE).astype(np.int8)
        if not np.array_equal(frozen, self.status):
            self.set_status(frozen)

    # ----------------------------------------------------------- checkpoints
    def _state_arrays(self, state) -> dict[str, object]:
        """The per-particle arrays of ``CHECKPOINT_ARRAYS`` in a Newton State."""
        out = {}
        for key in CHECKPOINT_ARRAYS:
            obj = state
            for part in key.split("."):
                obj = getattr(obj, part)
            out[key] = obj
        return out

    def snapshot(self) -> dict[str, np.ndarray]:
        """The scene between scoops (bucket parked): particle status and its state rows, as copies.

        ``restore`` of it in a fresh batch holding the same segment continues the pile exactly;
        the solver's warm starts (collider impulses, stress field) begin cold, so later scoops
        match an uninterrupted run in load and surface, not grain by grain.
        """
        snap = {"status": self.status.copy()}
        snap.update({f"state.{k}": self._view(a).numpy().copy() for k, a in self._state_arrays(self.batch.state_0).items()})
        return snap

    def restore(self, snap: dict[str, np.ndarray]) -> None:
        """Load a ``snapshot`` (same segment, same particle count) and park the bucket."""
        if snap["status"].shape != (self.n,):
            raise ValueError(f"snapshot holds {snap['status'].shape[0]} particles, this scene {self.n}")
        self.set_status(snap["status"])
        for state in (self.batch.state_0, self.batch.state_1):
            for k, a in self._state_arrays(state).items():
                self._view(a).assign(snap[f"state.{k}"])
        self._set_bucket(self.park, self.park)

    # ------------------------------------------------------------------ settle
    def settle(self) -> dict[str, float]:
        """``settle_proc`` driven alone (in a batch of several, the other scenes step too)."""
        return self.batch.drive({self.index: self.settle_proc()})[self.index]

    def settle_proc(self) -> Generator[None, None, dict[str, float]]:
        """Step with the bucket parked until the floor carries M g and the pile is at rest.

        Raises RuntimeError when the 0.1 s mean floor force is not within settle_force_tol of
        M g with the settle_speed_quantile of particle speeds under
        settle_speed_mps by settle_max_s (at that deadline: within the full tolerance, with the
        settle_deadline_quantile instead). Returns settle_s, floor_force_ratio, speed_mps (that
        quantile) and max_speed_mps.
        """
        sc = self.cfg.scene
        window = max(1, int(round(0.1 / self.dt)))
        max_steps = int(round(sc.settle_max_s / self.dt))
        min_steps = int(round(sc.settle_min_s / self.dt))
        self._alloc_history(max_steps + 1)
        self._set_bucket(self.park, self.park)
        weight_n = self.dynamic_mass_kg * G_MPS2
        ratio, speed, top = math.nan, math.nan, math.nan
        self._recording = True
        try:
            for k in range(1, max_steps + 1):
                yield
                self._slot += 1
                if k >= max(min_steps, window) and k % window == 0:
                    fz = self._ground[k - window:k].numpy()[:, 2]
                    ratio = float(-fz.mean() / weight_n)
                    speeds = np.linalg.norm(self.velocities()[self.status == DYNAMIC], axis=1)
                    speed = float(np.quantile(speeds, sc.settle_speed_quantile))
                    top = float(speeds.max())
                    if abs(ratio - 1.0) <= 0.5 * sc.settle_force_tol and speed <= sc.settle_speed_mps:
                        return {"settle_s": k * self.dt, "floor_force_ratio": ratio, "speed_mps": speed,
                                "max_speed_mps": top}
        finally:
            self._recording = False
        # looser at the deadline: the full force tolerance, and the speed test on settle_deadline_quantile
        speeds = np.linalg.norm(self.velocities()[self.status == DYNAMIC], axis=1)
        late = float(np.quantile(speeds, sc.settle_deadline_quantile))
        if abs(ratio - 1.0) <= sc.settle_force_tol and late <= sc.settle_speed_mps:
            return {"settle_s": max_steps * self.dt, "floor_force_ratio": ratio, "speed_mps": speed,
                    "max_speed_mps": top}
        raise RuntimeError(
            f"pile did not settle within settle_max_s={sc.settle_max_s} s: floor force / M g = {ratio:.4f} "
            f"(tolerance {sc.settle_force_tol}), {sc.settle_speed_quantile:.1%} speed quantile {speed:.3f} m/s "
            f"({sc.settle_deadline_quantile:.0%}: {late:.3f}; limit {sc.settle_speed_mps}), max {top:.3f} m/s"
        )

    # ------------------------------------------------------------------- scoop
    def scoop(self, plan: ScoopPlan, world_map: np.ndarray, grid: CropGrid | None = None,
              timing_sync: bool = False) -> ScoopResult:
        """``scoop_proc`` driven alone: one complete scoop from the parked bucket, unloaded, relaxed, measured."""
        self.batch.timing_sync = timing_sync
        return self.batch.drive({self.index: self.scoop_proc(plan, world_map, grid)})[self.index]

    def scoop_proc(self, plan: ScoopPlan, world_map: np.ndarray,
                   grid: CropGrid | None = None) -> Generator[None, None, ScoopResult]:
        """Run one complete scoop from the parked bucket; unload, relax and measure."""
        t_start = time.perf_counter()
        grid = grid or CropGrid()
        pre_q = self.positions()
        removed_before = self.status == REMOVED
        self._activate(plan)
        traj = Trajectory(plan, self._surface(plan, world_map, grid), self.cfg.controller, self.cfg.bucket)
        drive = yield from self._drive(plan, traj)
        unloaded = self._unload()
        relax_s = yield from self._relax()
        post_q = self.positions()
        stay = ~removed_before & ~unloaded
        return self._measure(plan, drive, unloaded, stay, pre_q, post_q, drive["solver_s"] + relax_s,
                             time.perf_counter() - t_start)

    def scoop_steps_bound(self, plan: ScoopPlan, world_map: np.ndarray, grid: CropGrid | None = None) -> int:
        """Steps the scoop takes at most: its trajectory at full length (no early stop on the
        target load), plus the relaxation. What the time budget plans with."""
        traj = Trajectory(plan, self._surface(plan, world_map, grid or CropGrid()), self.cfg.controller,
                          self.cfg.bucket)
        cap = int(math.ceil(_duration_bound_s(plan, self.cfg.controller) / self.dt)) + 1
        k = 0
        while not traj.done and k < cap:
            traj.advance(self.dt)
            k += 1
        return k + int(round(self.cfg.controller.post_settle_s / self.dt))

    def _surface(self, plan: ScoopPlan, world_map: np.ndarray, grid: CropGrid):
        """Pre-scoop surface along the heading: u [m] -> height [m].

        Bilinear samples of the 0.25 m world map on three lines across the bucket width,
        averaged, then smoothed by a 0.45 m moving average: the lip path must be smooth,
        since a kinematic bucket that jumps a cell step in one 1/240 s step hits the
        material at metres per second (a force spike of hundreds of kN).
        """
        c, s = math.cos(plan.heading_rad), math.sin(plan.heading_rad)
        half = 0.5 * self.cfg.bucket.inner_width_m
        us = np.arange(-3.0, plan.travel_m + 3.0, 0.05)
        prof = np.zeros(us.shape)
        for v in (-half, 0.0, half):
            pts = np.stack([plan.entry_x_m + us * c - v * s, plan.entry_y_m + us * s + v * c], axis=1)
            prof += _bilinear(world_map, grid.world_cell_m, pts) / 3.0
        w = 9
        padded = np.pad(prof, w // 2, mode="edge")
        prof = np.convolve(padded, np.ones(w) / w, mode="valid")

        def surface(u: np.ndarray) -> np.ndarray:
            return np.interp(np.atleast_1d(u), us, prof)

        return surface

    def _activate(self, plan: ScoopPlan) -> None:
        """Choose the dynamic region for this scoop (ActiveConfig); zero the sweep marks."""
        a = self.cfg.active
        removed = self.status == REMOVED
        if a.enabled:
            rect = plan.swept_rect(self.cfg.controller, self.cfg.bucket)
            status = active_status(self.positions(), plan.transform, rect, a.margin_m, a.shell_m, removed)
        else:
            status = np.where(removed, REMOVED, DYNAMIC).astype(np.int8)
        if not np.array_equal(status, self.status):
            self.set_status(status)
        self._swept.zero_()
        self._hull = self.hull_box()

    def _drive(self, plan: ScoopPlan, traj: Trajectory) -> Generator[None, None, dict]:
        """Controller + solver loop: approach .. retreat. Returns the drive record."""
        c = self.cfg.controller
        cap = int(math.ceil(_duration_bound_s(plan, c) / self.dt)) + 1
        self._alloc_history(cap)
        count_lo, count_hi = self.count_box()
        smooth = max(1, int(round(c.force_smooth_s / self.dt)))
        hold_from, hold_load, hull_load, failure = None, math.nan, math.nan, ""
        hinge, pitch = traj.pose()
        start = (hinge, plan.heading_rad, pitch)
        self._set_bucket(start, start)  # teleport from the park pose to the approach start
        solver_s, k, phases = 0.0, 0, []
        self._recording = True
        while not traj.done:
            if k >= cap:
                failure = "step_budget"
                break
            phase = traj.phase
            phases.append(Trajectory.PHASES.index(phase))
            p0 = (hinge, plan.heading_rad, pitch)
            traj.advance(self.dt)
            hinge, pitch = traj.pose()
            self._set_bucket(p0, (hinge, plan.heading_rad, pitch))
            yield
            solver_s += self.batch.last_solver_s
            self._mark_swept()
            self._slot += 1
            k += 1
            if phase == "hold" and hold_from is None:
                hold_from = k - 1
            if phase == "hold" and traj.phase != "hold":  # the hold just ended: weigh
                hold_load, _ = self._box_mass(count_lo, count_hi)
                hull_load, _ = self._box_mass(*self._hull)
                hold_to = k
            if c.load_check_steps and k % c.load_check_steps == 0:
                if traj.phase == "drag":
                    load, _ = self._box_mass(count_lo, count_hi)
                    if load * G_MPS2 / 1000.0 >= c.curl_load_frac * plan.target_load_kn:
                        traj.stop_phase()
                elif traj.phase == "retreat" and k >= smooth:
                    f = self._force[k - smooth:k].numpy().mean(axis=0)
                    if math.hypot(f[0], f[1]) / 1000.0 > c.retreat_force_limit_kn:
                        failure = "incomplete_retreat"
                        break
            if not np.all(np.isfinite(hinge)):
                failure = "controller_error"
                break
        self._recording = False
        force = self._force[:k].numpy().astype(np.float64, copy=True)
        hold_fz = math.nan
        if hold_from is not None and not math.isnan(hold_load):
            mid = hold_from + (hold_to - hold_from) // 2
            hold_fz = float(-force[mid:hold_to, 2].mean() / 1000.0)
        return {"force_n": force, "steps": k, "failure": failure, "hold_load_kg": hold_load, "hold_fz_kn": hold_fz,
                "hull_load_kg": hull_load,
                "drag_travel_m": traj.drag_travel_m(), "solver_s": solver_s, "phase": np.array(phases, np.int8)}

    def _unload(self) -> np.ndarray:
        """Empty the bucket where it stopped: its particles leave the scene. Returns their mask."""
        lo, hi = self._hull
        _mass, inside = self._box_mass(lo, hi, mask=True)
        if inside.any():
            status = self.status.copy()
            status[inside] = REMOVED
            self.set_status(status)
        return inside

    def _relax(self) -> Generator[None, None, float]:
        """Park the bucket and let the scene come to rest for post_settle_s; returns solver time."""
        self._set_bucket(self.park, self.park)
        t = 0.0
        for _ in range(int(round(self.cfg.controller.post_settle_s / self.dt))):
            yield
            t += self.batch.last_solver_s
        return t

    def _measure(self, plan, drive, unloaded, stay, pre_q, post_q, solver_s, wall_s) -> ScoopResult:
        """Outcomes from the drive record and particle identity (stay: in the scene before and after)."""
        c, rho = self.cfg.controller, self.material.density_kg_m3
        vol = self.particle_mass / rho  # reference volume of one particle [m3]
        force = drive["force_n"]
        mag = np.linalg.norm(force, axis=1) if len(force) else np.zeros(1)
        w = max(1, int(round(c.force_smooth_s / self.dt)))
        kernel = np.ones(w) / w
        smooth = np.linalg.norm(np.stack([np.convolve(force[:, j], kernel, mode="valid") for j in range(3)], 1), axis=1) \
            if len(force) >= w else mag
        finite = np.all(np.isfinite(post_q))
        failure = drive["failure"] or ("solver_divergence" if not finite else "")
        in_pre = _in_crop(pre_q, plan.transform)
        in_post = _in_crop(post_q, plan.transform)
        swept = self._swept.numpy().astype(bool, copy=True)
        moved = np.linalg.norm(post_q - pre_q, axis=1) > self.cfg.solver.voxel_m
        q_m3 = float((stay & (in_pre != in_post)).sum()) * vol
        r_m3 = float((stay & ~swept & moved).sum()) * vol
        watch = self._watch_mask(plan, pre_q)
        boundary = float(np.linalg.norm(post_q - pre_q, axis=1)[watch].max()) if watch.any() else 0.0
        valid = not failure
        nan = math.nan
        return ScoopResult(
            valid=valid, failure_reason=failure,
            bucket_volume_m3=drive["hold_load_kg"] / rho if valid else nan,
            peak_force_kn=float(smooth.max()) / 1000.0 if valid else nan,
            peak_force_raw_kn=float(mag.max()) / 1000.0,
            boundary_flow_m3=q_m3 if valid else nan,
            failure_volume_m3=r_m3 if valid else nan,
            hold_load_kg=drive["hold_load_kg"], hold_force_z_kn=drive["hold_fz_kn"], hull_load_kg=drive["hull_load_kg"],
            drag_travel_m=drive["drag_travel_m"], unloaded_m3=float(unloaded.sum()) * vol,
            dynamic_count=int((self.status == DYNAMIC).sum() + unloaded.sum()), boundary_motion_m=boundary,
            steps=drive["steps"], solver_s=solver_s, wall_s=wall_s, force_n=force, phase=drive["phase"],
        )

    def _watch_mask(self, plan: ScoopPlan, q: np.ndarray) -> np.ndarray:
        """Dynamic particles within watch_m of the kinematic shell."""
        a = self.cfg.active
        if not a.enabled:
            return np.zeros(self.n, bool)
        u, v = action_frame(q[:, :2], plan.transform)
        u0, u1, v0, v1 = plan.swept_rect(self.cfg.controller, self.cfg.bucket)
        dist = np.maximum(np.maximum(np.maximum(u0 - u, u - u1), 0.0), np.maximum(np.maximum(v0 - v, v - v1), 0.0))
        return (self.status == DYNAMIC) & (dist > a.margin_m - a.watch_m)


def single_scene(cfg: MpmConfig, material: Material, positions_m: np.ndarray, side_m: float,
                 cache_dir: str | None = None) -> MpmScene:
    """A batch of one scene (the repose check, tests): its only ``MpmScene``."""
    return MpmBatch(cfg, [SceneSpec(material, positions_m, side_m)], cache_dir=cache_dir).scenes[0]


def bucket_plates(cfg: MpmConfig) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(centre, half extents) of the floor, back and side plates in the bucket frame [m]."""
    b = cfg.bucket
    L, W, H, t = b.inner_length_m, b.inner_width_m, b.inner_height_m, b.wall_m
    return [
        ((0.5 * (L - t), 0.0, -H - 0.5 * t), (0.5 * (L + t), 0.5 * W + t, 0.5 * t)),  # floor
        ((-0.5 * t, 0.0, -0.5 * (H + t)), (0.5 * t, 0.5 * W + t, 0.5 * (H + t))),  # back
        ((0.5 * (L - t), 0.5 * (W + t), -0.5 * (H + t)), (0.5 * (L + t), 0.5 * t, 0.5 * (H + t))),  # left
        ((0.5 * (L - t), -0.5 * (W + t), -0.5 * (H + t)), (0.5 * (L + t), 0.5 * t, 0.5 * (H + t))),  # right
    ]


def _in_crop(q: np.ndarray, transform: np.ndarray, grid: CropGrid | None = None) -> np.ndarray:
    """Particles whose (x, y) lies in the 5 x 5 m action-frame crop."""
    grid = grid or CropGrid()
    u, v = action_frame(q[:, :2], transform)
    u1 = grid.u0_m + 32 * grid.du_m
    v1 = grid.v0_m + 24 * grid.dv_m
    return (u >= grid.u0_m) & (u <= u1) & (v >= grid.v0_m) & (v <= v1)


def _duration_bound_s(plan: ScoopPlan, c) -> float:
    """Generous upper bound on the scoop duration: every phase at full length, plus ramps [s]."""
    lin = c.approach_distance_m + c.approach_height_m + 2 * plan.depth_m + plan.travel_m + c.lift_m + c.retreat_m
    vmin = min(c.approach_speed_mps, c.penetration_speed_mps, plan.speed_mps, c.lift_speed_mps, c.retreat_speed_mps)
    t = lin / vmin + plan.curl_deg / c.curl_rate_dps + c.hold_s + 7 * (5.0 / c.accel_mps2)
    return 2.0 * t + 1.0


def _bilinear(world_map: np.ndarray, cell_m: float, pts: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a [iy, ix] cell-centred map at world points (M, 2) [m]."""
    n = world_map.shape[0]
    fx = np.clip(pts[:, 0] / cell_m - 0.5, 0.0, n - 1.0)
    fy = np.clip(pts[:, 1] / cell_m - 0.5, 0.0, n - 1.0)
    x0 = np.minimum(fx.astype(np.int64), n - 2)
    y0 = np.minimum(fy.astype(np.int64), n - 2)
    tx, ty = fx - x0, fy - y0
    m = world_map
    return ((1 - ty) * ((1 - tx) * m[y0, x0] + tx * m[y0, x0 + 1])
            + ty * ((1 - tx) * m[y0 + 1, x0] + tx * m[y0 + 1, x0 + 1]))


def _quat(heading: float, pitch: float) -> np.ndarray:
    """Quaternion (x, y, z, w) of yaw(heading) * pitch-about-y."""
    ch, sh = math.cos(0.5 * heading), math.sin(0.5 * heading)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    # (0, 0, sh, ch) * (0, sp, 0, cp)
    return np.array([-sh * sp, ch * sp, sh * cp, ch * cp])
