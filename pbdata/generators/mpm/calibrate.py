"""Angle-of-repose check of the friction rule: does Newton's pile come to rest at the group's phi?

``materials.mu_from_angle`` maps a friction angle phi to Newton's Drucker-Prager mu through
the Mohr-Coulomb compression cone. Whether a simulated heap then stands at phi is a property
of the whole solver (voxel size, collider friction, the rigid-plastic limit), so it is
measured, not assumed: ``repose_angle`` builds one cone ``steepness`` x tan(phi) steep in the
middle of a small task region, lets it slump until the floor carries M g and the grains are at
rest (``MpmScene.settle``), and fits the slope of the radial surface profile.

Profile: particles binned by radius from the cone axis (bins of one lattice spacing); the
surface of a bin is its highest z + r. The slope is the least-squares line through the bins
whose surface lies between 20 % and 80 % of the peak (away from the rounded crest and the
toe). One run takes 13-180 s on the CPU (400-1,200 particles): a check, not part of collection.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pbdata.generators.mpm.collect import require_newton
from pbdata.generators.mpm.config import config_for_scale
from pbdata.generators.mpm.materials import GROUPS, Material
from pbdata.generators.mpm.scene import WORLD_CENTRE_M, Heap, lattice
from pbdata.generators.mpm.sim import single_scene


def profile_slope_deg(q: np.ndarray, radius_m: float, bin_m: float, centre_xy=(WORLD_CENTRE_M, WORLD_CENTRE_M),
                      band: tuple[float, float] = (0.2, 0.8)) -> tuple[float, float]:
    """(flank angle [deg], peak height [m]) of a heap of particles q (N, 3) around ``centre_xy``."""
    r = np.hypot(q[:, 0] - centre_xy[0], q[:, 1] - centre_xy[1])
    k = np.floor(r / bin_m).astype(np.int64)
    top = np.full(k.max() + 1, -np.inf)
    np.maximum.at(top, k, q[:, 2] + radius_m)
    mid = (np.arange(top.size) + 0.5) * bin_m
    peak = float(top.max())
    use = np.isfinite(top) & (top >= band[0] * peak) & (top <= band[1] * peak)
    if use.sum() < 3:
        raise ValueError(f"only {int(use.sum())} radial bins in the {band} band of the peak; build a larger heap")
    slope = -np.polyfit(mid[use], top[use], 1)[0]
    return math.degrees(math.atan(slope)), peak


@dataclasses.dataclass(frozen=True)
class _MuOverride(Material):
    """A group with Newton's friction coefficient set directly (calibration sweeps)."""

    mu: float = 0.0

    @property
    def friction_mu(self) -> float:
        return self.mu


def repose_angle(group: int, steepness: float = 1.6, height_m: float = 0.8, side_m: float = 3.0,
                 settle_max_s: float = 8.0, mu: float | None = None,
                 ground_friction: float | None = None, scale: str = "smoke") -> dict:
    """Build a cone ``steepness`` x tan(phi) steep of material ``group``, let it come to rest, measure its flank.

    steepness > 1 starts above repose (the heap must slump to its angle); < 1 starts below it
    (the heap must stand). Solver settings of ``--scale`` ``scale``: smoke is the rigid-plastic
    limit (CPU), paper the collection's elastic groups (the GPU check at paper pile size); mu
    overrides the group's friction coefficient (else ``mu_from_angle(phi)``), ground_friction
    the floor's (else ``SolverConfig.ground_friction``).
    Returns the group's phi and mu, the built and resting flank angles [deg], peak heights [m],
    particles and settle time [s].
    """
    require_newton()

    mat = GROUPS[group]
    if mu is not None:
        mat = _MuOverride(**dataclasses.asdict(mat), mu=float(mu))
    base = config_for_scale(scale)
    # force tolerance 3 %: a low-friction heap spreads into a thin apron whose floor contacts the
    # solver partly resolves by projection, not impulse (1400 at rest: 0.981 M g after 8 s)
    cfg = dataclasses.replace(base, scene=dataclasses.replace(base.scene, task_side_m=side_m,
                                                              settle_max_s=settle_max_s, settle_force_tol=0.03))
    if ground_friction is not None:
        cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, ground_friction=float(ground_friction)))
    tan_phi = math.tan(math.radians(mat.friction_deg))
    heap = Heap(WORLD_CENTRE_M, WORLD_CENTRE_M, height_m, steepness * tan_phi, 0.0)
    r0 = height_m / heap.slope
    spread_m = (r0 * r0 * height_m / math.tan(math.radians(20.0))) ** (1.0 / 3.0)  # same volume at 20 deg
    if spread_m > 0.5 * side_m - 0.1:
        raise ValueError(f"side_m={side_m} m is too small for a {height_m} m heap that may spread to "
                         f"{spread_m:.2f} m radius; pass side_m >= {2 * spread_m + 0.2:.1f}")
    q0 = lattice([heap], side_m, cfg.solver.spacing_m)
    scene = single_scene(cfg, mat, q0, side_m)
    settled = scene.settle()
    radius, spacing = scene.radius, cfg.solver.spacing_m
    built_deg, built_peak = profile_slope_deg(q0, radius, spacing)
    rest_deg, rest_peak = profile_slope_deg(scene.positions(), radius, spacing)
    return {"group": group, "scale": scale, "device": str(scene.device), "friction_deg": mat.friction_deg, "friction_mu": mat.friction_mu,
            "steepness": steepness, "ground_friction": cfg.solver.ground_friction, "built_deg": built_deg, "rest_deg": rest_deg,
            "built_peak_m": built_peak, "rest_peak_m": rest_peak, "peak_loss": 1.0 - rest_peak / built_peak, "particles": int(q0.shape[0]),
            "settle_s": settled["settle_s"], "floor_force_ratio": settled["floor_force_ratio"]}


__all__ = ["profile_slope_deg", "repose_angle"]
