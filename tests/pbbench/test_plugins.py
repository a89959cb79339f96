"""Plug-in models: an installed package's `pilebelief.models` entry point is trained and scored by
`pbbench run table1 --models`, named in one line when it is missing or broken, and keyed by its identity.

The example package (examples/pilebelief-example-model) is installed once per module with
`pip install --no-deps --no-build-isolation --no-index --target DIR` (offline, ~2 s) and DIR goes on
sys.path / PYTHONPATH; importlib.metadata finds entry points on the path at each call.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pbbench import cli
from pbbench import leaderboard as lb
from pbbench.errors import ConfigError
from pbbench.models import build_model, canonical_name, events_from_batch, plugin_identity
from pbbench.models.synthetic import random_batch
from pbbench.models.types import obs_from_batch
from pbbench.train import TrainConfig, key_of, load_checkpoint, save_checkpoint

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "pilebelief-example-model"
TARGET = "pilebelief_example_model:HistoryMean"


@pytest.fixture(scope="module")
def example_site(tmp_path_factory) -> Path:
    """The example package installed into a fresh folder (built from a copy: setuptools writes build/
    and *.egg-info next to the sources)."""
    base = tmp_path_factory.mktemp("plugin")
    src = shutil.copytree(EXAMPLE, base / "src")
    site = base / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
                    "--target", str(site), str(src)], check=True, capture_output=True)
    return site


@pytest.fixture
def on_path(example_site, monkeypatch) -> Path:
    monkeypatch.syspath_prepend(str(example_site))
    return example_site


def fake_distribution(folder: Path, name: str, version: str, entry_points: dict[str, str]) -> Path:
    """A minimal installed distribution (a .dist-info folder) declaring ``pilebelief.models`` entry points."""
    info = folder / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text("[pilebelief.models]\n" + "".join(f"{k} = {v}\n" for k, v in entry_points.items()))
    return folder


def test_table1_trains_and_scores_a_plugin_end_to_end(example_site, tmp_path_factory, monkeypatch):
    """`pbbench run table1 --scale smoke --models local,histmean` in a fresh process: the plug-in's rows sit
    beside Local's under runs/<scale>/models/local+histmean/ (leaderboards/ untouched), the provenance names
    its package, and its checkpoint reloads as the example class."""
    # the smoke panels of test_runner.py's root, made once per session; checkpoints and results apart from its
    root = tmp_path_factory.getbasetemp() / "plugin-bench"
    shared = tmp_path_factory.getbasetemp() / "bench" / "data"
    shared.mkdir(parents=True, exist_ok=True)
    root.mkdir()
    (root / "data").symlink_to(shared)
    before = sorted(p.name for p in lb.LEADERBOARDS.glob("*")) if lb.LEADERBOARDS.exists() else []
    env = os.environ | {"PBBENCH_RUNS": str(root),
                        "PYTHONPATH": os.pathsep.join([str(example_site), str(REPO), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-m", "pbbench.cli", "run", "table1", "--scale", "smoke", "--models",
                        "local,histmean", "--no-progress"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    md = Path(r.stdout.strip().splitlines()[-1])
    assert md == root / "smoke" / "models" / "local+histmean" / "table1.md"
    rows = {(row["group"], row["metric"]): row for row in csv.DictReader(open(md.with_suffix(".csv")))}
    assert {g for g, _ in rows} == {"Local", "histmean"}
    for metric in ("J1", "J1:5", "regret"):
        assert 0 <= float(rows[("histmean", metric)]["ours"]) < 10  # finite, scored by table1's protocols
    prov = lb.read_provenance(md)
    assert prov["plugins"]["histmean"]["distribution"] == "pilebelief-example-model"
    assert prov["plugins"]["histmean"]["version"] == "0.1.0" and prov["plugins"]["histmean"]["class"] == TARGET
    assert prov["config"]["train"]["models"] == ["local", "histmean"]
    assert (sorted(p.name for p in lb.LEADERBOARDS.glob("*")) if lb.LEADERBOARDS.exists() else []) == before
    (ckpt,) = (root / "smoke" / "ckpt").glob("*/histmean/seed0/model.pt")
    monkeypatch.syspath_prepend(str(example_site))
    model, payload = load_checkpoint(ckpt)
    assert type(model).__name__ == "HistoryMean" and payload["model"] == "histmean"
    assert payload["train_config"]["models"] == ["local", "histmean"]


def test_plugin_is_named_by_entry_point_name_or_value(on_path):
    """Both spellings give the entry-point name; the name is the model's name in configs and checkpoints."""
    assert canonical_name("histmean") == canonical_name(TARGET) == "histmean"
    assert TrainConfig(models=("local", TARGET), model_configs={TARGET: {"hidden": 4}}).models == ("local", "histmean")
    model = build_model("histmean", config={"hidden": 4})
    assert model.name == "histmean" and model.config.hidden == 4


def test_plugin_identity_enters_the_cache_key_and_keeps_builtin_keys(on_path, tmp_path, monkeypatch):
    """key_dict gains the plug-in's distribution, version and class; the same class from another
    distribution keys differently; a config of built-in models has no such entry."""
    monkeypatch.syspath_prepend(str(fake_distribution(tmp_path, "other-models", "2.0", {"histmean2": TARGET})))
    a, b = TrainConfig(models=("local", "histmean")), TrainConfig(models=("local", "histmean2"))
    assert a.key_dict()["plugins"]["histmean"] == plugin_identity("histmean")
    assert plugin_identity("histmean2")["distribution"] == "other-models"
    assert plugin_identity("histmean2")["version"] == "2.0"
    assert key_of(a.key_dict()) != key_of(b.key_dict())
    assert "plugins" not in TrainConfig().key_dict()


def test_plugin_keeps_the_shared_verbs(on_path, tmp_path):
    """An empty history gives the local prior bit for bit; predict_batch equals writing the events one by one;
    imagine leaves the measured belief alone; a saved checkpoint reloads to the same predictions."""
    torch.manual_seed(0)
    model = build_model("histmean").eval()
    empty = random_batch(3, history=False)
    local = model.prior(obs_from_batch(empty), empty["action"])
    assert torch.equal(model.predict_batch(empty).delta_m, local.delta_m)
    batch = random_batch(3, seed=1)
    with torch.no_grad():  # gates start nearly closed: open them so the history matters
        model.residual.delta.bias.fill_(2.0)
        pred = model.predict_batch(batch)
        belief = model.init_belief(3, track_height=False)
        for event in events_from_batch(batch):
            belief = model.write(belief, event)
        assert torch.equal(model.predict(obs_from_batch(batch), batch["action"], belief).delta_m, pred.delta_m)
        assert not torch.equal(pred.delta_m, model.prior(obs_from_batch(batch), batch["action"]).delta_m)
        before = belief.clone()
        model.imagine(belief, obs_from_batch(batch), batch["action"])
        assert belief.equal(before)
        save_checkpoint(tmp_path / "m.pt", model)
        again, _ = load_checkpoint(tmp_path / "m.pt")
        assert torch.equal(again.predict_batch(batch).delta_m, pred.delta_m)


@pytest.mark.parametrize("entry, value, message", [
    ("nosuch", None, "unknown model 'nosuch': neither a built-in model (local, pilebelief, convgru, transformer) nor "
                     "an entry point of group 'pilebelief.models'"),
    ("broken", "no_such_module_xyz:Model", "model 'broken' (no_such_module_xyz:Model, bad-models 1.0): the entry point "
                                           "fails to import (ModuleNotFoundError: No module named 'no_such_module_xyz')"),
    ("decoder", "json:JSONDecoder", "model 'decoder' (json:JSONDecoder, bad-models 1.0): not a "
                                    "pbbench.models.world_model.WorldModel subclass"),
    ("bare", "pbbench.models.plugins:HistoryWindowModel", "building it with its default config and predicting a batch "
                                                          "failed (TypeError"),
])
def test_a_missing_or_broken_plugin_is_a_one_line_error(on_path, tmp_path, monkeypatch, entry, value, message):
    """A missing entry point, one whose module fails to import, a class that is no WorldModel or cannot be
    built: ConfigError in one line naming the entry point and what to do."""
    if value is not None:
        monkeypatch.syspath_prepend(str(fake_distribution(tmp_path, "bad-models", "1.0", {entry: value})))
    with pytest.raises(ConfigError) as e:
        TrainConfig(models=("local", entry))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_one_name_from_two_distributions_is_refused(on_path, tmp_path, monkeypatch):
    """One entry-point name declared by two distributions is refused in one line naming both."""
    monkeypatch.syspath_prepend(str(fake_distribution(tmp_path, "twin-models", "1.0", {"histmean": TARGET})))
    with pytest.raises(ConfigError, match=r"'histmean' matches several pilebelief.models entry points .*twin-models"):
        canonical_name("histmean")


def test_a_plugin_named_like_a_builtin_is_refused(tmp_path, monkeypatch):
    """An entry point with a built-in model's name is refused when selected by its value; the plain name
    stays the built-in."""
    monkeypatch.syspath_prepend(str(fake_distribution(tmp_path, "shadow-models", "1.0", {"pilebelief": "json:JSONDecoder"})))
    with pytest.raises(ConfigError, match="'pilebelief' of shadow-models 1.0 has the name of a built-in model"):
        canonical_name("json:JSONDecoder")
    assert canonical_name("pilebelief") == "pilebelief"


def test_cli_models_flag_errors_are_one_line(capsys):
    """`--models` with an unknown name, or on a table other than table1, is exit 2 with one line."""
    assert cli.main(["run", "table1", "--models", "local,nosuch", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown model 'nosuch': neither a built-in model" in err[0]
    assert cli.main(["run", "table2", "--models", "local", "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == ("pbbench: error: --models applies to table1 only (the other tables "
                                               "score fixed models); drop it for table2")
