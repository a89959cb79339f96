"""``Scale``: one value for --scale, equal to its name and serialised as it."""

from __future__ import annotations

import json

import pytest

from pbdata.config import ConfigError
from pbdata.errors import PbdataError
from pbdata.generators.minislope import panels
from pbdata.generators.mpm.config import PRESETS, MpmConfig, config_for_scale
from pbdata.scale import Scale


def test_scale_equals_and_serialises_as_its_name():
    """Compare equal to the plain name, format and dump to JSON as it."""
    assert Scale.PAPER == "paper" and f"{Scale.LARGE}" == "large" and str(Scale.SMOKE) == "smoke"
    assert json.dumps({"scale": Scale.PAPER}) == json.dumps({"scale": "paper"})
    assert Scale.choices() == ("smoke", "paper", "large")
    assert Scale.parse("smoke") is Scale.SMOKE and Scale.parse(Scale.LARGE) is Scale.LARGE


def test_parse_names_the_bad_value_and_the_choices():
    """Reject an unknown scale with one line naming it and the choices."""
    with pytest.raises(ConfigError, match=r"^scale must be one of smoke \| paper \| large, got 'huge'$") as e:
        Scale.parse("huge")
    assert isinstance(e.value, PbdataError) and isinstance(e.value, ValueError)
    with pytest.raises(ConfigError, match="got 'huge'"):
        panels.sizes("ablation", "huge")
    with pytest.raises(ConfigError, match="got 'huge'"):
        config_for_scale("huge")


def test_every_generator_has_sizes_for_every_scale():
    """Look MiniSlope panel sizes and MPM presets up by Scale; large is 10x paper (ambiguity stays one pair)."""
    assert set(panels.SIZES) == set(Scale) and set(PRESETS) == set(Scale)
    for panel in panels.PANELS:
        paper, large = panels.sizes(panel, Scale.PAPER), panels.sizes(panel, "large")
        assert large == {k: v * (1 if panel == "ambiguity" else 10) for k, v in paper.items()}
        assert set(panels.sizes(panel, "smoke")) == set(paper)
    assert panels.sizes("ablation", "paper") == {"train": 1280, "val": 320}
    for scale in Scale:
        cfg = config_for_scale(scale.value)
        assert cfg.scale is scale
        assert sum(s.scoop_count for s in cfg.segments) == {"smoke": 4, "paper": 338, "large": 3380}[scale]


def test_stored_configs_hold_the_plain_name():
    """Stored configs carry "scale": "<name>" as a plain str, and reading one back gives the Scale."""
    cfg = config_for_scale(Scale.SMOKE)
    d = cfg.to_dict()
    assert type(d["scale"]) is str and d["scale"] == "smoke"
    assert MpmConfig.from_dict(json.loads(json.dumps(d))).scale is Scale.SMOKE
    assert MpmConfig(scale="large").scale is Scale.LARGE
    plan = panels.plan("rollout", Scale.SMOKE, seed=0)
    assert type(plan.config["scale"]) is str and plan.config["scale"] == "smoke"
    assert plan.generator == "minislope/rollout"
