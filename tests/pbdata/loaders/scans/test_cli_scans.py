"""`pbdata import-scans` and `pbdata render-scans` end to end at small scale, and their round trip."""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np
import pytest
from scan_helpers import example_folder

from pbdata.cli import main
from pbdata.loaders.scans.render import SITE_OFFSET_M
from pbdata.schema import CROP_SHAPE, CropGrid, Episode, Record
from pbdata.store import Store

GRID = CropGrid()


@dataclasses.dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def pbdata(capsys):
    """Run the CLI in this process (a subprocess costs seconds of imports): pbdata(*args) -> Result."""

    def run(*args) -> Result:
        capsys.readouterr()
        try:
            code = main(list(map(str, args)))
        except SystemExit as e:  # argparse: --help and usage errors
            code = e.code
        out = capsys.readouterr()
        return Result(code, out.out, out.err)

    return run


def _pile(x, y):
    """A smooth 3 m pile round (15, 15) with a dug pit, world frame [m]."""
    return 0.3 + 2.7 * np.exp(-((x - 15.0) ** 2 + (y - 15.0) ** 2) / 18.0)


def _crop(surface, x, y, h):
    u = GRID.u0_m + np.arange(CROP_SHAPE[0])[:, None] * GRID.du_m
    v = GRID.v0_m + np.arange(CROP_SHAPE[1])[None, :] * GRID.dv_m
    return surface(x + u * math.cos(h) - v * math.sin(h), y + u * math.sin(h) + v * math.cos(h)).astype(np.float32)


def _synthetic_store(path):
    """2 segments x 2 scoops of analytic crops; the post crop has a 0.4 m pit ahead of the entry; one invalid."""
    episodes = []
    for e in range(2):
        records = []
        for t in (1, 2):
            x, y, h = 13.0 + e, 14.0 + t * 0.5, 0.3 * t - 0.2 * e
            pre = _crop(_pile, x, y, h)
            cx, cy = x + 1.5 * math.cos(h), y + 1.5 * math.sin(h)  # the pit's centre, 1.5 m ahead of the entry
            pit = _crop(lambda a, b, cx=cx, cy=cy: np.clip(0.8 - np.hypot(a - cx, b - cy), 0, 0.4), x, y, h)
            post = pre - pit
            valid = e == 0 or t == 1
            pre_v = np.ones(CROP_SHAPE, bool)
            pre_v[:, :2] = False  # a strip the source never saw: must not come back as valid
            records.append(Record(dict(
                episode_id=e, scoop_index=t, source="synthetic", scenario="unit", scene_seed=e, material_group=1400,
                collection="w", matched_group=-1, pre_height_m=np.where(pre_v, pre, np.nan).astype(np.float32),
                post_height_m=post, pre_valid=pre_v, post_valid=np.ones(CROP_SHAPE, bool),
                action_to_world=np.array([x, y, h]),
                action=np.array([math.sin(h), math.cos(h), 2.0, 0.4, 1.0, 30.0, x, y], np.float32),
                outcome=np.array([0.8 + 0.1 * t, 50.0, 0.0, 0.0] if valid else [np.nan] * 4, np.float32),
                outcome_measured=np.ones(4, bool), valid=valid, failure_reason="" if valid else "incomplete_retreat")))
        episodes.append(Episode(records))
    with Store.create(path, generator="test", config={}) as s:
        s.append(episodes)
    return Store.open(path)


def _digest(folder):
    """sha256 of the manifest and every scan's points (LAS and E57 headers carry dates and GUIDs)."""
    from pbdata.loaders.scans import read_points

    h = hashlib.sha256((folder / "manifest.csv").read_bytes())
    for p in sorted(folder.rglob("*_p*.*")):
        h.update(p.relative_to(folder).as_posix().encode() + read_points(p).xyz.tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("cmd", ["import-scans", "render-scans"])
def test_help(pbdata, cmd):
    """Both commands have --help."""
    r = pbdata(cmd, "--help")
    assert r.returncode == 0 and "usage: pbdata" in r.stdout


def test_import_cli_end_to_end(pbdata, tmp_path):
    """Import prints one summary line; a second import is refused, --resume and --overwrite are not."""
    folder = example_folder(tmp_path / "site", segments=2, scoops=2, fmt="las", count=8000)
    out = tmp_path / "real.zarr"
    r = pbdata("import-scans", str(folder), "--out", str(out), "--no-progress", "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1].startswith(f"{out}: 4 records in 2 segments: 4 valid, 0 invalid")
    r = pbdata("import-scans", str(folder), "--out", str(out), "--no-progress", "--workers", "1")
    assert r.returncode == 1 and r.stderr.strip().count("\n") == 0 and "pass --resume" in r.stderr
    assert pbdata("import-scans", str(folder), "--out", str(out), "--resume", "--no-progress", "--workers", "1").returncode == 0
    r = pbdata("import-scans", str(folder), "--out", str(out), "--overwrite", "--no-progress", "--workers", "1", "--icp",
               "--statistic", "p90")
    assert r.returncode == 0, r.stderr
    assert Store.open(out).config["import"]["grid"]["statistic"] == "p90"
    assert pbdata("validate", str(out)).returncode == 0


@pytest.mark.parametrize("args, message", [
    (["--statistic", "average"], "import-scans: statistic must be"),
    (["--split-segments", "32:8"], "import-scans: split_segments must be three shares"),
    (["--split-segments", "a:b:c"], "--split-segments: expected three integers"),
])
def test_import_cli_flag_errors_are_one_line(pbdata, tmp_path, args, message):
    folder = example_folder(tmp_path / "site", segments=1, scoops=1, count=500)
    r = pbdata("import-scans", str(folder), "--out", str(tmp_path / "s.zarr"), *args)
    assert r.returncode == 1 and message in r.stderr and r.stderr.strip().count("\n") == 0


def test_bad_manifest_is_one_line(pbdata, tmp_path):
    (tmp_path / "manifest.csv").write_text("segment_id,scoop_index\nA,1\n")
    r = pbdata("import-scans", str(tmp_path), "--out", str(tmp_path / "s.zarr"))
    assert r.returncode == 1 and r.stderr.startswith("pbdata: error: ") and "missing column 'pre_scan'" in r.stderr
    assert r.stderr.strip().count("\n") == 0


def test_render_then_import_round_trip(pbdata, tmp_path):
    """render-scans writes LAS/PLY/E57/XYZ + manifest; import-scans gives back the crops within a few cm,
    never a valid sample the source lacked, the logged volumes, and the source's failure reason."""
    src = _synthetic_store(tmp_path / "src.zarr")
    site = tmp_path / "site"
    r = pbdata("render-scans", str(src.path), "--out", str(site), "--formats", "las,ply,e57,xyz", "--no-progress",
               "--angular-step-deg", "0.4")
    assert r.returncode == 0, r.stderr
    assert {p.suffix for p in site.rglob("*_pre.*")} == {".las", ".ply", ".e57", ".xyz"}
    r = pbdata("import-scans", str(site), "--out", str(tmp_path / "real.zarr"), "--no-progress", "--icp",
               "--workers", "1")
    assert r.returncode == 0, r.stderr
    real = Store.open(tmp_path / "real.zarr")
    assert real.n_records == 4 and list(real.read("failure_reason")) == ["", "", "", "incomplete_retreat"]
    for which in ("pre", "post"):
        a, b = src.read(f"{which}_height_m"), real.read(f"{which}_height_m")
        va, vb = src.read(f"{which}_valid"), real.read(f"{which}_valid")
        assert not (vb & ~va).any() and vb[:3].mean() > 0.6  # edges, occlusion and dropout lose some
        assert np.median(np.abs(a - b)[vb]) < 0.03
    assert np.allclose(real.read("outcome")[:3, 0], [0.9, 1.0, 0.9])
    from pbdata.loaders.scans import scan_metadata

    md = scan_metadata(real)
    shift = md[["world_origin_x_m", "world_origin_y_m"]].to_numpy() - np.array(SITE_OFFSET_M)
    back = real.read("action_to_world") + np.c_[shift, np.zeros(4)]
    assert np.allclose(back, src.read("action_to_world"), atol=1e-3)
    r2 = pbdata("render-scans", str(src.path), "--out", str(tmp_path / "again"), "--formats", "las,ply,e57,xyz",
                "--no-progress", "--angular-step-deg", "0.4")
    assert r2.returncode == 0 and _digest(site) == _digest(tmp_path / "again")  # deterministic by seed
    r3 = pbdata("render-scans", str(src.path), "--out", str(site), "--no-progress")
    assert r3.returncode == 1 and "pass --overwrite" in r3.stderr


def test_render_minislope_worlds_then_import(pbdata, tmp_path):
    """--minislope-worlds scans a simulated pile round each entry; the import sees the cut and MiniSlope's V."""
    site = tmp_path / "worlds"
    r = pbdata("render-scans", "--minislope-worlds", "1", "--scoops", "1", "--out", str(site), "--no-progress",
               "--angular-step-deg", "0.6", "--formats", "laz")
    assert r.returncode == 0, r.stderr
    r = pbdata("import-scans", str(site), "--out", str(tmp_path / "w.zarr"), "--no-progress", "--workers", "1")
    assert r.returncode == 0, r.stderr
    store = Store.open(tmp_path / "w.zarr")
    assert store.read("valid").all() and store.read("pre_valid").mean() > 0.8
    cut = np.nansum(store.read("pre_height_m") - store.read("post_height_m")) * GRID.du_m * GRID.dv_m
    v = float(store.read("outcome")[0, 0])
    assert v > 0.2 and 0.3 * v < cut < 3 * v  # the scans see material leave; V and the cut differ by swell, spill
    assert pbdata("render-scans", "--out", str(tmp_path / "x")).returncode == 1  # neither a store nor worlds
