"""The config base: dict round trips with unknown-key errors, range checks, flags from fields."""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json

import pytest

from pbdata.config import Config, ConfigError, add_flags, check_in, check_range, field_docs, flag_values, from_dict
from pbdata.generators.minislope.config import MiniSlopeConfig, WorldConfig
from pbdata.generators.mpm.config import MpmConfig, SegmentSpec, config_for_scale
from pbdata.loaders.scans.grid import GridConfig
from pbdata.loaders.scans.icp import IcpConfig
from pbdata.loaders.scans.importer import ImportConfig
from pbdata.schema import CropGrid

CONFIGS = {
    "MiniSlopeConfig": MiniSlopeConfig(world=WorldConfig(cell_count=64, geometry_kinds=("heap", "face"))),
    "MpmConfig": config_for_scale("smoke", seed=3),
    "CropGrid": CropGrid(tile_m=2.0),
    "ImportConfig": ImportConfig(grid=GridConfig(statistic="p90"), icp=IcpConfig(enabled=True), source="site-a",
                                 split_segments=(3, 1, 1)),
}


@pytest.mark.parametrize("name", CONFIGS)
def test_config_round_trips_through_json(name):
    """Rebuild each stored config from its JSON dict, equal in value and in field types."""
    cfg = CONFIGS[name]
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d == cfg.to_dict()
    back = type(cfg).from_dict(d)
    assert back == cfg and back.to_dict() == cfg.to_dict()
    assert json.dumps(back.to_dict()) == json.dumps(cfg.to_dict())  # the stored bytes, key order included


@pytest.mark.parametrize("name", CONFIGS)
def test_unknown_key_names_key_class_and_valid_keys(name):
    """Reject an unknown key with one line naming the key, the class and its keys."""
    cls = type(CONFIGS[name])
    with pytest.raises(ConfigError, match=rf"^{cls.__name__}: unknown keys \['bogus'\]; {cls.__name__} takes ") as e:
        cls.from_dict({"bogus": 1})
    assert isinstance(e.value, ValueError) and "\n" not in str(e.value)
    assert ", ".join(f.name for f in dataclasses.fields(cls)) in str(e.value)


def test_nested_unknown_keys_name_the_path():
    """Name the nested config's path and class for a key unknown below the top level."""
    with pytest.raises(ConfigError, match=r"^MiniSlopeConfig\.bucket: unknown keys \['widht_m'\]; BucketConfig takes "):
        MiniSlopeConfig.from_dict({"bucket": {"widht_m": 1.2}})
    with pytest.raises(ConfigError, match=r"^MpmConfig\.segments\[1\]: unknown keys \['x'\]; SegmentSpec takes "):
        MpmConfig.from_dict({"segments": [dataclasses.asdict(s) for s in config_for_scale("smoke").segments[:1]]
                             + [{"x": 1}]})
    with pytest.raises(ConfigError, match=r"^ImportConfig\.grid: unknown keys \['stat'\]; GridConfig takes "):
        ImportConfig.from_dict({"grid": {"stat": "max"}})
    with pytest.raises(ConfigError, match="MiniSlopeConfig.world must be a mapping, got int"):
        MiniSlopeConfig.from_dict({"world": 3})


def test_from_dict_converts_declared_types():
    """Turn lists into the declared tuples and dicts into nested dataclasses; missing keys take defaults."""
    cfg = MiniSlopeConfig.from_dict({"world": {"pile_height_m": [1.0, 2.0], "geometry_kinds": ["ramp"]}})
    assert cfg.world.pile_height_m == (1.0, 2.0) and cfg.world.geometry_kinds == ("ramp",)
    assert cfg.material == MiniSlopeConfig().material
    mpm = MpmConfig.from_dict({"scene": {"heap_count": [1, 2]}, "segments": [dataclasses.asdict(
        SegmentSpec("s", "sequential", 1700, "initial", 0, 2, 2.8))]})
    assert mpm.scene.heap_count == (1, 2) and isinstance(mpm.segments, tuple)
    assert isinstance(mpm.segments[0], SegmentSpec)
    assert ImportConfig.from_dict({"split_segments": [1, 1, 1]}).split_segments == (1, 1, 1)


def test_range_checks_name_field_interval_and_value():
    """Raise ValueError naming the field, the interval with its brackets and the bad value."""
    with pytest.raises(ValueError, match=r"^depth_m must be in \(0, 1.2\], got 3.0$"):
        check_in("depth_m", 3.0, 0.0, 1.2)
    with pytest.raises(ValueError, match=r"^curl_deg must be in \[0, 60\), got 60$"):
        check_in("curl_deg", 60, 0, 60, lo_open=False, hi_open=True)
    check_in("x", 0.0, 0.0, 1.0, lo_open=False)
    with pytest.raises(ValueError, match=r"^p must have low <= high, got \(2.0, 1.0\)$"):
        check_range("p", (2.0, 1.0), 0.0, 5.0)
    with pytest.raises(ValueError, match=r"^p must be a \(low, high\) pair, got \[1.0, 2.0\]$"):
        check_range("p", [1.0, 2.0], 0.0, 5.0)
    with pytest.raises(ValueError, match=r"^p\[1\] must be in \[0, 5\], got 6.0$"):
        check_range("p", (1.0, 6.0), 0.0, 5.0)


class _Mode(enum.StrEnum):
    FAST = "fast"
    EXACT = "exact"


@dataclasses.dataclass(frozen=True)
class _Demo(Config):
    """A config for the flag tests."""

    cell_count: int = 4
    """Cells per side [-]; 100 % of them."""
    size_m: float = 1.5
    """Side of the ``world`` [m]."""
    label: str = "a"
    mode: _Mode = _Mode.FAST
    """How to run."""
    verbose: bool = False
    """Print more."""
    pair: tuple[int, int] = (1, 2)
    """Not a flag type."""


def test_flags_come_from_fields():
    """Name flags in kebab case with the field's type, default and docstring; read them back by field."""
    assert field_docs(_Demo)["size_m"] == "Side of the ``world`` [m]." and "label" not in field_docs(_Demo)
    p = argparse.ArgumentParser()
    add_flags(p, _Demo, "cell_count", "size_m", "label", "mode", "verbose")
    assert flag_values(_Demo, p.parse_args([])) == {"cell_count": 4, "size_m": 1.5, "label": "a", "mode": _Mode.FAST,
                                                    "verbose": False}
    got = flag_values(_Demo, p.parse_args(["--cell-count", "7", "--size-m", "2", "--mode", "exact", "--verbose"]))
    assert _Demo(**got) == _Demo(cell_count=7, size_m=2.0, mode=_Mode.EXACT, verbose=True)
    text = p.format_help()
    assert "Cells per side [-]; 100 % of them (default 4)" in " ".join(text.split())
    assert "Side of the world [m] (default 1.5)" in " ".join(text.split())
    assert "{fast,exact}" in text
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "slow"])
    with pytest.raises(TypeError, match="no flag type"):
        add_flags(argparse.ArgumentParser(), _Demo, "pair")


def test_flags_take_other_names_and_types():
    """Rename a flag and give it its own parser; two configs' flags do not collide."""
    def positive(text: str) -> int:
        if int(text) < 1:
            raise argparse.ArgumentTypeError("must be >= 1")
        return int(text)

    p = argparse.ArgumentParser()
    add_flags(p, GridConfig, "min_points", types={"min_points": positive})
    add_flags(p, IcpConfig, "enabled", flags={"enabled": "--icp"})
    args = p.parse_args(["--min-points", "3", "--icp"])
    assert GridConfig(**flag_values(GridConfig, args)) == GridConfig(min_points=3)
    assert IcpConfig(**flag_values(IcpConfig, args)) == IcpConfig(enabled=True)
    with pytest.raises(SystemExit):
        p.parse_args(["--min-points", "0"])


def test_from_dict_is_the_function_behind_the_mixin():
    """Build any dataclass with ``from_dict``, the mixin's method."""
    assert from_dict(_Demo, {"pair": [3, 4], "mode": "exact"}) == _Demo(pair=(3, 4), mode=_Mode.EXACT)
    assert _Demo.from_dict(_Demo(label="b").to_dict()) == _Demo(label="b")
    assert _Demo().to_dict()["mode"] == "fast" and type(_Demo().to_dict()["mode"]) is str
