"""MiniSlope config (``minislope/config.py``): dict round trip and named errors."""

from __future__ import annotations

import pytest

from pbdata.generators.minislope import (
    MiniSlopeConfig,
)

CFG = MiniSlopeConfig()


def test_config_round_trip_and_unknown_keys():
    """Round-trip the config through a dict; reject unknown keys and bad values with named messages."""
    d = CFG.to_dict()
    assert MiniSlopeConfig.from_dict(d) == CFG
    d["bucket"]["width_m"] = 1.2
    assert MiniSlopeConfig.from_dict(d).bucket.width_m == 1.2
    with pytest.raises(ValueError, match="unknown keys"):
        MiniSlopeConfig.from_dict({"bucket": {"widht_m": 1.2}})
    with pytest.raises(ValueError, match="unknown keys"):
        MiniSlopeConfig.from_dict({"bukket": {}})
    with pytest.raises(ValueError, match=r"flux_gain must be in \(0, 1\], got 2"):
        MiniSlopeConfig.from_dict({"relax": {"flux_gain": 2.0}})
