"""`pbdata.views`: world-map registration, colours, errors, and .rrd recordings read back.

Recordings are read back with rerun's own reader at the pinned rerun-sdk (``rr.chunk.RrdReader``:
the file's recording and blueprint stores, their schema, and a DataFusion table per timeline
from ``ChunkStore.reader``); those tests skip without the ``viz`` extra.
"""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import HIDDEN, make_episode, make_record

from pbdata.errors import PbdataError, StoreError
from pbdata.schema import CROP_SHAPE, OUTCOME_NAMES, CropGrid, Episode
from pbdata.store import Store
from pbdata.views import ViewError, WorldMap, record_episode, rrd_version, sdk_version, viewer_hint, viewers
from pbdata.views.rerun_view import DEPOSIT_RGB, REMOVAL_RGB, delta_rgba, imagine, terrain_mesh

ENTITIES = {
    "/world", "/world/terrain", "/world/action", "/world/footprint", "/local/pre_height_m", "/local/post_height_m",
    "/local/delta_h_m", "/local/valid", "/events", "/meta", *(f"/outcome/{n}/measured" for n in OUTCOME_NAMES),
}
MODEL_ENTITIES = {
    "/imagined/terrain", "/local/delta_h_predicted_m", "/local/delta_h_imagined_m",
    *(f"/outcome/{n}/{k}" for n in OUTCOME_NAMES for k in ("predicted", "imagined")),
}
V = "/outcome/bucket_volume_m3/measured:Scalars:scalars"


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    """Episode 0: 3 scoops, scoop 2 invalid; episode 1: 2 scoops of another material group."""
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("view") / "s.zarr"
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([make_episode(rng, 0, 3, invalid=(2,)), make_episode(rng, 1, 2, material_group=1850)])
    return path


def read_back(path):
    """A recording's one data store via rerun's RrdReader: ``steps`` (table on the scoop timeline,
    sorted by scoop), ``static`` (static table), ``entities`` and ``timelines`` (from its schema)."""
    rr = pytest.importorskip("rerun")
    pytest.importorskip("datafusion")
    reader = rr.chunk.RrdReader(path)
    (recording,) = reader.recordings()
    schema = reader.store(store=recording).schema()
    store = reader.stream(store=recording).collect()
    steps = store.reader(index="scoop").to_arrow_table().sort_by("scoop")
    static = store.reader(index=None).to_arrow_table()
    return SimpleNamespace(steps=steps, static=static, entities=set(schema.entity_paths()),
                           timelines={c.name for c in schema.index_columns()}, recording=recording)


def blueprint_views(path):
    """Sorted (view class, origin) of the default blueprint stored in a recording."""
    rr = pytest.importorskip("rerun")
    reader = rr.chunk.RrdReader(path)
    (blueprint,) = reader.blueprints()
    table = reader.stream(store=blueprint).collect().reader(index="blueprint").to_arrow_table()
    views = []
    for origin in (c for c in table.schema.names if c.endswith(":ViewBlueprint:space_origin")):
        kind = origin.replace(":space_origin", ":class_identifier")
        views += [(k[0], o[0]) for k, o in zip(table.column(kind).to_pylist(), table.column(origin).to_pylist()) if o]
    return sorted(views)


def scalars(steps, column):
    return [None if v is None else v[0] for v in steps.column(column).to_pylist()]


class ConstantPredictor:
    """dH = -0.05 m everywhere and outcome [1, 2, 3, 4]; keeps every batch it is given."""

    def __init__(self):
        self.batches = []

    def __call__(self, batch):
        self.batches.append({k: np.copy(v) for k, v in batch.items()})
        b = len(batch["record"])
        return np.full((b, *CROP_SHAPE), -0.05, np.float32), np.tile(np.arange(1, 5, dtype=np.float32), (b, 1))


# ------------------------------------------------------------------------ numpy parts


def test_world_map_registers_to_nearest_cell_and_later_crops_overwrite():
    """A crop sample lands in its nearest world cell (u along heading, v left); a later crop wins."""
    world = WorldMap(CropGrid())
    height = np.full(CROP_SHAPE, 1.5)
    valid = np.zeros(CROP_SHAPE, bool)
    valid[0, 12] = True  # u = -1, v = 0
    valid[32, 24] = True  # u = 4, v = +2.5 (left)
    transform = np.array([10.1, 10.1, np.pi / 2])  # heading north: left is west
    world.register(height, valid, transform)
    # (10.1, 10.1) + (-1)(0, 1) = (10.1, 9.1); (10.1, 10.1) + 4 (0, 1) + 2.5 (-1, 0) = (7.6, 14.1)
    assert world.height_m[36, 40] == 1.5 and world.height_m[56, 30] == 1.5
    assert np.isfinite(world.height_m).sum() == 2  # cells never observed stay NaN
    world.register(np.full(CROP_SHAPE, 2.0), np.ones(CROP_SHAPE, bool), transform)
    assert world.height_m[36, 40] == 2.0 and world.height_m[56, 30] == 2.0
    h, known = world.gather(transform)
    assert known.all() and np.all(h == 2.0)


def test_terrain_mesh_leaves_out_unobserved_cells():
    """Mesh vertices are the known cells; a triangle needs all three corners known."""
    grid = CropGrid()
    height = np.full((grid.world_cells, grid.world_cells), np.nan)
    height[10:13, 20:23] = 1.0  # a 3 x 3 block: 4 quads, 8 triangles
    vertices, triangles = terrain_mesh(height, grid)
    assert vertices.shape == (9, 3) and triangles.shape == (8, 3)
    np.testing.assert_allclose(vertices[0], [5.125, 2.625, 1.0])  # cell centre of [iy=10, ix=20]
    height[12, 20] = np.nan  # drop a corner off the quad diagonal: that quad keeps one triangle
    vertices, triangles = terrain_mesh(height, grid)
    assert vertices.shape == (8, 3) and triangles.shape == (7, 3) and triangles.max() < 8


def test_delta_colours_blue_removal_orange_deposition():
    """dH colours: white at 0, blue at -scale, orange at +scale, transparent where invalid."""
    rgba = delta_rgba(np.array([-0.2, 0.0, 0.2, 0.2]), np.array([True, True, True, False]), 0.2)
    assert tuple(rgba[0, :3]) == REMOVAL_RGB and tuple(rgba[1, :3]) == (255, 255, 255)
    assert tuple(rgba[2, :3]) == DEPOSIT_RGB and list(rgba[:, 3]) == [255, 255, 255, 0]


def test_import_pbdata_views_does_not_import_rerun():
    """Importing pbdata and pbdata.views leaves rerun unloaded."""
    code = "import sys, pbdata, pbdata.views; assert 'rerun' not in sys.modules, 'rerun imported'"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_imagined_rollout_feeds_imagined_events_back(tmp_path):
    """The rollout reads its own predicted terrain and events: a revisited crop is 5 cm lower."""
    from pbdata.dataset import TransitionView

    rng = np.random.default_rng(1)
    records = [make_record(rng, 0, t) for t in (1, 2)]
    for r in records:  # same entry and heading, so scoop 2 revisits scoop 1's cells
        r.values["action_to_world"] = np.array([15.0, 15.0, 0.3])
    path = tmp_path / "revisit.zarr"
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append([Episode(records)])
    store = Store.open(path)
    view = TransitionView(store, window="recent", k=3)
    cols = {n: store.read(n) for n in ("pre_height_m", "pre_valid", "action_to_world")}
    predictor = ConstantPredictor()
    out = imagine(view, cols, 0, predictor, store.grid)
    world1, _, known1, _ = out[0]
    measured = WorldMap(store.grid)
    measured.register(cols["pre_height_m"][0], cols["pre_valid"][0], cols["action_to_world"][0])
    np.testing.assert_allclose(world1, measured.height_m - 0.05, atol=1e-6)  # the measured pile, 5 cm lower
    second = predictor.batches[1]
    seen = WorldMap(store.grid)
    seen.height_m = world1
    expected, known = seen.gather(cols["action_to_world"][1])
    np.testing.assert_allclose(second["height_m"][0][known], expected[known], atol=1e-6)
    assert second["hist_mask"][0, 0] and np.all(second["hist_deformation_m"][0, 0][known1] == np.float32(-0.05))
    np.testing.assert_array_equal(second["hist_outcome"][0, 0], [1, 2, 3, 4])
    assert second["hist_outcome_measured"][0, 0].all()


# ----------------------------------------------------------------------------- errors


def test_missing_episode_is_a_one_line_error(store_path, tmp_path):
    """An episode id the store lacks names the store, the ids it has and the flag to fix."""
    with pytest.raises(ViewError) as e:
        record_episode(store_path, 7, tmp_path / "e.rrd")
    msg = str(e.value)
    assert "\n" not in msg and "no episode 7" in msg and "0..1" in msg and "--episode" in msg
    assert not (tmp_path / "e.rrd").exists()


def test_bad_store_is_a_one_line_error(tmp_path):
    """A path that is no store raises the store's one-line PbdataError."""
    with pytest.raises(StoreError) as e:
        record_episode(tmp_path / "missing.zarr", 0, tmp_path / "e.rrd")
    assert isinstance(e.value, PbdataError) and "\n" not in str(e.value) and "missing.zarr" in str(e.value)


@pytest.mark.parametrize("out, spawn, words", [(None, False, "--out"), ("e.txt", False, ".rrd"), (None, True, "no display")])
def test_unusable_targets_are_one_line_errors(store_path, tmp_path, monkeypatch, out, spawn, words):
    """No target, a non-.rrd file, or --spawn alone without a display: one line naming the fix."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ViewError) as e:
        record_episode(store_path, 0, None if out is None else tmp_path / out, spawn=spawn)
    assert "\n" not in str(e.value) and words in str(e.value)


def test_missing_rerun_names_the_extra(store_path, tmp_path, monkeypatch):
    """Without rerun-sdk the error names the viz extra to install."""
    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(ViewError, match=r"pip install -e '\.\[viz\]'"):
        record_episode(store_path, 0, tmp_path / "e.rrd")


# ------------------------------------------------------------------------- recordings


def test_recording_reads_back_with_entities_and_scoop_steps(store_path, tmp_path):
    """An episode's .rrd holds one recording with every entity, one step per scoop on the scoop
    timeline, NaN outcomes skipped, failures logged, static facts, and the default blueprint."""
    pytest.importorskip("rerun")
    store = Store.open(store_path)
    out = record_episode(store, 0, tmp_path / "e0.rrd")
    rec = read_back(out)
    assert rec.recording.recording_id == f"{store.content_hash[:16]}-episode0"
    assert ENTITIES <= rec.entities and not (MODEL_ENTITIES & rec.entities)
    assert rec.timelines == {"log_time", "scoop"}
    steps, static = rec.steps, rec.static
    assert steps.column("scoop").to_pylist() == [1, 2, 3]
    assert steps.column("/world/terrain:Mesh3D:vertex_positions").null_count == 0
    measured = store.read("outcome", slice(0, 3))  # (3, 4)
    assert scalars(steps, V) == pytest.approx([measured[0, 0], None, measured[2, 0]])  # invalid scoop 2 skipped
    assert scalars(steps, "/outcome/peak_force_kn/measured:Scalars:scalars") == pytest.approx(
        [measured[0, 1], None, measured[2, 1]])
    assert steps.column("/events:TextLog:text").to_pylist() == [
        ["episode 0: 3 scoops, 1 invalid"], ["scoop 2 invalid: incomplete_retreat; outcomes not measured, excluded from targets"], None]
    assert static.num_rows == 1 and static.column("/meta:material_group").to_pylist() == [[1400]]
    assert static.column("/meta:source").to_pylist() == [["test"]]
    assert static.column("/meta:scene_seed").to_pylist() == [[0]]
    assert static.column("/meta:content_hash").to_pylist() == [[store.content_hash]]
    assert blueprint_views(out) == sorted(
        [("2D", f"local/{n}") for n in ("pre_height_m", "post_height_m", "delta_h_m", "valid")]
        + [("3D", "world"), ("TextDocument", "meta"), ("TextLog", "events")]
        + [("TimeSeries", f"outcome/{n}") for n in OUTCOME_NAMES])


def test_predictor_adds_predicted_and_imagined_entities(store_path, tmp_path):
    """With a predictor the recording adds predicted dH, outcomes, the imagined rollout and their views."""
    pytest.importorskip("rerun")
    predictor = ConstantPredictor()
    out = record_episode(store_path, 1, tmp_path / "e1.rrd", predictor=predictor)
    rec = read_back(out)
    assert (ENTITIES | MODEL_ENTITIES) <= rec.entities
    assert rec.steps.column("scoop").to_pylist() == [1, 2]
    assert scalars(rec.steps, "/outcome/peak_force_kn/predicted:Scalars:scalars") == [2.0, 2.0]
    assert scalars(rec.steps, "/outcome/failure_volume_m3/imagined:Scalars:scalars") == [4.0, 4.0]
    assert rec.steps.column("/imagined/terrain:Mesh3D:vertex_positions").null_count == 0
    assert {("2D", "local/delta_h_predicted_m"), ("2D", "local/delta_h_imagined_m"), ("3D", "imagined")} <= set(
        blueprint_views(out))
    assert {"height_m", "valid", "action", "hist_height_m", "target_delta_m"} <= set(predictor.batches[0])
    assert predictor.batches[0]["episode_id"].tolist() == [1, 1]  # one measured batch of both scoops


def test_viewer_versions_follow_the_writing_release():
    """A 0.M recording opens in viewer 0.M and 0.(M+1); the pip line pins the exact writing SDK."""
    assert viewers((0, 46, 1)) == "rerun viewer 0.46 or 0.47"
    assert viewer_hint((0, 46, 1), "e.rrd") == "rerun viewer 0.46 or 0.47 (pip install rerun-sdk==0.46.1, then `rerun e.rrd`)"


def test_rrd_version_of_a_non_recording_is_a_one_line_error(tmp_path):
    """A file without the RRF2 header, or no file, names the path and how to write a recording."""
    (tmp_path / "x.rrd").write_bytes(b"PK\x03\x04 not a recording")
    for path, words in ((tmp_path / "x.rrd", "not a rerun recording"), (tmp_path / "none.rrd", "cannot read")):
        with pytest.raises(ViewError) as e:
            rrd_version(path)
        assert "\n" not in str(e.value) and words in str(e.value) and str(path) in str(e.value)


def test_view_cli_states_the_viewer_that_opens_the_file(store_path, tmp_path, capsys, monkeypatch):
    """`pbdata view --out` names the SDK release in the file's header and the viewers that open it;
    --spawn alone names the viewers the installed SDK streams to."""
    rr = pytest.importorskip("rerun")
    from pbdata import cli

    out = tmp_path / "c.rrd"
    assert cli.main(["view", str(store_path), "--episode", "0", "--out", str(out)]) == 0
    major, minor, patch = (int(v) for v in rr.__version__.split(".")[:3])
    assert rrd_version(out) == sdk_version() == (major, minor, patch)
    assert capsys.readouterr().out.strip() == (
        f"{out}: episode 0; open it with rerun viewer {major}.{minor} or {major}.{minor + 1} "
        f"(pip install rerun-sdk=={major}.{minor}.{patch}, then `rerun {out}`)")
    monkeypatch.setattr(cli, "record_episode", lambda *a, **k: None)  # a viewer window needs a display
    assert cli.main(["view", str(store_path), "--episode", "0", "--spawn"]) == 0
    assert capsys.readouterr().out.strip() == (
        f"episode 0: sent to the `rerun` viewer on PATH; rerun-sdk {major}.{minor}.{patch} logged it, "
        f"for rerun viewer {major}.{minor} or {major}.{minor + 1}")


def test_spawn_without_display_warns_and_still_writes(store_path, tmp_path, monkeypatch):
    """--spawn with --out where no viewer can open writes the file and warns instead of failing."""
    pytest.importorskip("rerun")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.warns(UserWarning, match="cannot open the rerun viewer"):
        out = record_episode(store_path, 1, tmp_path / "e.rrd", spawn=True)
    assert out == tmp_path / "e.rrd" and out.stat().st_size > 0


def test_view_model_checkpoint_adds_predictions_through_the_cli(store_path, tmp_path, capsys):
    """`pbdata view --model CKPT` loads a pbbench checkpoint (entry point) and records its
    predicted and imagined entities; a missing or foreign checkpoint is a one-line error, exit 1."""
    pytest.importorskip("rerun")
    pytest.importorskip("torch")
    from pbbench.models import build_model
    from pbbench.train import save_checkpoint
    from pbdata.cli import main

    ckpt = save_checkpoint(tmp_path / "pb" / "model.pt", build_model("pilebelief"))
    out = tmp_path / "m.rrd"
    assert main(["view", str(store_path), "--episode", "1", "--model", str(ckpt), "--out", str(out)]) == 0
    rec = read_back(out)
    assert (ENTITIES | MODEL_ENTITIES) <= rec.entities
    assert rec.steps.column("scoop").to_pylist() == [1, 2]
    capsys.readouterr()
    foreign = tmp_path / "foreign.pt"
    foreign.write_bytes(b"not a checkpoint")
    for bad, words in ((tmp_path / "none.pt", "no such checkpoint"), (foreign, "not a pbbench checkpoint")):
        assert main(["view", str(store_path), "--episode", "1", "--model", str(bad), "--out", str(tmp_path / "x.rrd")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0] and str(bad) in err[0]
    assert not (tmp_path / "x.rrd").exists()
