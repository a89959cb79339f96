"""Seven jointly varied granular parameter groups, labelled by reference density (paper App. C.1).

Density, friction angle, Young's modulus, Poisson ratio and a small cohesion co-vary
monotonically with the group index k = 0..6 (denser material is better interlocked:
steeper repose, stiffer, less compressible), so the density label identifies the whole
parameter set, as in the paper. The group parameters are written to ``hidden/`` only.

Friction rule. Newton's Drucker-Prager yield surface (``SolverImplicitMPM``,
``rheology_solver_kernels.shear_yield_stress``) bounds the deviatoric stress norm, which in
Newton's orthonormal symmetric-tensor basis equals sqrt(J2), by
``yield_stress + mu * sqrt(3/2) * p`` (p the mean pressure). We match the Mohr-Coulomb
compression cone (Drucker-Prager fitted to triaxial compression, as in MPM sand models,
e.g. Klar et al. 2016): sqrt(J2) <= 2 sqrt(3) sin(phi) / (3 - sin(phi)) * p
+ 2 sqrt(3) c cos(phi) / (3 - sin(phi)), hence

    mu          = 2 sqrt(2) sin(phi) / (3 - sin(phi))
    yield_stress = 2 sqrt(3) c cos(phi) / (3 - sin(phi))     [Pa]

(phi = 34 deg gives mu = 0.648, next to the 0.68 of Newton's granular example).
"""

from __future__ import annotations

import dataclasses
import math

REFERENCE_DENSITIES = (1400, 1475, 1550, 1625, 1700, 1775, 1850)


@dataclasses.dataclass(frozen=True)
class Material:
    """One parameter group (SI units)."""

    group: int
    """Label: the reference density [kg/m3]."""
    density_kg_m3: float
    """Particle (bulk) density [kg/m3]; equal to the reference density."""
    friction_deg: float
    """Mohr-Coulomb friction angle, taken as the angle of repose [deg]."""
    young_modulus_pa: float
    """Young's modulus [Pa]."""
    poisson_ratio: float
    """Poisson ratio [-]."""
    cohesion_pa: float
    """Mohr-Coulomb cohesion [Pa]."""

    @property
    def friction_mu(self) -> float:
        """Newton's friction coefficient from the friction angle (module docstring)."""
        return mu_from_angle(self.friction_deg)

    @property
    def yield_stress_pa(self) -> float:
        """Newton's deviatoric yield stress from the cohesion (module docstring) [Pa]."""
        return yield_stress_from_cohesion(self.cohesion_pa, self.friction_deg)

    def hidden(self) -> dict[str, float]:
        """Values written to ``hidden/`` for every record of the group."""
        return {
            "density_kg_m3": self.density_kg_m3,
            "friction_deg": self.friction_deg,
            "friction_mu": self.friction_mu,
            "young_modulus_pa": self.young_modulus_pa,
            "poisson_ratio": self.poisson_ratio,
            "cohesion_pa": self.cohesion_pa,
        }


def mu_from_angle(friction_deg: float) -> float:
    """Newton Drucker-Prager mu matching the Mohr-Coulomb compression cone of angle phi [-]."""
    s = math.sin(math.radians(friction_deg))
    return 2.0 * math.sqrt(2.0) * s / (3.0 - s)


def yield_stress_from_cohesion(cohesion_pa: float, friction_deg: float) -> float:
    """Newton yield_stress [Pa] matching Mohr-Coulomb cohesion c on the compression cone."""
    phi = math.radians(friction_deg)
    return 2.0 * math.sqrt(3.0) * cohesion_pa * math.cos(phi) / (3.0 - math.sin(phi))


def _group(k: int) -> Material:
    return Material(
        group=REFERENCE_DENSITIES[k],
        density_kg_m3=float(REFERENCE_DENSITIES[k]),
        friction_deg=30.0 + 1.5 * k,  # 30 .. 39 deg
        young_modulus_pa=10e6 + 10e6 * k,  # 10 .. 70 MPa
        poisson_ratio=0.35 - 0.015 * k,  # 0.35 .. 0.26
        cohesion_pa=100.0 * k,  # 0 .. 600 Pa
    )


GROUPS: dict[int, Material] = {g: _group(k) for k, g in enumerate(REFERENCE_DENSITIES)}
"""Reference density label -> parameter group."""
