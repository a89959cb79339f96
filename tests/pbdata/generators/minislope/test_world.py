"""MiniSlope world (``world.py``): copies and hidden parameters."""

from __future__ import annotations

from pbdata.generators.minislope import (
    MiniSlopeConfig,
    hidden_params,
)

CFG = MiniSlopeConfig()


def test_world_copy_is_independent_and_hidden_params_complete(worlds):
    """A copy shares no arrays; hidden_params lists material scalars and hidden fields."""
    w = worlds[0]
    c = w.copy()
    c.height_m[0, 0] += 1.0
    c.loosened[0, 0] = 0.5
    assert w.height_m[0, 0] != c.height_m[0, 0] and w.loosened[0, 0] != c.loosened[0, 0]
    hp = hidden_params(w)
    for key in ("repose_deg", "cohesion_kpa", "cutting_kpa", "density_kg_m3", "support_m", "loosened"):
        assert key in hp
    assert hp["support_m"].shape == (120, 120) and isinstance(hp["repose_deg"], float)
