"""MiniSlope world (``world.py``): copies, hidden parameters and the initial loosened field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pbdata.generators.minislope import (
    MiniSlopeConfig,
    hidden_params,
    render_geometry,
)
from pbdata.generators.minislope.world import _initial_loosened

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


def _loosened(material, rng_seed, deposit_m, trench):
    return _initial_loosened(material, np.random.default_rng(rng_seed), CFG.world.cell_size_m, deposit_m, trench)


def test_a_thin_spoil_skin_loosens_its_column_by_its_share_of_the_cut_depth(worlds):
    """``spoil_loose_depth_m`` 0 (MiniSlope 2.0): every column under > 1 cm of spoil is fully loosened.
    Above 0 the column is 1 - (1 - L)(1 - min(1, deposit / depth)): a 2 cm skin over firm ground stays nearly
    firm, spoil deeper than the depth is fully loose, earlier trench floors stay fully loose."""
    _, deposit, trench = render_geometry(worlds[0].geometry, CFG)
    assert trench.any() and (deposit > 0.01).any()
    none = np.zeros_like(trench)
    firm = dataclasses.replace(CFG.material, loosened_mean=(0.0, 0.0), spoil_loose_depth_m=0.0)
    graded = dataclasses.replace(firm, spoil_loose_depth_m=0.3)
    field = _loosened(firm, 3, np.zeros_like(deposit), none)
    shipped, mixed = _loosened(firm, 3, deposit, trench), _loosened(graded, 3, deposit, trench)
    assert np.all(shipped[trench | (deposit > 0.01)] == 1.0)
    assert np.all(mixed[trench] == 1.0)
    expect = 1.0 - (1.0 - field) * (1.0 - np.minimum(deposit / 0.3, 1.0))
    assert np.allclose(mixed[~trench], expect[~trench], rtol=0, atol=1e-15)
    skin = ~trench & (deposit > 0.01) & (deposit < 0.03) & (field < 0.1)
    assert skin.any() and mixed[skin].max() < 0.2
    assert np.all(mixed >= field - 1e-15) and np.all(mixed <= 1.0)


def test_two_mode_world_means_are_virgin_or_reworked_ground():
    """``loosened_mode_width`` < 1 puts each world's mean loosened fraction at one end of the range or
    the other, equally often; 1 is the uniform draw over the range, bit for bit."""
    flat = np.zeros((16, 16))
    none = np.zeros((16, 16), bool)
    still = dataclasses.replace(CFG.material, loosened_std=0.0, loosened_mode_width=1.0)
    two = dataclasses.replace(still, loosened_mode_width=0.2)
    means = np.array([_loosened(two, s, flat, none)[0, 0] for s in range(200)])
    low, high = means <= 0.1, means >= 0.9
    assert np.all(low | high) and 60 < low.sum() < 140
    for s in range(20):
        assert _loosened(still, s, flat, none)[0, 0] == np.random.default_rng(s).uniform(0.0, 1.0)
    for bad in ({"loosened_mode_width": 0.0}, {"loosened_mode_width": 1.5}, {"spoil_loose_depth_m": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            dataclasses.replace(CFG.material, **bad)
