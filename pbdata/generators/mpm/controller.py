"""Scripted scoop controller: planned action, its 24 parameters, and the bucket trajectory.

The bucket is a kinematic body (see ``BucketConfig``) whose pose is (hinge position,
heading, pitch); pitch > 0 tips the lip down. The scoop runs seven phases, lip first:
approach -> penetration -> drag -> curl about the hinge -> lift -> hold -> retreat. Each
phase moves a path parameter s in [0, L] with a trapezoidal speed profile (speed and
acceleration limits from ``ControllerConfig``), so velocities are continuous and the
force record holds no kinematic jerk spikes. Drag stops early (decelerating) once the
payload estimate reaches ``curl_load_frac`` of the density-derived target load. Pure
numpy; the simulation loop in ``sim.py`` queries ``pose()`` and calls ``advance(dt)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from pbdata.generators.mpm.config import BucketConfig, ControllerConfig
from pbdata.schema import CONTROLLER_COUNT

G_MPS2 = 9.81

CONTROLLER_NAMES = (
    "approach_distance_m",
    "approach_height_m",
    "approach_speed_mps",
    "attack_deg",
    "penetration_deg",
    "penetration_speed_mps",
    "depth_m",
    "drag_speed_mps",
    "drag_travel_max_m",
    "drag_pitch_deg",
    "curl_deg",
    "curl_rate_dps",
    "curl_load_frac",
    "lift_m",
    "lift_speed_mps",
    "hold_s",
    "retreat_m",
    "retreat_speed_mps",
    "retreat_force_limit_kn",
    "accel_mps2",
    "bucket_inner_length_m",
    "bucket_inner_width_m",
    "bucket_inner_height_m",
    "target_load_kn",
)
"""The 24 controller parameters of a record (paper App. C.2), in ``controller`` order."""
TARGET_LOAD_INDEX = CONTROLLER_NAMES.index("target_load_kn")
CONTROLLER_VISIBLE = np.array([n != "target_load_kn" for n in CONTROLLER_NAMES])
"""Models may read every parameter except the density-derived target load (App. C.2)."""
assert len(CONTROLLER_NAMES) == CONTROLLER_COUNT


@dataclasses.dataclass(frozen=True)
class ScoopPlan:
    """A planned scoop: the eight action features plus what the controller needs."""

    entry_x_m: float
    entry_y_m: float
    heading_rad: float
    travel_m: float
    depth_m: float
    speed_mps: float
    curl_deg: float
    target_load_kn: float
    """Density-derived payload target: rho_ref g target_fill [kN]. Hidden from models."""

    @property
    def transform(self) -> np.ndarray:
        return np.array([self.entry_x_m, self.entry_y_m, self.heading_rad])

    def action(self) -> np.ndarray:
        """Schema ``action`` (8,): heading sin/cos, travel, depth, speed, curl, entry x/y."""
        h = self.heading_rad
        return np.array([math.sin(h), math.cos(h), self.travel_m, self.depth_m, self.speed_mps, self.curl_deg,
                         self.entry_x_m, self.entry_y_m], dtype=np.float32)

    def controller(self, c: ControllerConfig, b: BucketConfig) -> np.ndarray:
        """Schema ``controller`` (24,) in CONTROLLER_NAMES order."""
        values = {
            "approach_distance_m": c.approach_distance_m, "approach_height_m": c.approach_height_m,
            "approach_speed_mps": c.approach_speed_mps, "attack_deg": c.attack_deg,
            "penetration_deg": c.penetration_deg, "penetration_speed_mps": c.penetration_speed_mps,
            "depth_m": self.depth_m, "drag_speed_mps": self.speed_mps, "drag_travel_max_m": self.travel_m,
            "drag_pitch_deg": c.drag_pitch_deg, "curl_deg": self.curl_deg, "curl_rate_dps": c.curl_rate_dps,
            "curl_load_frac": c.curl_load_frac, "lift_m": c.lift_m, "lift_speed_mps": c.lift_speed_mps,
            "hold_s": c.hold_s, "retreat_m": c.retreat_m, "retreat_speed_mps": c.retreat_speed_mps,
            "retreat_force_limit_kn": c.retreat_force_limit_kn, "accel_mps2": c.accel_mps2,
            "bucket_inner_length_m": b.inner_length_m, "bucket_inner_width_m": b.inner_width_m,
            "bucket_inner_height_m": b.inner_height_m, "target_load_kn": self.target_load_kn,
        }
        return np.array([values[n] for n in CONTROLLER_NAMES], dtype=np.float32)

    def swept_rect(self, c: ControllerConfig, b: BucketConfig) -> tuple[float, float, float, float]:
        """Action-frame (u_min, u_max, v_min, v_max) the bucket can occupy during the scoop [m]."""
        reach = b.inner_length_m + b.wall_m + b.inner_height_m  # hinge-to-lip extent at any pitch
        half_w = 0.5 * b.inner_width_m + b.wall_m
        pen = self.depth_m / math.tan(math.radians(c.penetration_deg))
        return (-c.approach_distance_m - reach - c.retreat_m, pen + self.travel_m + reach, -half_w, half_w)


def target_load_kn(density_kg_m3: float, c: ControllerConfig) -> float:
    """The density-dependent target load of the collection controller [kN] (App. C.1)."""
    return density_kg_m3 * G_MPS2 * c.target_fill_m3 / 1000.0


def draw_scoop(
    rng: np.random.Generator,
    world_map: np.ndarray,
    cell_m: float,
    work_heading_rad: float,
    centre_xy: tuple[float, float],
    side_m: float,
    density_kg_m3: float,
    c: ControllerConfig,
) -> ScoopPlan:
    """Draw the next scoop of a segment from the current 30 m world map (120, 120) [iy, ix].

    The heading spreads about the segment's working direction; the entry is where the
    surface along the heading line (offset laterally at random) first reaches the drawn
    entry height, i.e. on the current face of the pile.
    """
    for attempt in range(32):
        h = work_heading_rad + math.radians(rng.uniform(-c.heading_spread_deg, c.heading_spread_deg))
        off = rng.uniform(-c.lateral_spread_m, c.lateral_spread_m)
        want = rng.uniform(*c.entry_height_m)
        d = np.array([math.cos(h), math.sin(h)])
        n = np.array([-d[1], d[0]])
        start = np.asarray(centre_xy) - 0.5 * side_m * d + off * n
        steps = np.arange(0.0, side_m, 0.05)
        pts = start[None] + steps[:, None] * d[None]
        z = sample_map(world_map, cell_m, pts)
        hit = np.nonzero(z >= want)[0]
        if hit.size == 0 and attempt < 31:
            continue
        i = int(hit[0]) if hit.size else int(np.argmax(z))
        travel, depth = rng.uniform(*c.travel_m), rng.uniform(*c.depth_m)
        speed, curl = rng.uniform(*c.speed_mps), rng.uniform(*c.curl_deg)
        return ScoopPlan(float(pts[i, 0]), float(pts[i, 1]), float(math.atan2(d[1], d[0])), float(travel),
                         float(depth), float(speed), float(curl), target_load_kn(density_kg_m3, c))
    raise AssertionError("unreachable")


def sample_map(world_map: np.ndarray, cell_m: float, pts: np.ndarray) -> np.ndarray:
    """Nearest-cell heights of ``world_map`` at world points (M, 2) [m]."""
    n = world_map.shape[0]
    ix = np.clip((pts[:, 0] / cell_m).astype(np.int64), 0, n - 1)
    iy = np.clip((pts[:, 1] / cell_m).astype(np.int64), 0, n - 1)
    return world_map[iy, ix]


class _Profile:
    """Trapezoidal speed profile along a path of length L (units of the phase)."""

    def __init__(self, length: float, vmax: float, amax: float):
        self.length, self.vmax, self.amax = max(length, 0.0), vmax, amax
        self.s, self.v = 0.0, 0.0

    @property
    def done(self) -> bool:
        return self.s >= self.length - 1e-9

    def advance(self, dt: float) -> None:
        v_stop = math.sqrt(max(2.0 * self.amax * (self.length - self.s), 0.0))
        self.v = min(self.vmax, self.v + self.amax * dt, v_stop)
        self.s = min(self.length, self.s + self.v * dt)
        if self.length - self.s < 0.5 * self.amax * dt * dt:  # last sub-step: land on the end
            self.s, self.v = self.length, 0.0

    def stop(self) -> None:
        """Decelerate to rest as soon as the acceleration limit allows."""
        self.length = min(self.length, self.s + self.v * self.v / (2.0 * self.amax))


class _Timer(_Profile):
    """A rest of fixed duration: s is the elapsed time [s]."""

    def __init__(self, duration_s: float):
        super().__init__(duration_s, 1.0, 1.0)

    def advance(self, dt: float) -> None:
        self.s = min(self.length, self.s + dt)


@dataclasses.dataclass
class _Phase:
    name: str
    profile: _Profile
    pose_at: Callable[[float], tuple[np.ndarray, float]]
    """s -> (hinge position (3,) [m], pitch [rad])."""


class Trajectory:
    """The seven-phase scoop motion; ``pose()`` is the current pose, ``advance(dt)`` moves on.

    surface(u) gives the pre-scoop surface height [m] at action-frame u along the heading
    (vectorised); the lip follows surface - depth during the drag, never lower than the
    floor clearance.
    """

    PHASES = ("approach", "penetration", "drag", "curl", "lift", "hold", "retreat")

    def __init__(self, plan: ScoopPlan, surface: Callable[[np.ndarray], np.ndarray], c: ControllerConfig,
                 b: BucketConfig):
        self.plan, self.c, self.b = plan, c, b
        h = plan.heading_rad
        self.heading = h
        self._d = np.array([math.cos(h), math.sin(h), 0.0])
        self._e = np.array([plan.entry_x_m, plan.entry_y_m, 0.0])
        self._lip_local = np.array([b.inner_length_m, 0.0, -b.inner_height_m])
        floor = c.min_floor_clear_m + b.wall_m
        z_entry = float(surface(np.array([0.0]))[0])
        pen_u = plan.depth_m / math.tan(math.radians(c.penetration_deg))

        def lip_z(u):
            return np.maximum(surface(np.asarray(u, dtype=float)) - plan.depth_m, floor)

        z_pen = float(lip_z(np.array([pen_u]))[0])
        attack, drag_pitch = math.radians(c.attack_deg), math.radians(c.drag_pitch_deg)
        self.phases: list[_Phase] = []

        def lip_phase(name, u0, z0, u1, z1, p0, p1, speed):
            length = math.hypot(u1 - u0, z1 - z0)

            def pose_at(s, u0=u0, z0=z0, u1=u1, z1=z1, p0=p0, p1=p1, length=length):
                f = s / length if length > 0 else 1.0
                return self._hinge_from_lip(u0 + f * (u1 - u0), z0 + f * (z1 - z0), p0 + f * (p1 - p0)), p0 + f * (p1 - p0)

            self.phases.append(_Phase(name, _Profile(length, speed, c.accel_mps2), pose_at))

        lip_phase("approach", -c.approach_distance_m, z_entry + c.approach_height_m, 0.0, max(z_entry, floor),
                  attack, attack, c.approach_speed_mps)
        lip_phase("penetration", 0.0, max(z_entry, floor), pen_u, z_pen, attack, drag_pitch, c.penetration_speed_mps)

        def drag_pose(s, u0=pen_u):
            u = u0 + s
            return self._hinge_from_lip(u, float(lip_z(np.array([u]))[0]), drag_pitch), drag_pitch

        self.phases.append(_Phase("drag", _Profile(plan.travel_m, plan.speed_mps, c.accel_mps2), drag_pose))
        # The remaining phases start from wherever drag ended; built lazily on entry.
        self._index = 0
        self._drag_end: tuple[np.ndarray, float] | None = None

    def _hinge_from_lip(self, u: float, z: float, pitch: float) -> np.ndarray:
        lip = self._e + u * self._d
        lip[2] = z
        return lip - self.rotation(pitch) @ self._lip_local

    def rotation(self, pitch: float) -> np.ndarray:
        """World rotation of the bucket frame: yaw(heading) @ pitch about the bucket y axis."""
        ch, sh = math.cos(self.heading), math.sin(self.heading)
        cp, sp = math.cos(pitch), math.sin(pitch)
        yaw = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
        pit = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])  # +pitch: x toward -z, lip down
        return yaw @ pit

    def _build_tail(self) -> None:
        c = self.c
        hinge0, pitch0 = self.phases[2].pose_at(self.phases[2].profile.s)
        hinge0 = hinge0.copy()
        curl = math.radians(self.plan.curl_deg)

        def curl_pose(s):
            return hinge0, pitch0 - s

        self.phases.append(_Phase("curl", _Profile(curl, math.radians(c.curl_rate_dps), math.radians(c.accel_dps2)),
                                  curl_pose))
        p1 = pitch0 - curl
        up = np.array([0.0, 0.0, 1.0])

        def lift_pose(s):
            return hinge0 + s * up, p1

        self.phases.append(_Phase("lift", _Profile(c.lift_m, c.lift_speed_mps, c.accel_mps2), lift_pose))
        hinge2 = hinge0 + c.lift_m * up

        def hold_pose(s):
            return hinge2, p1

        self.phases.append(_Phase("hold", _Timer(c.hold_s), hold_pose))  # s is time here
        back = -self._d + up / 3.0
        back /= np.linalg.norm(back)

        def retreat_pose(s):
            return hinge2 + s * back, p1

        self.phases.append(_Phase("retreat", _Profile(c.retreat_m, c.retreat_speed_mps, c.accel_mps2), retreat_pose))

    @property
    def phase(self) -> str:
        return self.phases[self._index].name if self._index < len(self.phases) else "done"

    @property
    def done(self) -> bool:
        return self._index >= len(self.PHASES)

    def pose(self) -> tuple[np.ndarray, float]:
        """Current (hinge position (3,) [m], pitch [rad])."""
        i = min(self._index, len(self.phases) - 1)
        ph = self.phases[i]
        return ph.pose_at(ph.profile.s)

    def advance(self, dt: float) -> None:
        if self.done:
            return
        ph = self.phases[self._index]
        ph.profile.advance(dt)
        while not self.done and self.phases[self._index].profile.done:
            if self.phases[self._index].name == "drag":
                self._build_tail()
            self._index += 1

    def stop_phase(self) -> None:
        """End the current phase as soon as the deceleration limit allows (drag on target load)."""
        if not self.done:
            self.phases[self._index].profile.stop()

    def drag_travel_m(self) -> float:
        """Drag distance actually covered so far [m]."""
        return self.phases[2].profile.s
