"""The three training stages of the world models (paper Sec. 4.4, App. A.3).

1. local prior (``train_local``; ``fine_tune_local`` from given weights): AdamW 8e-4, 35 epochs, batch 64;
2. residual stage (``train_history``, each history model): frozen prior, AdamW 6e-4, 50
   epochs, eight matched groups per update, dense and sparse reads alternating update by update;
3. rollout stage: 18 epochs at 1.5e-4 where the latest history event of every target is
   replaced by the model's own detached prediction of it (predicted deformation and
   outcomes enter the belief as they do in an imagined rollout).

Weight decay 1e-4, gradient-norm clip 5, identical budgets for every history model (the
``TrainConfig`` defaults); the loss is ``losses.loss_terms``. While the prior is frozen its
outputs, and PileBelief's parameter-free evidence reads of measured histories (for the recursive
variant also the parameter-free part of every write: registration and tile evidence, so stage
two runs only its ConvGRU and stage three registers only the imagined latest event), are computed
once per record and reused every epoch (``FrozenCache``). ``train_models`` runs the stages for
a config; ``load_or_train`` reuses their checkpoints when the same data and config made them.
With ``TrainConfig.ddp_world_size`` > 1 each stage runs in that many processes (``ddp.Shard``):
each rank holds its own shard of the records (``ddp.owners``), draws the same global batches as
every other rank and trains on the members of each that it holds.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from pbbench.models import (
    Belief,
    Event,
    LocalModel,
    LocalOutput,
    LocalPrior,
    Obs,
    WorldModel,
    events_from_batch,
    obs_from_batch,
)
from pbbench.train.checkpoint import key_of, load_checkpoint, save_checkpoint
from pbbench.train.config import TrainConfig, configure_torch, derive_seed, seeded_model
from pbbench.train.data import TensorData, group_batches, record_batches
from pbbench.train.ddp import Shard, agree, check_world_size, is_writer, owners, rank, rank0_first
from pbbench.train.losses import loss_terms
from pbdata.dataset import TransitionView
from pbdata.store import Store

SHARED = ("event_", "kept_")
"""Prefixes of ``event_reads`` keys that do not depend on the read mode (``FrozenCache`` keeps them once)."""


class FrozenCache:
    """Per-row tensors of gradient-free work: frozen-prior outputs and static reads.

    ``local``: LocalOutput fields (N, ...) of each target; ``last_local``: of each target's
    latest history event (rollout stage); ``reads[mode]``: the model's ``static_reads`` of
    the measured history for read mode "dense" / "sparse", or for a model with learned writes
    (the recursive PileBelief) its ``event_reads``: the parameter-free part of every write, so
    stage two runs only the recurrent cell on them, and stage three (``exposed_belief``) also
    registers only each row's imagined latest event.
    """

    def __init__(self, model: WorldModel, data: TensorData, chunk: int = 128, reads: bool = True):
        self.local, self.last_local, self.reads = {}, {}, {}
        parts: dict[str, list] = {"local": [], "last_local": [], "dense": [], "sparse": []}
        mode = model.read_mode
        with torch.no_grad():
            for i in range(0, len(data), chunk):
                batch = data.rows(np.arange(i, min(i + chunk, len(data))))
                obs = obs_from_batch(batch)
                parts["local"].append(model.local(obs, batch["action"]))
                last = _last_event(batch)
                parts["last_local"].append(model.local(Obs(last.height_m, last.valid, last.transform), last.action))
                if reads and model.has_static_reads:
                    belief = model.belief_from_batch(batch)
                    for m in ("dense", "sparse"):
                        model.set_read_mode(m)
                        parts[m].append(model.static_reads(obs, belief))
                elif reads and model.has_event_reads:
                    events = events_from_batch(batch)
                    for m in ("dense", "sparse"):
                        model.set_read_mode(m)
                        # the per-event tiles and FIFOs do not depend on the read mode: kept once, for both
                        r = model.event_reads(obs, events)
                        parts[m].append(r if m == "dense" else {k: v for k, v in r.items() if not k.startswith(SHARED)})
        model.set_read_mode(mode)
        self.local = {f: torch.cat([getattr(p, f) for p in parts["local"]]) for f in LocalOutput._fields}
        self.last_local = {f: torch.cat([getattr(p, f) for p in parts["last_local"]]) for f in LocalOutput._fields}
        for m in ("dense", "sparse"):
            if parts[m] and parts[m][0] is not None:
                self.reads[m] = {k: torch.cat([p[k] for p in parts[m]]) for k in parts[m][0]}
        if "dense" in self.reads:  # shared, not copied (recursive models' per-event tiles and FIFOs)
            self.reads["sparse"] |= {k: v for k, v in self.reads["dense"].items() if k.startswith(SHARED)}

    @staticmethod
    def _take(d: Mapping[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v[idx] for k, v in d.items()}

    def local_rows(self, idx: torch.Tensor, last: bool = False) -> LocalOutput:
        return LocalOutput(**self._take(self.last_local if last else self.local, idx))

    def read_rows(self, idx: torch.Tensor, mode: str) -> dict[str, torch.Tensor] | None:
        return self._take(self.reads[mode], idx) if mode in self.reads else None


def _last_event(batch: Mapping[str, torch.Tensor]) -> Event:
    """Each row's latest present history event (B rows; slot 0 for rows without history)."""
    mask = batch["hist_mask"].bool()
    last = (mask.long().cumsum(1).argmax(1)).clamp_min(0)  # index of the last present slot
    rows = torch.arange(mask.shape[0], device=mask.device)
    ev = events_from_batch(batch)
    stack = [torch.stack([getattr(e, f) for e in ev], 1)[rows, last] for f in Event._fields]
    return Event(*stack)


# --------------------------------------------------------------------------- steps


def _optimise(loss: torch.Tensor, params: Sequence[torch.nn.Parameter], opt: torch.optim.Optimizer,
              cfg: TrainConfig) -> None:
    if loss.grad_fn is None:
        # No row reaches a trained parameter (a history model's batch of first scoops only: empty
        # history is the frozen prior exactly), so there is no gradient; stepping would still decay
        # the weights and age Adam's moments, so the update is skipped.
        return
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    opt.step()


def _run_terms(fn, model: WorldModel, batch: Mapping[str, torch.Tensor], cfg: TrainConfig, shard: Shard | None,
               *args) -> dict[str, torch.Tensor]:
    """Loss terms of ``fn`` on ``batch``: directly, or through ``shard``'s DDP module (global divisors)."""
    return fn(model, batch, cfg, *args) if shard is None else shard.terms(fn, model, batch, cfg, *args)


def _report(terms: Mapping[str, torch.Tensor], shard: Shard | None) -> dict[str, float]:
    """Loss terms as floats; of the global batch under DDP."""
    return {k: float(v.detach()) for k, v in terms.items()} if shard is None else shard.mean(terms)


def local_terms(model: WorldModel, batch: Mapping[str, torch.Tensor], cfg: TrainConfig,
                counts: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Stage-one loss terms of the local prior on ``batch`` (counts: ``loss_terms``'s divisors)."""
    out = model.prior(obs_from_batch(batch), batch["action"])
    return loss_terms(out.delta_m, out.outcome_norm, batch, model.prior, cfg, counts)


def local_step(model: WorldModel, batch: Mapping[str, torch.Tensor], opt: torch.optim.Optimizer,
               cfg: TrainConfig, shard: Shard | None = None) -> dict[str, float]:
    """One stage-one update of the local prior on ``batch`` (under DDP: this rank's part)."""
    terms = _run_terms(local_terms, model, batch, cfg, shard)
    _optimise(terms["total"], list(model.prior.parameters()), opt, cfg)
    return _report(terms, shard)


def residual_terms(model: WorldModel, batch: Mapping[str, torch.Tensor], cfg: TrainConfig,
                   local: LocalOutput | None = None, reads: Mapping[str, torch.Tensor] | None = None,
                   counts: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Stage-two loss terms (frozen prior, measured histories); caches optional."""
    obs = obs_from_batch(batch)
    belief = None if reads is not None else model.belief_from_batch(batch)
    delta, outcome_norm, _ = model.predict_normalised(obs, batch["action"], belief, local, reads)
    return loss_terms(delta, outcome_norm, batch, model.prior, cfg, counts)


def residual_step(model: WorldModel, batch: Mapping[str, torch.Tensor], opt: torch.optim.Optimizer,
                  cfg: TrainConfig, local: LocalOutput | None = None,
                  reads: Mapping[str, torch.Tensor] | None = None, shard: Shard | None = None) -> dict[str, float]:
    """One stage-two update (frozen prior) on measured histories; caches optional."""
    terms = _run_terms(residual_terms, model, batch, cfg, shard, local, reads)
    _optimise(terms["total"], model.residual_parameters(), opt, cfg)
    return _report(terms, shard)


def exposed_events(model: WorldModel, batch: Mapping[str, torch.Tensor],
                   last_local: LocalOutput | None = None) -> tuple[list[Event], Belief]:
    """History events with each row's latest event replaced by the model's detached
    prediction of it from the earlier events (predicted dH on valid cells, outcomes all
    marked measured), as an imagined rollout would have written it.

    last_local: optional cached prior outputs (B, ...) of each row's latest event.
    Returns the events and the gradient-free belief after writing all of them (for models
    whose writes have parameters only as far as the predictions needed it).
    """
    events = events_from_batch(batch)
    mask = batch["hist_mask"].bool()
    last = mask.long().cumsum(1).argmax(1)  # (B,) slot of the latest event
    has = mask.any(1)
    out = list(events)
    with torch.no_grad():
        belief = model.init_belief(mask.shape[0], mask.device, track_height=False)
        for k, ev in enumerate(events):
            rows = torch.nonzero(has & (last == k))[:, 0]
            if len(rows):  # predict only the rows whose latest event this is
                every = len(rows) == len(last)  # then skip selecting: it would copy the world maps
                sub = ev if every else Event(*(t[rows] for t in ev))
                local = last_local
                if last_local is not None and not every:
                    local = LocalOutput(*(t[rows] for t in last_local))
                delta, outcome_norm, _ = model.predict_normalised(
                    Obs(sub.height_m, sub.valid, sub.transform), sub.action, belief if every else belief.select(rows), local)
                d, o, m = ev.deformation_m.clone(), ev.outcome.clone(), ev.outcome_measured.clone()
                d[rows] = torch.where(sub.valid, delta, torch.zeros_like(delta))
                o[rows] = model.prior.denormalise(outcome_norm)
                m[rows] = True
                out[k] = ev._replace(deformation_m=d, outcome=o, outcome_measured=m)
            # rows whose latest event is k never read this belief again, so writing the
            # replaced event serves both the later predictions and the final belief
            if bool((last > k).any()) or not model.learned_writes:
                belief = model.write(belief, out[k])
    return out, belief


def exposed_belief(model: WorldModel, batch: Mapping[str, torch.Tensor], reads: Mapping[str, torch.Tensor],
                   last_local: LocalOutput | None = None) -> Belief:
    """The belief ``rollout_terms`` predicts from, for a model with learned writes and cached
    ``event_reads`` of the batch's measured history (the recursive PileBelief): ``exposed_events``
    then the tracked ``write_events``, with the same operations in the same order on the same
    values, so the same belief bit for bit. The parameter-free work of the measured events
    (registration, tile evidence, the reads before each row's latest event) comes from ``reads``;
    only each row's imagined latest event is registered, once."""
    events = events_from_batch(batch)
    mask = batch["hist_mask"].bool()
    last = mask.long().cumsum(1).argmax(1)  # (B,) slot of the latest event
    has = mask.any(1)
    B, device = mask.shape[0], mask.device
    tiles = [tuple(reads[f"event_{j}"][:, k] for j in ("maps", "responses", "support")) for k in range(len(events))]
    empty = model.init_belief(B, device, track_height=False).memory
    memory = {k: v for k, v in empty.items() if k != "state"}  # the FIFOs after all events, filled row by row
    latest = [k for k in reads if k.startswith(("latest_", "kept_"))]
    with torch.no_grad():  # exposed_events' loop: each row's latest event predicted from its earlier ones
        state = empty["state"]
        for k, ev in enumerate(events):
            rows = torch.nonzero(has & (last == k))[:, 0]
            if len(rows):
                every = len(rows) == len(last)
                sub = ev if every else Event(*(t[rows] for t in ev))
                local = last_local
                if last_local is not None and not every:
                    local = LocalOutput(*(t[rows] for t in last_local))
                r = {n: reads[n] if every else reads[n][rows] for n in latest}
                obs = Obs(sub.height_m, sub.valid, sub.transform)
                delta, outcome_norm, _ = model.predict_normalised(
                    obs, sub.action, None, local, model.latest_reads(r, state if every else state[rows], obs))
                imagined = sub._replace(deformation_m=torch.where(sub.valid, delta, torch.zeros_like(delta)),
                                        outcome=model.prior.denormalise(outcome_norm),
                                        outcome_measured=torch.ones_like(sub.outcome_measured))
                mem, t = model.write_latest(r, imagined)
                if every:
                    memory, tiles[k] = mem, t
                else:
                    memory = {n: _put_rows(v, rows, mem[n]) for n, v in memory.items()}
                    tiles[k] = tuple(_put_rows(a, rows, b) for a, b in zip(tiles[k], t))
            if bool((last > k).any()):
                state = model.write_tiles(state, tiles[k], ev.present)
    state = empty["state"]
    for k, ev in enumerate(events):  # write_events' loop, tracked: the learned part of every write
        state = model.write_tiles(state, tiles[k], ev.present)
    n = sum(e.present.long() for e in events)
    zeros = torch.zeros(B, dtype=torch.int64, device=device)
    return Belief(zeros + n, zeros.clone(), {**memory, "state": state})


def _put_rows(full: torch.Tensor, rows: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    """A copy of ``full`` with rows ``rows`` replaced by ``part``."""
    out = full.clone()
    out[rows] = part
    return out


def rollout_terms(model: WorldModel, batch: Mapping[str, torch.Tensor], cfg: TrainConfig,
                  local: LocalOutput | None = None, last_local: LocalOutput | None = None,
                  reads: Mapping[str, torch.Tensor] | None = None,
                  counts: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Stage-three loss terms: the latest history event is the model's own detached prediction.

    reads: optional cached ``event_reads`` of the batch (a model with learned writes; ``exposed_belief``)."""
    if reads is not None and model.learned_writes:
        belief = exposed_belief(model, batch, reads, last_local)
    else:
        events, belief = exposed_events(model, batch, last_local)
        if model.learned_writes:  # the history encoding needs gradients: write again, tracked
            belief = model.init_belief(batch["height_m"].shape[0], batch["height_m"].device, track_height=False)
            belief = model.write_events(belief, events)
    delta, outcome_norm, _ = model.predict_normalised(obs_from_batch(batch), batch["action"], belief, local)
    return loss_terms(delta, outcome_norm, batch, model.prior, cfg, counts)


def rollout_step(model: WorldModel, batch: Mapping[str, torch.Tensor], opt: torch.optim.Optimizer,
                 cfg: TrainConfig, local: LocalOutput | None = None,
                 last_local: LocalOutput | None = None, reads: Mapping[str, torch.Tensor] | None = None,
                 shard: Shard | None = None) -> dict[str, float]:
    """One stage-three update: the latest history event is the model's own detached prediction
    (caches optional; ``reads``: a learned-writes model's cached ``event_reads``)."""
    terms = _run_terms(rollout_terms, model, batch, cfg, shard, local, last_local, reads)
    _optimise(terms["total"], model.residual_parameters(), opt, cfg)
    return _report(terms, shard)


# --------------------------------------------------------------------------- loops


def adamw(params: Sequence[torch.nn.Parameter], lr: float, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with the run's weight decay; the fused kernel (5x faster steps for many small tensors)."""
    return torch.optim.AdamW(list(params), lr=lr, weight_decay=cfg.weight_decay, fused=True)


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} if rows else {}


def _log(cfg: TrainConfig, name: str, stage: str, epoch: int, n: int, terms: dict[str, float], t0: float) -> None:
    if cfg.log_every and is_writer() and ((epoch + 1) % cfg.log_every == 0 or epoch + 1 == n):  # DDP: rank 0 logs
        print(f"{name:<12} {stage:<8} epoch {epoch + 1:>3}/{n}  loss {terms['total']:.4f}  "
              f"(dH {terms['height']:.4f}  r {terms['outcome']:.4f}  matched {terms['matched']:.4f})  "
              f"{time.perf_counter() - t0:.0f} s", flush=True)


def shard_data(data: TransitionView | TensorData, cfg: TrainConfig) -> TensorData:
    """The training data this process trains on: all of it in one process; under DDP
    (``cfg.ddp_world_size`` > 1) this rank's shard (``ddp.owners``), read alone from a view's store,
    or taken from data already in memory. A shard passes through unchanged."""
    if isinstance(data, TensorData) and (cfg.ddp_world_size == 1 or data.rows_held is not None):
        return data
    if cfg.ddp_world_size == 1:
        return TensorData.from_view(data, cfg.device)
    check_world_size(cfg)
    if isinstance(data, TensorData):
        episode, groups = data.tensors["episode_id"].cpu().numpy(), data.groups
    else:
        episode = data.index["episode_id"].to_numpy()[data.records]
        groups = data.index["matched_group"].to_numpy()[data.records]
    held = np.flatnonzero(owners(episode, groups, cfg.ddp_world_size) == rank())
    return data.shard(held) if isinstance(data, TensorData) else TensorData.from_view(data, cfg.device, rows=held)


def train_local(data: TensorData, cfg: TrainConfig,
                init: LocalModel | None = None) -> tuple[LocalModel, list[dict[str, float]]]:
    """Stage one: a fresh seeded local prior trained on ``data``, or with ``init`` a copy of that Local
    model trained on (``init`` is untouched; ``fine_tune_local``); returns the Local model and epoch
    losses. Outcome normalisation "train" and "fixed" replace a copy's own."""
    data = shard_data(data, cfg)
    if init is None:
        model = seeded_model("local", cfg)
    else:
        model = copy.deepcopy(init).to(cfg.device)
        for p in model.prior.parameters():
            p.requires_grad_(True)
    if cfg.outcome_norm == "train":
        # the store's saved statistics of the whole training set; under DDP rank 0 computes and
        # saves them first when absent (one streaming pass), the other ranks then read them
        stats = rank0_first(data.outcome_stats) if cfg.ddp_world_size > 1 else data.outcome_stats()
        model.prior.set_outcome_normalisation(*stats)
    elif cfg.outcome_norm == "fixed":
        model.prior.set_outcome_normalisation(torch.zeros(4), torch.tensor(cfg.outcome_scales))
    model.train()
    opt = adamw(model.prior.parameters(), cfg.local_lr, cfg)
    rng = np.random.default_rng(derive_seed(cfg.seed, "local", "batches"))
    shard = Shard.of(cfg, model)
    history, n, t0 = [], cfg.epochs("local"), time.perf_counter()
    for epoch in range(n):  # DDP: global batches over every rank's rows, of which this rank holds some
        rows = [local_step(model, data.rows(data.batch_rows(b)), opt, cfg, shard)
                for b in record_batches(data.n_total, cfg.batch_size, rng)]
        history.append(_mean(rows))
        _log(cfg, "local", "local", epoch, n, history[-1], t0)
    model.eval()
    return model, history


def fine_tune_local(pretrained: LocalModel, data: TensorData, cfg: TrainConfig) -> LocalModel:
    """A copy of ``pretrained`` trained by stage one of ``cfg`` on ``data`` (``pretrained`` is untouched),
    with ``train_local``'s batch order; its outcome normalisation is set to ``cfg``'s fixed scales first.

    ``cfg.outcome_norm`` must be "fixed" (the MPM protocol's): a statistic of the new data would differ
    between the transfer study's arms only by name, and the MPM protocol uses none."""
    if cfg.outcome_norm != "fixed":
        raise ValueError(f"fine_tune_local: outcome_norm must be 'fixed' (the MPM protocol's), got {cfg.outcome_norm!r}")
    return train_local(data, cfg, init=pretrained)[0]


def train_history(name: str, prior: LocalPrior, data: TensorData,
                  cfg: TrainConfig) -> tuple[WorldModel, list[dict[str, float]]]:
    """Stages two and three for history model ``name`` around a copy of the frozen ``prior``."""
    data = shard_data(data, cfg)
    model = seeded_model(name, cfg, prior)
    model.freeze_prior()
    model.train()
    params = model.residual_parameters()
    groups = data.groups  # of every training row: DDP ranks draw the same global batches
    cache = FrozenCache(model, data) if cfg.cache else None  # of the rows this process holds
    shard = Shard.of(cfg, model)
    history, t0 = [], time.perf_counter()

    opt = adamw(params, cfg.residual_lr, cfg)
    rng = np.random.default_rng(derive_seed(cfg.seed, name, "residual"))
    n = cfg.epochs("residual")
    for epoch in range(n):
        rows = []
        for i, b in enumerate(group_batches(groups, cfg.groups_per_update, rng, cfg.batch_size)):
            mode = ("dense", "sparse")[i % 2]  # alternating reads of the same evidence (App. A.3)
            model.set_read_mode(mode)
            idx = torch.as_tensor(data.batch_rows(b), device=cfg.device)
            local = cache.local_rows(idx) if cache else None
            reads = cache.read_rows(idx, mode) if cache else None
            rows.append(residual_step(model, data.rows(idx), opt, cfg, local, reads, shard))
        history.append(_mean(rows))
        _log(cfg, name, "residual", epoch, n, history[-1], t0)

    model.set_read_mode("sparse")
    opt = adamw(params, cfg.rollout_lr, cfg)
    rng = np.random.default_rng(derive_seed(cfg.seed, name, "rollout"))
    n = cfg.epochs("rollout")
    for epoch in range(n):
        rows = []
        for b in group_batches(groups, cfg.groups_per_update, rng, cfg.batch_size):
            idx = torch.as_tensor(data.batch_rows(b), device=cfg.device)
            local = cache.local_rows(idx) if cache else None
            last = cache.local_rows(idx, last=True) if cache else None
            reads = cache.read_rows(idx, "sparse") if cache and model.has_event_reads else None
            rows.append(rollout_step(model, data.rows(idx), opt, cfg, local, last, reads, shard))
        history.append(_mean(rows))
        _log(cfg, name, "rollout", epoch, n, history[-1], t0)
    model.eval()
    return model, history


def train_models(cfg: TrainConfig, train: TransitionView | TensorData,
                 out_dir: str | Path | None = None) -> dict[str, WorldModel]:
    """Train ``cfg.models`` on ``train`` (the local prior first); save checkpoints under
    ``out_dir/<model>/seed<seed>/model.pt`` when given. Returns the trained models.

    Under DDP pass the view: each rank then reads only its shard of the records from the store."""
    configure_torch(cfg)
    data = shard_data(train, cfg)  # DDP: this rank's shard of the records, the only ones it reads
    local, hist = train_local(data, cfg)
    models: dict[str, WorldModel] = {"local": local}
    logs = {"local": hist}
    for name in cfg.models:
        if name != "local":  # every other model, built-in or plug-in, corrects the frozen prior
            models[name], logs[name] = train_history(name, local.prior, data, cfg)
    if out_dir is not None:
        for name in cfg.models:
            save_checkpoint(Path(out_dir) / name / f"seed{cfg.seed}" / "model.pt", models[name], cfg,
                            {"losses": logs[name], "train_records": data.n_total})
    return {n: models[n] for n in cfg.models}


def load_or_train(store: Store, records: np.ndarray, cfg: TrainConfig, ckpt_root: str | Path, window: str = "all",
                  k: int = 3) -> dict[str, WorldModel]:
    """``cfg.models`` trained on ``records`` of ``store`` (a TransitionView of ``window``, ``k``),
    loaded from ``ckpt_root/<key>/<model>/seed<seed>/model.pt`` when all are there.

    The key hashes the store's content, the records, the window, k and ``cfg.key_dict()``; a
    missing checkpoint trains every model again and writes all of them. Under DDP rank 0's key
    and answer hold on every rank (its device names the key), and rank 0 alone writes.
    """
    key = agree(key_of(store.content_hash, np.asarray(records).tolist(), window, k, cfg.key_dict()))
    base = Path(ckpt_root) / key
    paths = {m: base / m / f"seed{cfg.seed}" / "model.pt" for m in cfg.models}
    if agree(all(p.exists() for p in paths.values())):
        return {m: load_checkpoint(p, cfg.device)[0] for m, p in paths.items()}
    return train_models(cfg, TransitionView(store, records, window=window, k=k), out_dir=base)
