"""`pbdata` command line: help, usage errors, info and validate on good and bad stores."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata.store import Store


def pbdata(*args, check=False):
    r = subprocess.run([sys.executable, "-m", "pbdata.cli", *args], capture_output=True, text=True)
    if check:
        assert r.returncode == 0, r.stderr
    return r


@pytest.fixture
def store_path(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "s.zarr"
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, 0, 3, invalid=(2,)), make_episode(rng, 1, 2, material_group=1850)])
    return path


@pytest.mark.parametrize("cmd", [[], ["info"], ["validate"], ["view"], ["generate"], ["generate", "minislope"], ["generate", "mpm"]])
def test_every_command_has_help(cmd):
    """`--help` works for every command and exits 0."""
    r = pbdata(*cmd, "--help", check=True)
    assert "usage: pbdata" in r.stdout


@pytest.mark.parametrize("args", [["frobnicate"], ["info", "--bogus", "x"], ["generate", "minislope", "--panel", "nope", "--out", "x"]])
def test_unknown_command_or_flag_exits_2_with_usage(args):
    """Unknown commands, flags and choices print usage and a one-line error, exit 2."""
    r = pbdata(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines[0].startswith("usage: pbdata") and lines[-1].startswith("pbdata") and "error:" in lines[-1]


def test_info_reports_counts_version_and_hash(store_path):
    """info gives counts by material group and validity, schema version and the content hash."""
    r = pbdata("info", str(store_path), "--json", check=True)
    s = json.loads(r.stdout)
    assert s["records"] == 5 and s["episodes"] == 2 and s["valid"] == 4 and s["invalid"] == 1
    assert s["by_material_group"] == {"1400": 3, "1850": 2}
    assert s["failure_reasons"] == {"incomplete_retreat": 1}
    assert s["schema_version"] == "1.0" and s["content_hash"] == Store.open(store_path).content_hash
    text = pbdata("info", str(store_path), check=True).stdout
    assert "content hash" in text and "1850" in text


def test_validate_ok_and_problem_lines(store_path):
    """validate exits 0 on a good store and 1 with one line per problem on a damaged one."""
    assert pbdata("validate", str(store_path)).returncode == 0
    import zarr

    zarr.open_array(store_path / "records" / "action", mode="r+")[0] = np.full(8, 7, np.float32)
    r = pbdata("validate", str(store_path))
    assert r.returncode == 1
    assert r.stdout.strip().splitlines() == ["episode 0: content does not match its digest (records 0..2 changed)"]


def test_bad_store_path_is_one_line_exit_1(tmp_path):
    """A path that is not a store gets one line naming it, exit 1."""
    os.makedirs(tmp_path / "plain")
    for cmd in ("info", "validate"):
        r = pbdata(cmd, str(tmp_path / "plain"))
        assert r.returncode == 1
        assert len(r.stderr.strip().splitlines()) == 1 and "not a zarr v3 store" in r.stderr
