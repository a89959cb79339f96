"""The training config: validation, epochs, seeds and the cache keys finished checkpoints hold."""

from __future__ import annotations

import pytest

from pbbench.train import TrainConfig, derive_seed, key_of
from pbbench.train.mpm import MPM_MODEL, MPM_TRAIN

HISTORY = ("pilebelief", "convgru", "transformer")
ALL = ("local", "pilebelief", "convgru", "transformer")


def test_config_rejects_unknown_keys_and_bad_values():
    """Unknown keys and out-of-range values raise with the field's name; dicts round-trip."""
    with pytest.raises(ValueError, match="unknown keys"):
        TrainConfig.from_dict({"epochs": 3})
    with pytest.raises(ValueError, match="residual_lr"):
        TrainConfig(residual_lr=0)
    with pytest.raises(ValueError, match="models"):
        TrainConfig(models=("local", "lstm"))
    cfg = TrainConfig(epoch_scale=0.1, model_configs={"pilebelief": {"recursive": True}})
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert (cfg.epochs("local"), cfg.epochs("residual"), cfg.epochs("rollout")) == (4, 5, 2)
    paper = TrainConfig()
    assert (paper.local_lr, paper.local_epochs, paper.batch_size) == (8e-4, 35, 64)
    assert (paper.residual_lr, paper.residual_epochs, paper.groups_per_update) == (6e-4, 50, 8)
    assert (paper.rollout_lr, paper.rollout_epochs, paper.weight_decay, paper.grad_clip) == (1.5e-4, 18, 1e-4, 5.0)


def test_seeds_derive_from_one_place():
    """derive_seed is stable and differs by name."""
    assert derive_seed(0, "pilebelief", "init") == derive_seed(0, "pilebelief", "init")
    assert len({derive_seed(0, n, "init") for n in HISTORY}) == 3
    assert derive_seed(1, "pilebelief", "init") != derive_seed(0, "pilebelief", "init")


PAPER_KEY_DICT = {
    "seed": 0, "device": "cpu", "num_threads": 1, "deterministic": True, "models": list(ALL), "model_configs": {},
    "outcome_norm": "train", "local_epochs": 35, "local_lr": 8e-4, "batch_size": 64, "residual_epochs": 50,
    "residual_lr": 6e-4, "groups_per_update": 8, "rollout_epochs": 18, "rollout_lr": 1.5e-4, "weight_decay": 1e-4,
    "grad_clip": 5.0, "matched_weight": 4.0, "smooth_l1_beta": 1.0, "epoch_scale": 1.0, "cache": True, "log_every": 0,
}  # fmt: skip

KEYED_CONFIGS = {
    # name: (config, key_of("HASH", [1, 2, 3], "recent", 3, config.key_dict())), the keys recorded from
    # the code that made the cached checkpoints and results: a change here orphans all of them
    "paper": (TrainConfig(), "5f091eb63348a42c"),
    "smoke": (TrainConfig(seed=0, device="cpu", epoch_scale=0.06, models=ALL), "6b32d2a37abda76f"),
    "revisit": (TrainConfig(seed=1, models=("local", "pilebelief"),
                            model_configs={"pilebelief": {"recursive": True, "raw_events": 1}}), "3a0cbe9d67467e44"),
    "persistence": (TrainConfig(seed=2, epoch_scale=0.06, models=("local", "pilebelief"), residual_epochs=12,
                                rollout_epochs=4,
                                model_configs={"pilebelief": {"recursive": True, "raw_events": 1, "memory": "fifo"}}),
                    "04b70835fe93e0b7"),
    "mpm": (TrainConfig(seed=0, device="cpu", epoch_scale=0.02, model_configs={"pilebelief": MPM_MODEL}, **MPM_TRAIN),
            "cbc8958ccf06befd"),
    "cuda": (TrainConfig(device="cuda:0"), "22f573a3e218fe7b"),
}


@pytest.mark.parametrize("name", KEYED_CONFIGS)
def test_cache_keys_are_the_ones_cached_checkpoints_hold(name):
    """key_dict and key_of give the recorded keys: the paper, smoke, revisit, persistence, MPM and CUDA configs."""
    cfg, key = KEYED_CONFIGS[name]
    assert key_of("HASH", [1, 2, 3], "recent", 3, cfg.key_dict()) == key


def test_key_dict_leaves_out_later_fields_at_their_defaults():
    """The paper config's key_dict is the pre-MPM field set; non-default later fields enter it."""
    assert TrainConfig().key_dict() == PAPER_KEY_DICT
    mpm = KEYED_CONFIGS["mpm"][0].key_dict()
    assert mpm["outcome_scales"] == [0.2, 20.0, 0.2, 0.2] and mpm["height_loss_scale_m"] == 0.1
    assert set(mpm) == set(PAPER_KEY_DICT) | {"outcome_scales", "height_loss_scale_m"}
