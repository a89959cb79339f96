"""A real `pbdata generate` writer killed with SIGKILL at several moments, then resumed."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from pbdata.errors import StoreError
from pbdata.store import Store

CMD = [sys.executable, "-m", "pbdata.cli", "generate", "minislope", "--panel", "sequential", "--scale", "smoke",
       "--seed", "5", "--batch-units", "1", "--no-progress"]


def _committed(path) -> int:
    try:
        return json.loads((path / "zarr.json").read_text())["attributes"]["pilebelief"]["committed"]["units"]
    except (OSError, ValueError, KeyError):
        return -1


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.zarr"
    subprocess.run(CMD + ["--out", str(out)], check=True, capture_output=True)
    return Store.open(out)


@pytest.mark.parametrize("kill_after_units, extra_delay_s", [(-1, 0.0), (0, 0.05), (1, 0.0), (1, 0.13), (2, 0.07)])
def test_kill_then_resume_matches_uninterrupted_hash(tmp_path, reference, kill_after_units, extra_delay_s):
    """After SIGKILL the store opens consistently (or is refused clearly); --resume finishes it
    with the hash of an uninterrupted run."""
    out = tmp_path / "s.zarr"
    proc = subprocess.Popen(CMD + ["--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if kill_after_units < 0 and out.exists():
            break  # the store just appeared: nothing committed yet
        if kill_after_units >= 0 and _committed(out) >= kill_after_units:
            break
        time.sleep(0.005)
    time.sleep(extra_delay_s)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    try:
        partial = Store.open(out)
    except StoreError as e:
        assert "\n" not in str(e)  # refused with a clear one-line error, never read half-written
    else:
        assert partial.validate() == []
        assert partial.n_episodes == partial.units_done <= reference.n_episodes
        # what is committed equals the reference's first episodes
        ref_digests = reference.read_digests()[: partial.n_episodes]
        assert (partial.read_digests() == ref_digests).all()
    r = subprocess.run(CMD + ["--out", str(out), "--resume"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    resumed = Store.open(out)
    assert resumed.validate() == []
    assert resumed.content_hash == reference.content_hash
    assert resumed.n_records == reference.n_records


def test_rerun_without_resume_is_refused_and_changes_nothing(tmp_path, reference):
    """Generating onto an existing store without --resume/--overwrite exits 1 and keeps it intact."""
    out = tmp_path / "s.zarr"
    subprocess.run(CMD + ["--out", str(out)], check=True, capture_output=True)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = subprocess.run(CMD + ["--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 1 and "already exists; pass --resume" in r.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
