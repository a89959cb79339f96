"""A collection that grows window by window: time budgets, unit checkpoints that travel, and
committed partial archives (docs/mpm.md, "GPU windows").

Default run: the archive's pack / join / unpack, the checkpoint array packing, and every
committed ``data/mpm-partial-w*`` archive validating (the time budget itself: test_mpm_budget.py).
Slow: the smoke MPM segment stopped by its budget after one scoop, packed, unpacked elsewhere
and resumed to completion.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import HIDDEN, make_episode

from pbdata import generate
from pbdata.errors import PbdataError
from pbdata.generators.mpm import archive
from pbdata.store import Store

REPO = Path(__file__).resolve().parents[4]


def test_checkpoint_arrays_pack_small_and_back_exactly():
    """Byte-shuffle and deflate state arrays; unpack them bit for bit; a pile at rest packs small."""
    from pbdata.generators.mpm.collect import _pack_array, _unpack_array

    rng = np.random.default_rng(0)
    q = (15.0 + rng.uniform(-1, 1, (5000, 3))).astype(np.float32)
    rest = np.zeros((5000, 3, 3), np.float32)
    status = rng.integers(0, 4, 5000).astype(np.int8)
    for a in (q, rest, status, np.eye(3, dtype=np.float32)[None].repeat(7, 0)):
        b = _unpack_array(_pack_array(a))
        assert b.dtype == a.dtype and b.shape == a.shape and b.tobytes() == a.tobytes()
    assert len(_pack_array(rest)["zlib"]) < 0.01 * rest.nbytes
    assert len(_pack_array(q)["zlib"]) < 0.8 * q.nbytes  # the exponent bytes of 14..16 m repeat


def _store_with_units(root: Path, checkpoint_bytes: dict[str, int]) -> Path:
    path = root / "mpm.zarr"
    with Store.create(path, generator="mpm/test", config={"scale": "test", "scenes_per_batch": 2},
                      hidden_fields=HIDDEN, planned_units=3) as s:
        s.append([make_episode(np.random.default_rng(0), 0, 3)], units_done=1)
    units = root / "mpm.zarr.units" / "unit-0001"
    units.mkdir(parents=True)
    for name, n in checkpoint_bytes.items():
        (units / name).write_bytes(np.random.default_rng(len(name)).bytes(n))  # incompressible
    (units / "segment-0009.tmp").write_bytes(b"half written")
    return path


def test_partial_store_packs_into_pieces_and_unpacks_whole(tmp_path):
    """Pack store + checkpoints into pieces under the size limit with a manifest; join checks every
    piece; unpack restores the same files; a damaged piece is refused."""
    path = _store_with_units(tmp_path / "src", {"segment-0002.pkl": 300_000, "segment-0003.pkl": 200_000})
    out = tmp_path / "OUT"
    m = archive.pack(path, out, window=3, piece_mib=0.25, extra={"gpu": "test"})
    names = sorted(p.name for p in out.iterdir())
    assert names == ["mpm-partial-w03.json"] + [f"mpm-partial-w03.tar.gz.{k:03d}" for k in range(len(m["pieces"]))]
    assert len(m["pieces"]) >= 2 and all(p["bytes"] <= 0.25 * archive.MIB for p in m["pieces"])
    assert m["summary"]["units"] == 1 and m["summary"]["planned_units"] == 3 and m["gpu"] == "test"
    assert m["checkpoints"] == ["mpm.zarr.units/unit-0001/segment-0002.pkl", "mpm.zarr.units/unit-0001/segment-0003.pkl"]
    assert m["dropped_checkpoints"] == []
    joined = archive.join(out / "mpm-partial-w03.json")
    assert archive.sha256_of(joined) == m["sha256"]
    dest = tmp_path / "dest"
    assert archive.unpack(joined, dest) == ["mpm.zarr", "mpm.zarr.units"]
    got = Store.open(dest / "mpm.zarr")
    assert got.content_hash == Store.open(path).content_hash and got.validate() == []
    for name in ("segment-0002.pkl", "segment-0003.pkl"):
        assert (dest / "mpm.zarr.units/unit-0001" / name).read_bytes() == (path.parent / "mpm.zarr.units/unit-0001" /
                                                                             name).read_bytes()
    assert not (dest / "mpm.zarr.units/unit-0001/segment-0009.tmp").exists()  # half-written: left out
    assert (path / ".writer.lock").exists() and not (dest / "mpm.zarr" / ".writer.lock").exists()
    piece = out / m["pieces"][1]["file"]
    piece.write_bytes(piece.read_bytes()[:-1] + b"x")
    with pytest.raises(PbdataError, match="sha256 differs from the manifest"):
        archive.join(out / "mpm-partial-w03.json")


def test_pack_leaves_out_the_largest_checkpoints_when_the_whole_would_not_fit(tmp_path):
    """Drop checkpoints largest first until the archive fits, and name them; the store always stays."""
    path = _store_with_units(tmp_path / "src", {"segment-0002.pkl": 600_000, "segment-0003.pkl": 100_000})
    m = archive.pack(path, tmp_path / "OUT", window=1, piece_mib=0.25, max_total_mib=0.5)
    assert m["dropped_checkpoints"] == ["mpm.zarr.units/unit-0001/segment-0002.pkl"]
    assert m["checkpoints"] == ["mpm.zarr.units/unit-0001/segment-0003.pkl"] and m["bytes"] <= 0.5 * archive.MIB
    with pytest.raises(PbdataError, match="the store alone packs to"):
        archive.pack(path, tmp_path / "OUT2", window=1, max_total_mib=0.001)


def test_latest_finds_the_highest_window_and_checks_its_archive(tmp_path):
    """Pick the sidecar of the highest window; refuse an archive whose sha256 differs from it."""
    path = _store_with_units(tmp_path / "src", {})
    for w in (2, 10):
        m = archive.pack(path, tmp_path / "data", window=w)
        archive.join(tmp_path / "data" / f"{m['name']}.json")
    assert archive.latest(tmp_path / "data").name == "mpm-partial-w10.json"
    assert archive.check_committed(tmp_path / "data/mpm-partial-w10.json").name == "mpm-partial-w10.tar.gz"
    (tmp_path / "data/mpm-partial-w10.tar.gz").write_bytes(b"not it")
    with pytest.raises(PbdataError, match="sha256 differs"):
        archive.check_committed(tmp_path / "data/mpm-partial-w10.json")
    assert archive.latest(tmp_path / "nothing") is None


def test_every_committed_partial_archive_validates(tmp_path):
    """Each data/mpm-partial-wNN archive matches its sidecar and holds a valid MPM store (`pbdata
    validate`: 0 whole, 3 partial) whose content hash is the sidecar's."""
    sidecars = sorted((REPO / "data").glob("mpm-partial-w*.json"))
    if not sidecars:
        pytest.skip("no partial MPM collection committed under data/ yet (it is made on a GPU, docs/mpm.md)")
    for sidecar in sidecars:
        m = json.loads(sidecar.read_text())
        archive_path = archive.check_committed(sidecar)
        assert archive_path.stat().st_size <= archive.COMMIT_MAX_MB * 1e6
        dest = tmp_path / sidecar.stem
        archive.unpack(archive_path, dest)
        r = subprocess.run([sys.executable, "-m", "pbdata.cli", "validate", str(dest / m["store"])],
                           capture_output=True, text=True)
        assert r.returncode in (0, 3), r.stdout + r.stderr
        assert Store.open(dest / m["store"]).content_hash == m["summary"]["content_hash"]


def test_the_newest_committed_partial_archive_resumes_under_this_code(tmp_path):
    """Every segment checkpoint of the newest data/mpm-partial-wNN loads under this code's physics
    version (what the next GPU window continues from): a physics change that strands them fails here."""
    from pbdata.generators.mpm import collect
    from pbdata.generators.mpm.config import config_for_scale

    sidecar = archive.latest(REPO / "data")
    if sidecar is None:
        pytest.skip("no partial MPM collection committed under data/ yet (it is made on a GPU, docs/mpm.md)")
    m = json.loads(Path(sidecar).read_text())
    dest = tmp_path / "x"
    archive.unpack(archive.check_committed(sidecar), dest)
    stored = Store.open(dest / m["store"]).config
    cfg = dataclasses.replace(config_for_scale(stored["scale"], stored["seed"]),
                              scenes_per_batch=stored["scenes_per_batch"])
    assert cfg.to_dict() == stored
    ckpts = sorted(dest.glob(m["store"] + ".units/unit-*/segment-*.pkl"))
    assert len(ckpts) == len([c for c in m["checkpoints"] if c.endswith(".pkl")]) > 0
    for path in ckpts:
        saved = collect._load_checkpoint(path, cfg, int(path.stem.split("-")[1]))
        assert saved["records"] or saved["scene"] is not None


# ------------------------------------------------------------------ Newton on CPU
@pytest.mark.slow
def test_budget_stopped_segment_travels_and_resumes_elsewhere(tmp_path, monkeypatch):
    """Stop a two-scoop smoke segment by its budget after scoop 1 (at its checkpoint), pack the
    partial store, unpack it in another folder, resume there: scoop 2 only, a whole valid store
    whose first record is the one packed."""
    pytest.importorskip("newton")
    from pbdata.generators.mpm import collect
    from pbdata.generators.mpm.config import SegmentSpec, config_for_scale

    cfg = config_for_scale("smoke")
    cfg = dataclasses.replace(cfg, segments=(SegmentSpec("mpm-test", "unit", 1850, "initial", 0, 2, 2.8),))
    calls = []

    def fits(self, seconds):  # settle and scoop 1 fit, scoop 2 does not
        calls.append(seconds)
        return len(calls) <= 2

    monkeypatch.setattr(collect.TimeBudget, "fits", fits)
    seen = []
    out = tmp_path / "gpu" / "mpm.zarr"
    p = collect.plan(config=cfg, progress=False, on_scoop=lambda i: seen.append(i["scoop_index"]))
    store = generate.run(p, out, progress=False, workers=1, time_budget_s=3600)
    assert store.n_records == 0 and store.complete is False and seen == [1] and len(calls) == 3
    assert calls[0] is None and calls[2] is not None  # nothing timed before the settle; scoop 2 was estimated
    ckpt = generate.unit_dir_of(out) / "unit-0000" / "segment-0000.pkl"
    assert ckpt.exists()

    m = archive.pack(out, tmp_path / "OUT", window=1)
    assert m["checkpoints"] == ["mpm.zarr.units/unit-0000/segment-0000.pkl"]
    here = tmp_path / "here"
    archive.unpack(archive.join(tmp_path / "OUT" / "mpm-partial-w01.json"), here)
    monkeypatch.undo()
    seen.clear()
    p = collect.plan(config=cfg, progress=False, on_scoop=lambda i: seen.append(i["scoop_index"]))
    done = generate.run(p, here / "mpm.zarr", mode="resume", progress=False, workers=1)
    assert seen == [2] and done.complete and done.n_records == 2 and done.validate() == []
    assert not generate.unit_dir_of(here / "mpm.zarr").exists()
    first = collect._load_checkpoint(ckpt, cfg, 0)["records"][0]
    np.testing.assert_array_equal(done.read("post_height_m")[0], first["post_height_m"])
