"""The user's stores in `pbbench run` (--data DIR, --store NAME=PATH, --data-seed): opened, never
generated; each checked against what the tables need, with one-line errors that leave nothing written."""

import dataclasses

import pytest

from pbbench import cli
from pbbench import leaderboard as lb
from pbbench.context import RunContext
from pbbench.errors import RunError
from pbdata import cli as pbdata_cli
from pbdata import generate
from pbdata.generators.minislope import panels
from pbdata.generators.minislope.config import MaterialConfig, MiniSlopeConfig
from pbdata.store import Store


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """A folder with the smoke revisit and sequential panels, made by `pbdata generate`."""
    d = tmp_path_factory.mktemp("mydata")
    for panel in ("revisit", "sequential"):
        assert pbdata_cli.main(["generate", "minislope", "--panel", panel, "--scale", "smoke",
                                "--out", str(d / f"{panel}.zarr"), "--no-progress"]) == 0
    return d


def _tree(path):
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


def test_data_dir_stores_are_opened_not_generated(data_dir, tmp_path):
    """A store under --data is the one scored: same content hash, provenance says "user", nothing generated."""
    ctx = RunContext(root=tmp_path / "runs", data_dir=data_dir)
    assert ctx.store("revisit").content_hash == Store.open(data_dir / "revisit.zarr").content_hash
    assert not (tmp_path / "runs").exists()
    prov = ctx.data_provenance()["revisit"]
    assert (prov["source"], prov["generator"], prov["scale"]) == ("user", "minislope/revisit", "smoke")
    assert len(ctx.records("revisit", "val")) > 0


def test_missing_store_names_the_file_and_the_command(data_dir, capsys):
    """A table whose store is not in --data: exit 2, one line naming the path and how to make it."""
    before = _tree(data_dir)
    assert cli.main(["run", "table6", "--data", str(data_dir), "--no-progress"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert str(data_dir / "ablation.zarr") in line and "pbdata generate minislope --panel ablation" in line
    assert _tree(data_dir) == before


def test_a_store_of_another_panel_is_refused(data_dir):
    """--store revisit=<a sequential store> names both generators."""
    ctx = RunContext(store_paths={"revisit": data_dir / "sequential.zarr"})
    with pytest.raises(Exception, match=r"'minislope/sequential', not minislope/revisit"):
        ctx.store("revisit")


def test_panels_of_different_worlds_are_refused(data_dir, tmp_path):
    """A model trained on one panel is scored on another: their MiniSlope configs must agree, and the
    error names the first differing key."""
    cfg = MiniSlopeConfig(material=dataclasses.replace(MaterialConfig(), swell=(1.1, 1.2)))
    other = tmp_path / "sequential.zarr"
    generate.run(panels.plan("sequential", "smoke", 0, cfg=cfg), other, mode="create", progress=False)
    ctx = RunContext(store_paths={"revisit": data_dir / "revisit.zarr", "sequential": other})
    ctx.store("revisit")
    with pytest.raises(RunError, match=r"minislope\.material\.swell"):
        ctx.store("sequential")


def test_a_split_the_table_needs_must_have_targets(tmp_path):
    """A store without the split a table reads is a one-line error listing the splits present."""
    path = tmp_path / "revisit.zarr"
    generate.run(panels.plan("revisit", "smoke", 0, split_sizes={"train": 2}), path, mode="create", progress=False)
    ctx = RunContext(store_paths={"revisit": path})
    with pytest.raises(RunError, match=r"no 'val' targets \(splits present: train\)"):
        ctx.records("revisit", "val")


def test_data_flag_and_store_names_are_checked(data_dir, tmp_path):
    """--data must be a folder of stores (not one store, not missing); --store names must be known ones."""
    with pytest.raises(RunError, match=r"one store, not a folder of stores; pass it as --store NAME="):
        RunContext(data_dir=data_dir / "revisit.zarr")
    with pytest.raises(RunError, match="no such folder"):
        RunContext(data_dir=tmp_path / "nowhere")
    with pytest.raises(RunError, match="--store tile=...: no table reads a store of that name"):
        RunContext(store_paths={"tile": data_dir})


def test_only_reference_panels_write_leaderboards():
    """Paper scale on the generated data-seed-0 panels writes leaderboards/; a user store or another
    data seed writes under runs/."""
    assert RunContext(scale="paper").output_dir() == lb.LEADERBOARDS
    assert RunContext(scale="paper", data_seed=1).output_dir() == lb.RUNS / "paper"
    assert RunContext(scale="paper", store_paths={"tiles": lb.RUNS}).output_dir() == lb.RUNS / "paper"
