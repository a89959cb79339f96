"""Training schedule, losses, caches and checkpoints of the world models (paper App. A.3)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_store import structured_store

from pbbench.models import build_model
from pbbench.models.base import obs_from_batch
from pbbench.models.synthetic import random_batch
from pbbench.train import (
    Cache,
    TensorData,
    TrainConfig,
    derive_seed,
    evaluate,
    exposed_events,
    group_batches,
    load_checkpoint,
    loss_terms,
    matched_loss,
    residual_step,
    save_checkpoint,
    seeded_model,
    train_history,
    train_local,
    train_models,
)
from pbdata.dataset import TransitionView

HISTORY = ("pilebelief", "convgru", "transformer")
SMOKE = dict(local_epochs=6, residual_epochs=4, rollout_epochs=1)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small CPU kernels: one thread avoids oversubscription on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> TensorData:
    store = structured_store(tmp_path_factory.mktemp("s") / "s.zarr", seed=0, groups=6, variants=4, length=4)
    return TensorData.from_view(TransitionView(store, window="recent", k=3))


@pytest.fixture(scope="module")
def trained_local(data):
    return train_local(data, TrainConfig(**SMOKE))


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


def test_group_batches_keep_matched_groups_whole():
    """Each batch holds eight whole groups plus a share of the unmatched rows; every row appears once."""
    groups = np.repeat(np.arange(20), 4)
    groups[-8:] = -1  # groups 18 and 19 become unmatched rows
    batches = group_batches(groups, 8, np.random.default_rng(0))
    rows = np.concatenate(batches)
    assert sorted(rows) == list(range(len(groups)))
    assert [len(set(groups[b][groups[b] >= 0])) for b in batches] == [8, 8, 2]
    for b in batches:
        g = groups[b]
        assert all((g == k).sum() == 4 for k in set(g[g >= 0]))
        assert 2 <= (g < 0).sum() <= 3
    plain = group_batches(np.full(10, -1), 8, np.random.default_rng(0), batch_size=4)
    assert [len(b) for b in plain] == [4, 4, 2]


def test_losses_normalise_and_mask():
    """L_dH is valid-pixel L1 / 0.08 m; L_r uses measured channels; L_matched ignores group offsets."""
    b = random_batch(8)
    prior = build_model("local").prior
    b["target_valid"][:] = True
    b["target_outcome_measured"][:, 1] = False
    delta = b["target_delta_m"] + 0.04
    out = prior.normalise(b["target_outcome"])
    out[:, 1] += 100.0  # unmeasured channel: ignored
    terms = loss_terms(delta, out, b, prior, TrainConfig())
    torch.testing.assert_close(terms["height"], torch.tensor(0.5))
    assert float(terms["outcome"]) < 1e-6
    # a per-group constant offset costs nothing in the matched loss, a within-group difference does
    groups = b["matched_group"]
    offset = groups.float()[:, None, None] * 0.1
    tn = prior.normalise(b["target_outcome"])
    valid, measured = b["target_valid"], b["target_outcome_measured"]
    zero = matched_loss(b["target_delta_m"] + offset, tn + groups.float()[:, None], b["target_delta_m"], tn,
                        valid, measured, groups)
    assert float(zero) < 1e-5
    bumped = b["target_delta_m"].clone()
    bumped[0] += 0.08
    assert float(matched_loss(bumped, tn, b["target_delta_m"], tn, valid, measured, groups)) > 0.1
    alone = torch.arange(8)  # no group has two members
    assert float(matched_loss(bumped, tn, b["target_delta_m"], tn, valid, measured, alone)) == 0.0


@pytest.mark.parametrize("name", HISTORY)
def test_stage_two_no_gradient_reaches_prior(name, data, trained_local):
    """With the prior frozen, an update leaves its parameters untouched and gradient-free."""
    local, _ = trained_local
    model = build_model(name, local.prior)
    model.freeze_prior()
    before = {k: v.clone() for k, v in model.prior.state_dict().items()}
    opt = torch.optim.AdamW(model.residual_parameters(), lr=1e-2)
    res_before = [p.clone() for p in model.residual_parameters()]
    residual_step(model, data.rows(np.arange(16)), opt, TrainConfig())
    assert all(p.grad is None for p in model.prior.parameters())
    assert all(torch.equal(v, model.prior.state_dict()[k]) for k, v in before.items())
    assert any(not torch.equal(a, b) for a, b in zip(res_before, model.residual_parameters()))
    assert {id(p) for p in model.residual_parameters()}.isdisjoint({id(p) for p in model.prior.parameters()})


def test_cached_reads_give_the_same_update(data, trained_local):
    """Stage-two updates from cached prior outputs and reads equal the uncached ones."""
    local, _ = trained_local
    cfg = TrainConfig()
    results = []
    for cached in (False, True):
        torch.manual_seed(0)
        model = build_model("pilebelief", local.prior)
        model.freeze_prior()
        model.set_read_mode("sparse")
        opt = torch.optim.AdamW(model.residual_parameters(), lr=1e-3)
        idx = torch.arange(16)
        cache = Cache(model, data) if cached else None
        terms = residual_step(model, data.rows(idx), opt, cfg,
                              cache.local_rows(idx) if cached else None, cache.read_rows(idx, "sparse") if cached else None)
        results.append((terms, [p.detach().clone() for p in model.residual_parameters()]))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-5, abs=1e-6)
    for a, b in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_rollout_exposure_replaces_only_the_latest_event(data, trained_local):
    """exposed_events swaps each row's latest event for the detached prediction, earlier ones stay."""
    local, _ = trained_local
    model = build_model("convgru", local.prior)
    batch = data.rows(np.arange(12))
    events, _ = exposed_events(model, batch)
    mask = batch["hist_mask"]
    last = mask.long().cumsum(1).argmax(1)
    for k, ev in enumerate(events):
        orig = batch["hist_deformation_m"][:, k]
        for row in range(12):
            same = torch.equal(ev.deformation_m[row], orig[row])
            assert same == (not (mask[row].any() and last[row] == k))
            assert not ev.deformation_m.requires_grad


@pytest.mark.parametrize("name", ("local", *HISTORY))
def test_reloaded_checkpoint_predicts_identically(tmp_path, name, data, trained_local):
    """save_checkpoint -> load_checkpoint rebuilds the model (config inside) with identical predictions."""
    local, _ = trained_local
    model = local if name == "local" else build_model(name, local.prior, {"residual": {"width": 16}} if name == "pilebelief" else None)
    cfg = TrainConfig(seed=3)
    path = save_checkpoint(tmp_path / name / "model.pt", model.eval(), cfg, {"note": "test"})
    loaded, payload = load_checkpoint(path)
    assert payload["train_config"] == cfg.to_dict() and payload["model"] == name
    assert TrainConfig.from_dict(payload["train_config"]) == cfg
    batch = data.rows(np.arange(10))
    with torch.no_grad():
        a, b = model.predict_batch(batch), loaded.predict_batch(batch)
    assert torch.equal(a.delta_m, b.delta_m) and torch.equal(a.outcome, b.outcome)


@pytest.fixture(scope="module")
def smoke_panel(tmp_path_factory) -> TensorData:
    """The MiniSlope information-ablation panel at smoke scale (a few seconds to generate)."""
    from pbdata.cli import main as pbdata_main
    from pbdata.store import Store

    out = tmp_path_factory.mktemp("panel") / "ablation.zarr"
    assert pbdata_main(["generate", "minislope", "--panel", "ablation", "--scale", "smoke", "--out", str(out)]) == 0
    return TensorData.from_view(TransitionView(Store.open(out), window="recent", k=3))


def test_short_training_on_a_smoke_panel_lowers_the_loss_for_every_model(tmp_path, smoke_panel):
    """A short run of all four models on 16 smoke-panel records lowers each one's loss below its
    seeded initialisation; checkpoints are written."""
    # 16 records (one matched group, histories of 0..3 events), one update per epoch: 30 steps
    # memorise them. On the full 96-record panel the history models' in-sample gain at smoke
    # epochs was 0.03..0.4 % (spread over 10 seeds), too close to zero to assert.
    data = TensorData({k: v[:16] for k, v in smoke_panel.tensors.items()})
    cfg = TrainConfig(local_epochs=30, residual_epochs=30, rollout_epochs=1, local_lr=1e-2, residual_lr=3e-3,
                      rollout_lr=1e-3)
    models = train_models(cfg, data, out_dir=tmp_path)
    fresh_local = seeded_model("local", cfg)
    fresh_local.prior.set_outcome_normalisation(*data.outcome_stats())
    # trained / initial loss, spread over 10 training seeds on this panel (seed 0): local 0.79..0.84,
    # pilebelief 0.71..0.81, convgru 0.62..0.71, transformer 0.66..0.85; over 10 panel seeds with
    # their training seeds: local 0.68..0.91, pilebelief 0.72..0.89, convgru 0.55..0.93,
    # transformer 0.64..0.88; the worst of these 20 runs, 0.93, is far from 1. (residual_lr 1e-2 made
    # the transformer's loss turn back up, to 0.97 on one seed.)
    assert evaluate(models["local"], data)["loss_total"] < evaluate(fresh_local, data)["loss_total"]
    for name in HISTORY:
        before = evaluate(seeded_model(name, cfg, models["local"].prior), data)["loss_total"]
        assert evaluate(models[name], data)["loss_total"] < before, name
        assert (tmp_path / name / "seed0" / "model.pt").exists()


def test_training_is_deterministic_for_a_seed(data, trained_local):
    """Two runs with the same seed give bit-identical residual weights."""
    local, _ = trained_local
    cfg = TrainConfig(residual_epochs=1, rollout_epochs=1)
    w = [train_history("transformer", local.prior, data, cfg)[0].state_dict() for _ in range(2)]
    assert all(torch.equal(w[0][k], w[1][k]) for k in w[0])


def test_decision_features_of_trained_models_have_one_width(data, trained_local):
    """Every model exposes local (52) and history (36) features for the decision head."""
    local, _ = trained_local
    batch = data.rows(np.arange(4))
    for name in ("local", *HISTORY):
        model = local if name == "local" else build_model(name, local.prior)
        loc, hist = model.decision_features(obs_from_batch(batch), batch["action"], model.belief_from_batch(batch))
        assert loc.shape == (4, 52) and hist.shape == (4, 36)
        if name == "local":
            assert torch.all(hist == 0)
