"""Checkpoint files: a save/load round trip, the format check, and the cached paper checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import single_thread
from train_helpers import HISTORY, SMOKE, structured_data

from pbbench.leaderboard import RUNS
from pbbench.models import LocalModel, build_model
from pbbench.train import CHECKPOINT_FORMAT, TensorData, TrainConfig, load_checkpoint, save_checkpoint, train_local


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[TensorData, LocalModel]:
    """Structured data and a local prior trained on it for a few epochs (non-initial weights and statistics)."""
    data = structured_data(tmp_path_factory.mktemp("s"))
    with single_thread():
        return data, train_local(data, TrainConfig(**SMOKE))[0]


@pytest.mark.parametrize("name", ("local", *HISTORY))
def test_reloaded_checkpoint_predicts_identically(tmp_path, name, trained):
    """save_checkpoint -> load_checkpoint rebuilds the model (config inside) with identical predictions."""
    data, local = trained
    model = local if name == "local" else build_model(name, local.prior, {"residual": {"width": 16}} if name == "pilebelief" else None)
    cfg = TrainConfig(seed=3)
    path = save_checkpoint(tmp_path / name / "model.pt", model.eval(), cfg, {"note": "test"})
    loaded, payload = load_checkpoint(path)
    assert payload["format"] == CHECKPOINT_FORMAT and payload["extra"] == {"note": "test"}
    assert payload["train_config"] == cfg.to_dict() and payload["model"] == name
    assert TrainConfig.from_dict(payload["train_config"]) == cfg
    batch = data.rows(np.arange(10))
    with torch.no_grad():
        a, b = model.predict_batch(batch), loaded.predict_batch(batch)
    assert torch.equal(a.delta_m, b.delta_m) and torch.equal(a.outcome, b.outcome)


def test_a_file_of_another_format_is_refused(tmp_path):
    """load_checkpoint names the file and its format when it is not a pbbench checkpoint."""
    torch.save({"format": "other/1"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a pbbench-checkpoint/1 file"):
        load_checkpoint(tmp_path / "x.pt")


CACHED = sorted((RUNS / "paper" / "ckpt").glob("*/*/seed*/model.pt"))


@pytest.mark.skipif(not CACHED, reason="no paper-scale checkpoints under runs/paper/ckpt")
def test_cached_paper_checkpoints_load():
    """Every paper-scale checkpoint under runs/ rebuilds with its configs and strict weights."""
    for path in CACHED:
        model, payload = load_checkpoint(path)
        assert model.name == payload["model"] == path.parent.parent.name
        TrainConfig.from_dict(payload["train_config"])
