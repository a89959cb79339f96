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


def _partial_store(path, planned_units=3, planned_records=15, done=1):
    rng = np.random.default_rng(0)
    with Store.create(path, generator="test", config={"scale": "smoke", "seed": 0}, hidden_fields=HIDDEN,
                      planned_units=planned_units, planned_records=planned_records) as s:
        s.append([make_episode(rng, e, 5) for e in range(done)], units_done=done)
    return path


def test_partial_store_says_so_in_info_and_validate_exits_3(tmp_path):
    """A store short of its plan: info shows "5 of 15 (partial ...)", validate one line and exit 3."""
    path = _partial_store(tmp_path / "p.zarr")
    text = pbdata("info", str(path), check=True).stdout
    assert "records         5 of 15 (partial: run with --resume) in 1 segments" in text
    assert "units           1 of 3 (partial)" in text
    r = pbdata("validate", str(path))
    assert r.returncode == 3
    (line,) = r.stdout.strip().splitlines()
    assert "partial store: 5 of 15 records, 1 of 3 units" in line and "--resume" in line
    s = json.loads(pbdata("info", str(path), "--json", check=True).stdout)
    assert (s["units"], s["planned_units"], s["planned_records"], s["complete"]) == (1, 3, 15, False)


def test_complete_and_unplanned_stores_validate_ok(tmp_path, store_path):
    """A complete store is ok; one made before plans were recorded is ok with "planned count unknown"."""
    done = _partial_store(tmp_path / "c.zarr", planned_units=2, planned_records=10, done=2)
    assert pbdata("validate", str(done)).stdout.strip() == f"{done}: ok"
    assert "units           2 of 2 (complete)" in pbdata("info", str(done), check=True).stdout
    r = pbdata("validate", str(store_path))
    assert r.returncode == 0 and "planned count unknown" in r.stdout
    assert "planned count unknown" in pbdata("info", str(store_path), check=True).stdout


def test_info_names_the_software_and_cpu_that_wrote_the_store(store_path):
    """info prints the library versions and CPU model kept in the store's meta."""
    text = pbdata("info", str(store_path), check=True).stdout
    (line,) = [t for t in text.splitlines() if t.startswith("made with")]
    for name in ("python", "numpy", "numba", "zarr", "CPU"):
        assert name in line


def test_validate_help_documents_the_exit_codes():
    """`pbdata validate --help` names exit 0, 1 and 3."""
    text = " ".join(pbdata("validate", "--help", check=True).stdout.split())
    assert "0 the store is whole and complete" in text and "1 it is damaged" in text and "3 it is valid but partial" in text


@pytest.mark.parametrize("seed", ["-1", "x"])
def test_negative_seed_is_a_usage_error_and_writes_nothing(tmp_path, seed):
    """--seed -1 is one error line naming the flag (exit 2) before any store is made."""
    out = tmp_path / "neg.zarr"
    r = pbdata("generate", "minislope", "--panel", "rollout", "--seed", seed, "--out", str(out), "--no-progress")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("pbdata generate minislope: error: argument --seed: must be an integer >= 0")
    assert not out.exists()


def test_out_under_a_file_is_one_line_and_writes_nothing(tmp_path):
    """--out whose parent is a regular file: one line naming it and the fix, exit 1, nothing written."""
    (tmp_path / "afile").write_text("x")
    r = pbdata("generate", "minislope", "--panel", "rollout", "--out", str(tmp_path / "afile" / "s.zarr"), "--no-progress")
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        f"pbdata: error: {tmp_path / 'afile' / 's.zarr'}: cannot be created, {tmp_path / 'afile'} is a file and "
        "not a folder; choose another --out"]
    assert sorted(os.listdir(tmp_path)) == ["afile"]


@pytest.mark.parametrize("content", [b"garbage123\n", b"PK\x03\x04junk", b""])
def test_view_model_on_a_corrupt_checkpoint_is_one_line(store_path, tmp_path, content):
    """A damaged --model file: one line naming the file and the fix (no torch internals), exit 1, no .rrd."""
    pytest.importorskip("torch")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(content)
    out = tmp_path / "x.rrd"
    r = pbdata("view", str(store_path), "--episode", "1", "--model", str(bad), "--out", str(out))
    assert r.returncode == 1
    (line,) = r.stderr.strip().splitlines()
    assert f"{bad}: damaged or not a pbbench checkpoint" in line and "pbbench run" in line
    assert "invalid literal" not in line and not out.exists()
