"""The three training stages of the world models: frozen prior, caches, rollout exposure, a short
training on a smoke panel, determinism and the checkpoint cache (paper App. A.3)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import single_thread
from synthetic_store import structured_store
from train_helpers import HISTORY, SMOKE, structured_data

from pbbench.models import build_model, obs_from_batch
from pbbench.protocols import onestep
from pbbench.train import (
    FrozenCache,
    TensorData,
    TrainConfig,
    exposed_events,
    key_of,
    load_or_train,
    loss_terms,
    residual_step,
    rollout_step,
    seeded_model,
    stages,
    train_history,
    train_local,
    train_models,
)
from pbdata.cli import main as pbdata_main
from pbdata.dataset import TransitionView
from pbdata.store import Store


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with single_thread():
        yield


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> TensorData:
    return structured_data(tmp_path_factory.mktemp("s"))


@pytest.fixture(scope="module")
def trained_local(data):
    return train_local(data, TrainConfig(**SMOKE))


@pytest.mark.parametrize("name", HISTORY)
def test_a_batch_without_history_is_no_update(name, data, trained_local):
    """Rows that are all first scoops give a history model no gradient: the step changes no weight and
    no optimiser state (no decay, no moments) and reports the loss."""
    local, _ = trained_local
    model = build_model(name, local.prior)
    model.freeze_prior()
    opt = torch.optim.AdamW(model.residual_parameters(), lr=1e-2, weight_decay=0.1)
    first = np.flatnonzero(~data.rows(np.arange(len(data)))["hist_mask"].any(1).numpy())
    assert len(first) > 0
    before = [p.clone() for p in model.residual_parameters()]
    terms = residual_step(model, data.rows(first), opt, TrainConfig())
    assert np.isfinite(terms["total"]) and not opt.state
    assert all(torch.equal(a, b) for a, b in zip(before, model.residual_parameters()))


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
        cache = FrozenCache(model, data) if cached else None
        terms = residual_step(model, data.rows(idx), opt, cfg,
                              cache.local_rows(idx) if cached else None, cache.read_rows(idx, "sparse") if cached else None)
        results.append((terms, [p.detach().clone() for p in model.residual_parameters()]))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-5, abs=1e-6)
    for a, b in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("memory", ["spatial", "global"])
def test_cached_event_reads_of_the_recursive_model_give_the_identical_update(memory, data, trained_local):
    """A recursive PileBelief's stage-two update from cached per-event tiles equals, bit for bit, the
    one that writes every event again (the same prior outputs in both)."""
    local, _ = trained_local
    cfg = TrainConfig()
    model = build_model("pilebelief", local.prior, {"recursive": True, "raw_events": 1, "memory": memory})
    model.freeze_prior()
    cache = FrozenCache(model, data)
    assert set(cache.reads["sparse"]) >= {"evidence", "event_maps", "event_support", "event_present"}
    assert cache.reads["sparse"]["event_maps"] is cache.reads["dense"]["event_maps"]  # kept once
    idx = torch.arange(16)
    results = []
    for mode in ("dense", "sparse"):
        for cached in (False, True):
            torch.manual_seed(0)
            m = build_model("pilebelief", local.prior, {"recursive": True, "raw_events": 1, "memory": memory})
            m.freeze_prior()
            m.set_read_mode(mode)
            opt = torch.optim.AdamW(m.residual_parameters(), lr=1e-3)
            terms = residual_step(m, data.rows(idx), opt, cfg, cache.local_rows(idx),
                                  cache.read_rows(idx, mode) if cached else None)
            results.append((terms, [p.detach().clone() for p in m.residual_parameters()], m.recurrent_updates))
    for (t0, p0, n0), (t1, p1, n1) in (results[:2], results[2:]):
        assert t0 == t1 and n0 == n1 > 0
        assert all(torch.equal(a, b) for a, b in zip(p0, p1))


@pytest.mark.parametrize("memory", ["spatial", "global"])
@pytest.mark.parametrize("raw_events", [1, 3])
def test_cached_event_reads_of_the_recursive_model_give_the_identical_rollout_update(memory, raw_events, data,
                                                                                      trained_local):
    """A recursive PileBelief's stage-three update from cached event reads (only each row's imagined
    latest event registered) equals, bit for bit, the one that writes every event twice, in both read
    modes; on a batch whose rows end their histories at different slots and one where all share it."""
    local, _ = trained_local
    cfg = TrainConfig()
    config = {"recursive": True, "raw_events": raw_events, "memory": memory}
    cache = FrozenCache(build_model("pilebelief", local.prior, config), data)
    assert cache.reads["sparse"]["kept_deformation_m"] is cache.reads["dense"]["kept_deformation_m"]  # kept once
    mask = data.rows(np.arange(len(data)))["hist_mask"].bool()
    last = mask.long().cumsum(1).argmax(1)
    same = torch.nonzero(mask.any(1) & (last == last.max()))[:, 0][:8]  # every row's latest event in one slot
    batches = [torch.arange(16), same]
    assert len(torch.unique(last[batches[0]])) > 1 and len(same) > 1
    for idx in batches:
        for mode in ("dense", "sparse"):
            results = []
            for cached in (False, True):
                torch.manual_seed(0)
                m = build_model("pilebelief", local.prior, config)
                m.freeze_prior()
                m.set_read_mode(mode)
                opt = torch.optim.AdamW(m.residual_parameters(), lr=1e-3)
                terms = [rollout_step(m, data.rows(idx), opt, cfg, cache.local_rows(idx), cache.local_rows(idx, last=True),
                                      cache.read_rows(idx, mode) if cached else None) for _ in range(2)]
                results.append((terms, [p.detach().clone() for p in m.residual_parameters()], m.recurrent_updates))
            (t0, p0, n0), (t1, p1, n1) = results
            assert t0 == t1 and n0 == n1 > 0
            assert all(torch.equal(a, b) for a, b in zip(p0, p1))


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


@pytest.fixture(scope="module")
def smoke_panel(tmp_path_factory) -> TransitionView:
    """The first 16 targets of the MiniSlope information-ablation panel at smoke scale."""
    out = tmp_path_factory.mktemp("panel") / "ablation.zarr"
    assert pbdata_main(["generate", "minislope", "--panel", "ablation", "--scale", "smoke", "--out", str(out)]) == 0
    store = Store.open(out)
    return TransitionView(store, TransitionView(store, window="recent", k=3).records[:16], window="recent", k=3)


@torch.no_grad()
def training_loss(model, data: TensorData) -> float:
    """The training objective (``loss_terms`` total, paper config) of ``model`` on all of ``data`` at once."""
    model.eval()
    b = data.rows(np.arange(len(data)))
    delta, outcome_norm, _ = model.predict_normalised(obs_from_batch(b), b["action"], model.belief_from_batch(b))
    return float(loss_terms(delta, outcome_norm, b, model.prior, TrainConfig())["total"])


def test_short_training_on_a_smoke_panel_lowers_the_loss_for_every_model(tmp_path, smoke_panel):
    """A short run of all four models on 16 smoke-panel records lowers each one's training loss and
    one-step J below its seeded initialisation; checkpoints are written."""
    # 16 records (one matched group, histories of 0..3 events), one update per epoch: 30 steps
    # memorise them. On the full 96-record panel the history models' in-sample gain at smoke
    # epochs was 0.03..0.4 % (spread over 10 seeds), too close to zero to assert.
    data = TensorData.from_view(smoke_panel)
    cfg = TrainConfig(local_epochs=30, residual_epochs=30, rollout_epochs=1, local_lr=1e-2, residual_lr=3e-3,
                      rollout_lr=1e-3)
    models = train_models(cfg, data, out_dir=tmp_path)
    fresh = {"local": seeded_model("local", cfg)}
    fresh["local"].prior.set_outcome_normalisation(*data.outcome_stats())
    fresh |= {name: seeded_model(name, cfg, models["local"].prior) for name in HISTORY}
    # trained / initial loss, spread over 10 training seeds on this panel (seed 0): local 0.79..0.84,
    # pilebelief 0.71..0.81, convgru 0.62..0.71, transformer 0.66..0.85; over 10 panel seeds with
    # their training seeds: local 0.68..0.91, pilebelief 0.72..0.89, convgru 0.55..0.93,
    # transformer 0.64..0.88; the worst of these 20 runs, 0.93, is far from 1. (residual_lr 1e-2 made
    # the transformer's loss turn back up, to 0.97 on one seed.) On the panel of content hash
    # 1ecbf822199f2dcf, training seed 0: loss 0.94, 0.98, 0.95, 0.81 and J 0.74, 0.94, 0.94, 0.92
    # for local, pilebelief, convgru, transformer.
    for name in ("local", *HISTORY):
        assert training_loss(models[name], data) < training_loss(fresh[name], data), name
        assert onestep.evaluate(models[name], smoke_panel)["J"] < onestep.evaluate(fresh[name], smoke_panel)["J"], name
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


def test_load_or_train_reuses_the_checkpoints_of_the_same_data_and_config(tmp_path, monkeypatch):
    """The first call trains and writes <root>/<key>/<model>/seed<s>/model.pt; the second loads them
    (training is not called) and predicts identically; another config trains anew."""
    store = structured_store(tmp_path / "s.zarr", seed=1, groups=2, variants=4, length=3)
    records = np.arange(store.n_records)
    cfg = TrainConfig(models=("local", "pilebelief"), local_epochs=1, residual_epochs=1, rollout_epochs=1)
    first = load_or_train(store, records, cfg, tmp_path / "ckpt", "recent", 3)
    key = key_of(store.content_hash, records.tolist(), "recent", 3, cfg.key_dict())
    assert sorted(p.parent.parent.name for p in (tmp_path / "ckpt" / key).glob("*/seed0/model.pt")) == ["local", "pilebelief"]

    def no_training(*args, **kwargs):
        raise AssertionError("trained although the checkpoints are there")

    monkeypatch.setattr(stages, "train_models", no_training)
    again = load_or_train(store, records, cfg, tmp_path / "ckpt", "recent", 3)
    batch = TensorData.from_view(TransitionView(store, records, window="recent", k=3)).rows(np.arange(4))
    with torch.no_grad():
        for name in cfg.models:
            a, b = first[name].predict_batch(batch), again[name].predict_batch(batch)
            assert torch.equal(a.delta_m, b.delta_m) and torch.equal(a.outcome, b.outcome)
    with pytest.raises(AssertionError, match="trained although"):
        load_or_train(store, records, TrainConfig(models=("local",), seed=1), tmp_path / "ckpt", "recent", 3)
