"""import-scans: rows to schema records, bad rows kept with their reason, resumable, seeded splits, metadata."""

from __future__ import annotations

import numpy as np
import pytest
from scan_helpers import SITE_X_M, SITE_Y_M, cone, example_folder, row, sample, trench, write_manifest

from pbdata.loaders.scans import ImportConfig, ScanError, import_scans, read_manifest, scan_metadata, summary
from pbdata.loaders.scans.importer import assign_splits
from pbdata.store import Store


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return example_folder(tmp_path_factory.mktemp("scans") / "site", segments=3, scoops=2)


@pytest.fixture(scope="module")
def store(folder, tmp_path_factory):
    return import_scans(folder, tmp_path_factory.mktemp("out") / "real.zarr", progress=False, workers=1)


def test_records_follow_the_schema(store):
    """Every record validates; V is the logged volume, F q R are NaN and flagged unmeasured."""
    assert store.validate() == [] and store.n_records == 6 and store.n_episodes == 3
    outcome, measured = store.read("outcome"), store.read("outcome_measured")
    assert np.allclose(outcome[:, 0], [1.1, 1.2] * 3) and np.isnan(outcome[:, 1:]).all()
    assert measured[:, 0].all() and not measured[:, 1:].any()
    assert store.read("valid").all() and store.read("pre_valid").mean() > 0.95


def test_terrain_change_is_the_trench(store):
    """post - pre over the crop holds the dug trench (0.74 m3; 10 % at the example folder's 9 points a cell)."""
    pre, post = store.read("pre_height_m"), store.read("post_height_m")
    dig = np.nansum(pre - post, axis=(1, 2)) * store.grid.du_m * store.grid.dv_m
    assert np.allclose(dig, 0.7417, rtol=0.1)
    assert np.allclose(scan_metadata(store)["scan_net_volume_m3"], dig, rtol=1e-5)
    assert 0.4 < np.nanmin(pre) and np.nanmax(pre) < 3.1


def test_world_frame_and_transform(store):
    """Each segment's world origin centres its entries; action_to_world is the entry in that frame."""
    md = scan_metadata(store)
    assert np.allclose(md["world_origin_x_m"], SITE_X_M) and np.allclose(md["world_origin_y_m"], SITE_Y_M)
    t = store.read("action_to_world")
    assert np.allclose(t[:, :2], 15.0) and np.allclose(t[:, 2], np.repeat([0.0, 0.1, 0.2], 2))
    a = store.read("action")
    assert np.allclose(a[:, 0], np.sin(t[:, 2])) and np.allclose(a[:, 6:], 15.0) and np.all(a[:, 2:6] == 0)


def test_metadata_readable(store):
    """Acquisition date, segment id, extra columns and ICP fields are one call away, per record."""
    md = scan_metadata(store)
    assert list(md["segment_id"]) == ["S0", "S0", "S1", "S1", "S2", "S2"]
    assert list(md["acquisition_date"]) == ["2024-05-01"] * 4 + ["2024-05-02"] * 2
    assert list(md["collection"]) == list(md["acquisition_date"])
    assert list(md["operator"]) == ["op0", "op0", "op1", "op1", "op0", "op0"]
    assert (md["icp_status"] == 0).all() and md["icp_residual_m"].isna().all()
    assert (md["pre_point_count"] == 20_000).all()


def test_import_twice_gives_the_same_hash(folder, store, tmp_path):
    """Same folder, same flags: same content hash, whatever the worker count."""
    again = import_scans(folder, tmp_path / "again.zarr", progress=False, workers=2)
    assert again.content_hash == store.content_hash


def test_never_overwrites_without_the_flag(folder, tmp_path):
    """An existing store is refused without overwrite; a resume of a complete store adds nothing."""
    out = tmp_path / "s.zarr"
    first = import_scans(folder, out, progress=False, workers=1)
    with pytest.raises(Exception, match="already exists; pass --resume"):
        import_scans(folder, out, progress=False, workers=1)
    assert import_scans(folder, out, mode="resume", progress=False, workers=1).content_hash == first.content_hash
    other = ImportConfig(split_seed=5)
    with pytest.raises(Exception, match="different config"):
        import_scans(folder, out, other, mode="resume", progress=False, workers=1)
    assert import_scans(folder, out, other, mode="overwrite", progress=False, workers=1).n_records == 6


def test_interrupted_import_resumes_to_the_same_bytes(folder, store, tmp_path, monkeypatch):
    """A kill after the first committed batch resumes without gaps or duplicates."""
    from pbdata import generate
    from pbdata.loaders.scans import plan

    p = plan(folder)
    p.batch_units = 1
    calls = {"n": 0}
    make = p.make_unit

    def dying(u):
        calls["n"] += 1
        if calls["n"] > 1:
            raise KeyboardInterrupt
        return make(u)

    p.make_unit = dying
    out = tmp_path / "r.zarr"
    with pytest.raises(KeyboardInterrupt):
        generate.run(p, out, progress=False, workers=1)
    assert Store.open(out).n_episodes == 1
    resumed = import_scans(folder, out, mode="resume", progress=False, workers=1)
    assert resumed.content_hash == store.content_hash


def test_bad_rows_are_kept_with_their_reason(tmp_path, capsys):
    """Corrupt, missing, empty and millimetre scans, a bad value and a gap: one line each, the rest imported."""
    rng = np.random.default_rng(0)
    f = tmp_path / "site"
    from pbdata.loaders.scans import write_points

    good = lambda name, s=cone: write_points(f / name, sample(s, rng, 8000)).name  # noqa: E731
    good("a_pre.las"), good("a_post.las", trench), good("b_pre.ply"), good("c_post.ply", trench)
    (f / "b_post.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x00")
    (f / "e_pre.xyz").write_text("")
    mm = sample(cone, rng, 8000)
    mm[:, 2] *= 1000.0
    np.savetxt(f / "d_pre.xyz", mm)
    good("d_post.xyz", trench), good("e_post.xyz"), good("g_pre.e57"), good("g_post.e57", trench)
    rows = [row("A", 1, "a_pre.las", "a_post.las"), row("A", 2, "b_pre.ply", "b_post.ply"),
            row("A", 3, "missing_pre.ply", "c_post.ply"), row("B", 1, "d_pre.xyz", "d_post.xyz"),
            row("B", 2, "e_pre.xyz", "e_post.xyz"), row("B", 4, "g_pre.e57", "g_post.e57"),
            row("C", 1, "a_pre.las", "a_post.las", heading_rad=90),
            row("C", 2, "a_pre.las", "a_post.las", failure_reason="manual_interruption"),
            row("C", 2, "a_pre.las", "a_post.las"), row("C", 0, "a_pre.las", "a_post.las")]
    write_manifest(f, rows)
    store = import_scans(f, tmp_path / "s.zarr", progress=False, workers=1)
    reasons = list(store.read("failure_reason"))
    assert reasons == ["", "unreadable_post_scan", "missing_pre_scan", "units_pre_scan", "empty_pre_scan",
                       "no_manifest_row", "", "bad_manifest_value", "manual_interruption"]
    assert list(store.read("valid")) == [r == "" for r in reasons]
    assert store.validate() == []
    err = capsys.readouterr().err.splitlines()
    assert any("d_pre.xyz" in e and "column z" in e and "millimetres" in e for e in err)
    assert any("heading_rad = 90" in e and "degrees" in e for e in err)
    assert any("b_post.ply" in e and "unreadable" in e for e in err)
    line = summary(store)
    assert "7 valid" not in line and "2 valid, 7 invalid" in line and "2 rows not placed" in line
    assert "duplicate_scoop 1" in line and "bad_scoop_index 1" in line and "units_pre_scan 1" in line
    assert store.read("pre_valid")[1].any() and not store.read("post_valid")[1].any()  # the readable half is kept


def test_declared_millimetres_are_converted(tmp_path):
    """A manifest units column (or a header unit) scales the scans; the records match a metre import."""
    rng = np.random.default_rng(1)
    from pbdata.loaders.scans import write_points

    pre, post = sample(cone, rng, 10_000), sample(trench, rng, 10_000)
    write_points(tmp_path / "m" / "pre.las", pre)
    write_points(tmp_path / "m" / "post.las", post)
    write_points(tmp_path / "mm" / "pre.las", pre * 1000, units=None)
    write_points(tmp_path / "mm" / "post.csv", post * 1000, units="mm")
    write_manifest(tmp_path / "m", [row("A", 1, "pre.las", "post.las")])
    write_manifest(tmp_path / "mm", [row("A", 1, "pre.las", "post.csv", units="mm")])
    a = import_scans(tmp_path / "m", tmp_path / "a.zarr", progress=False, workers=1)
    b = import_scans(tmp_path / "mm", tmp_path / "b.zarr", progress=False, workers=1)
    assert b.read("valid").all()
    diff = np.abs(a.read("post_height_m") - b.read("post_height_m"))
    assert np.nanmedian(diff) < 1e-4 and np.nanmax(diff) < 0.02  # a point on a cell edge may round into its neighbour


@pytest.mark.parametrize("header, message", [
    ("segment_id,scoop_index,pre_scan,post_scan,bucket_volum_m3,acquisition_date,entry_x_m,entry_y_m,heading_rad",
     "missing column 'bucket_volume_m3' (found 'bucket_volum_m3': rename it to 'bucket_volume_m3')"),
    ("segment_id,scoop_index,pre_scan,post_scan,bucket_volume_m3,acquisition_date,entry_x_mm,entry_y_m,heading_rad",
     "column 'entry_x_mm' is in mm; the manifest needs 'entry_x_m' in m (divide by 1000) under that name"),
    ("segment_id,scoop_index,pre_scan,post_scan,bucket_volume_l,acquisition_date,entry_x_m,entry_y_m,heading_rad",
     "column 'bucket_volume_l' is in l; the manifest needs 'bucket_volume_m3' in m3 (divide by 1000)"),
    ("segment_id,scoop_index,pre_scan,post_scan,bucket_volume_m3,entry_x_m,entry_y_m,heading_rad",
     "missing column 'acquisition_date'; add it"),
])
def test_manifest_column_errors_are_one_line(tmp_path, header, message):
    """A missing, misspelt or wrongly-united column names the column and the fix, before anything is written."""
    (tmp_path / "manifest.csv").write_text(header + "\nA,1,a.ply,b.ply,1,2024-01-01,1,2,0\n")
    with pytest.raises(ScanError) as e:
        import_scans(tmp_path, tmp_path / "s.zarr", progress=False, workers=1)
    assert message in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "s.zarr").exists()


def test_fixed_split_column_and_its_errors(tmp_path):
    """A split column fixes each segment's split; a segment in two splits or an unknown name is refused."""
    rows = [row("A", 1, "a", "b", split="train"), row("B", 1, "a", "b", split="test")]
    write_manifest(tmp_path, rows)
    m = read_manifest(tmp_path)
    assert [r.values["split"] for r in m.rows] == ["train", "heldout"]
    write_manifest(tmp_path, rows + [row("A", 2, "a", "b", split="dev")])
    with pytest.raises(ScanError, match="segment A has rows in splits train and dev"):
        read_manifest(tmp_path)
    write_manifest(tmp_path, [row("A", 1, "a", "b", split="calibration")])
    with pytest.raises(ScanError, match="split = 'calibration'; use one of train, dev, heldout"):
        read_manifest(tmp_path)


def test_seeded_split_by_segment():
    """60 segments split 32 / 8 / 20 by the paper's shares, fixed by the seed, different for another seed."""
    ids = [f"s{i}" for i in range(60)]
    counts = list(np.random.default_rng(0).integers(1, 4, 60))
    a = assign_splits(ids, counts, ImportConfig())
    assert a == assign_splits(ids, counts, ImportConfig())
    assert a != assign_splits(ids, counts, ImportConfig(split_seed=1))
    assert set(a) == {"train", "dev", "heldout"}
    n = {k: a.count(k) for k in set(a)}
    assert abs(n["train"] - 32) <= 4 and abs(n["dev"] - 8) <= 3 and abs(n["heldout"] - 20) <= 4
