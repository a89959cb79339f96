"""Newton/MPM excavation transitions (SPEC §5, paper App. C): ``pbdata generate mpm``.

Granular piles simulated with Newton's implicit MPM (Drucker-Prager), a watertight bucket on
a kinematic body driven by a scripted controller, measured scans and outcomes per scoop.
Entry points: ``plan(scale, seed, scenes=N)`` -> ``pbdata.generate.Plan`` (N segments per
Newton model, stepped in lockstep); ``measure(...)`` -> speed figures. Importing this package does not import newton or warp (they load inside functions).
See docs/mpm.md.
"""

from __future__ import annotations

from pbdata.generators.mpm.collect import HIDDEN_FIELDS, plan, run_batch, run_segment
from pbdata.generators.mpm.config import MpmConfig, config_for_scale
from pbdata.generators.mpm.perf import measure

__all__ = ["HIDDEN_FIELDS", "MpmConfig", "config_for_scale", "measure", "plan", "run_batch", "run_segment"]
