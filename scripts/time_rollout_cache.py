#!/usr/bin/env python
"""Stage-three (rollout) updates of the recursive PileBelief with and without cached event reads,
interleaved in one process: the ratio of docs/benchmark.md "Where the time goes".

Usage: python scripts/time_rollout_cache.py STORE [--batches N]
(STORE: the paper revisit panel, ``$PBBENCH_RUNS/data/paper/revisit-seed0.zarr``)

table3's model (raw_events 1, spatial ConvGRU state) and window (all, k = 21) on the panel's
training targets, seeded weights, one CPU thread, the training's batches of eight matched groups.
Two identically seeded models step on the same batches, uncached (``exposed_events`` and a
tracked ``write_events``) and cached (``exposed_belief``), in alternating order batch by batch;
each update's losses must be equal, and at the end the weights, bit for bit.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pbbench.models import build_model
from pbbench.train import FrozenCache, TensorData, TrainConfig, adamw, rollout_step, seeded_model
from pbbench.train.data import group_batches
from pbdata.dataset import TransitionView
from pbdata.store import Store


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("--batches", type=int, default=32, help="updates to time (32: one epoch of the paper panel)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    store = Store.open(args.store)
    idx = store.index()
    records = idx.index[(idx["split"] == "train") & (idx["matched_group"] >= 0)].to_numpy()
    data = TensorData.from_view(TransitionView(store, records, window="all", k=21))
    cfg = TrainConfig()
    prior = seeded_model("local", cfg).prior
    models = []
    for _ in range(2):
        torch.manual_seed(0)
        m = build_model("pilebelief", prior, {"recursive": True, "raw_events": 1})
        m.freeze_prior()
        m.train()
        m.set_read_mode("sparse")
        models.append((m, adamw(m.residual_parameters(), cfg.rollout_lr, cfg)))
    t0 = time.perf_counter()
    cache = FrozenCache(models[0][0], data)
    print(f"{len(data)} training targets; cache {time.perf_counter() - t0:.1f} s", flush=True)
    batches = group_batches(data.groups, cfg.groups_per_update, np.random.default_rng(0), cfg.batch_size)
    times: dict[bool, list[float]] = {False: [], True: []}
    for i, b in enumerate(batches[: args.batches]):
        ix = torch.as_tensor(data.batch_rows(b))
        batch, local, last = data.rows(ix), cache.local_rows(ix), cache.local_rows(ix, last=True)
        reads = cache.read_rows(ix, "sparse")
        terms = {}
        for cached in ((False, True) if i % 2 == 0 else (True, False)):
            m, opt = models[int(cached)]
            t = time.perf_counter()
            terms[cached] = rollout_step(m, batch, opt, cfg, local, last, reads if cached else None)
            times[cached].append(time.perf_counter() - t)
        if terms[False] != terms[True]:
            raise SystemExit(f"batch {i}: losses differ: {terms}")
    if not all(torch.equal(a, b) for a, b in zip(models[0][0].parameters(), models[1][0].parameters())):
        raise SystemExit("weights differ")
    u, c = np.array(times[False]), np.array(times[True])
    print(f"{len(u)} updates, weights identical; uncached {u.sum():.2f} s, cached {c.sum():.2f} s: "
          f"{u.sum() / c.sum():.2f}x (per update median {np.median(u / c):.2f}x)")


if __name__ == "__main__":
    main()
