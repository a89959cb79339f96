"""`pbbench run table5`: prediction on held-out segments of scan data (paper Sec. 5.6.2, App. D).

The store is one made by `pbdata import-scans` (``--data STORE``); without it the run builds the
simulated-scanner set (`pbdata render-scans` of MiniSlope episodes, then `import-scans`) under
``runs/``, and the leaderboard says so: it is a test of the pipeline on rendered scans, not field
data. Splits are the store's segment split (train / dev / heldout).

Per training seed: Local and a capacity-matched Local (the prior widened to PileBelief's parameter
count) are trained on the train segments, PileBelief around the selected Local's frozen prior;
each model's epoch budget is chosen among ``EPOCH_CHOICES`` by J_real on the dev segments only.
The trained PileBelief is then also evaluated with zeroed evidence (zero history input) and with
matched shuffled histories (``protocols.real``). Errors are segment-equal means on the held-out
segments; rows give one value per seed, and the ``X - PileBelief`` rows the per-segment J_real
differences (mean over seeds) with their interval over segments.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pbbench import leaderboard as lb
from pbbench.context import RunContext
from pbbench.errors import ConfigError
from pbbench.models import build_model
from pbbench.protocols import real
from pbbench.protocols.metrics import J_REAL_HEIGHT_SCALE_M, J_REAL_VOLUME_SCALE_M3
from pbbench.train import TensorData, TrainConfig, configure_torch, train_history, train_local
from pbdata.errors import StoreError

METRICS = ("height_mm", "volume_m3", "J_real")
PAPER_TABLE5 = {"Local": (114.74, 0.2207, 0.9164), "Capacity-matched Local": (112.65, 0.2306, 0.9324),
                "Zero history input": (112.83, 0.2357, 0.9451), "Matched shuffled history": (113.10, 0.2120, 0.8903),
                "PileBelief": (112.17, 0.2056, 0.8720)}
CONDITIONS = tuple(PAPER_TABLE5)
REAL_TRAIN = {
    # the paper gives no real-data budget: the MPM protocol's (App. C.2) with the J_real scales as
    # loss scales; F, q and R are unmeasured in scan data and carry no loss
    "models": ("local", "pilebelief"), "local_epochs": 80, "residual_epochs": 80, "rollout_epochs": 0,
    "local_lr": 2e-4, "residual_lr": 2e-4, "batch_size": 16, "weight_decay": 1e-5, "grad_clip": 5.0,
    "outcome_norm": "fixed", "outcome_scales": (J_REAL_VOLUME_SCALE_M3, 100.0, 0.5, 0.5),
    "height_loss_scale_m": J_REAL_HEIGHT_SCALE_M, "smooth_l1_beta": 1e-3, "matched_weight": 0.0,
}
EPOCH_CHOICES = (0.25, 0.5, 1.0)
"""Fractions of the epoch budget tried per model; the dev segments pick one (App. D: model
selection on development data only)."""
HELDOUT = ("heldout", "test")


def split_records(store) -> dict[str, np.ndarray]:
    """{train, dev, heldout}: record numbers of each split (the store's named segment split)."""
    idx = store.index()
    if "split" not in idx:
        raise StoreError(f"{store.path}: no split field; table5 needs the segment split `pbdata import-scans` writes")
    split = idx["split"].astype(str).to_numpy()
    out = {"train": idx.index[split == "train"].to_numpy(), "dev": idx.index[split == "dev"].to_numpy(),
           "heldout": idx.index[np.isin(split, HELDOUT)].to_numpy()}
    valid = idx["valid"].to_numpy().astype(bool)
    for name, recs in out.items():
        if not valid[recs].any():
            raise StoreError(f"{store.path}: no valid record in split {name!r}; table5 needs train, dev and heldout "
                             "segments (import with more segments or set split_segments)")
    return out


def capacity_width(pilebelief_params: int) -> int:
    """Smallest Local width whose parameter count reaches ``pilebelief_params`` (bisection: the count grows with width)."""

    def size(w: int) -> int:
        return sum(p.numel() for p in build_model("local", config={"width": w}).parameters())

    lo, hi = 1, 512
    if size(hi) < pilebelief_params:
        raise ConfigError(f"no Local width up to 512 reaches {pilebelief_params} parameters")
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (mid + 1, hi) if size(mid) < pilebelief_params else (lo, mid)
    return lo


def train_selected(ctx: RunContext, data: dict, views: dict, seed: int, width: int | None = None):
    """(Local or widened Local, PileBelief or None, {label: chosen epoch fraction, dev J_real})."""

    base = ctx.train_config(seed).epoch_scale
    configs = {"local": {"width": width}} if width is not None else {}

    def cfg(frac):
        return TrainConfig(seed=seed, device=ctx.device, epoch_scale=base * frac, model_configs=configs, **REAL_TRAIN)

    def dev_j(model):
        return real.scores(real.target_errors(model, views["dev"], ctx.device))["J_real"]

    configure_torch(cfg(1.0))
    locals_ = {f: train_local(data, cfg(f))[0] for f in EPOCH_CHOICES}
    dev = {f: dev_j(m) for f, m in locals_.items()}
    f_local = min(EPOCH_CHOICES, key=lambda f: (dev[f], f))
    chosen = {"local_epoch_fraction": f_local, "local_dev_J_real": dev[f_local]}
    if width is not None:
        return locals_[f_local], None, chosen
    pbs = {f: train_history("pilebelief", locals_[f_local].prior, data, cfg(f))[0] for f in EPOCH_CHOICES}
    dev_pb = {f: dev_j(m) for f, m in pbs.items()}
    f_pb = min(EPOCH_CHOICES, key=lambda f: (dev_pb[f], f))
    chosen |= {"pilebelief_epoch_fraction": f_pb, "pilebelief_dev_J_real": dev_pb[f_pb]}
    return locals_[f_local], pbs[f_pb], chosen


def seed_errors(ctx: RunContext) -> dict[int, dict]:
    """{seed: {"errors": per-target held-out errors of every condition, "chosen": selections,
    "shuffle": how the shuffled histories were matched}}, trained once per seed and cached."""

    store = ctx.real_store()
    recs = split_records(store)
    views = {s: real.RealView(store, r) for s, r in recs.items()}
    everything = real.RealView(store, np.arange(store.n_records))
    shuffled, counts = real.shuffled_history(views["heldout"], everything)
    views["shuffled"] = real.RealView(store, recs["heldout"], history=shuffled)
    width = capacity_width(build_model("pilebelief").parameter_counts()["total"])
    out = {}
    for seed in ctx.seeds:
        key = [store.content_hash, {k: v.tolist() for k, v in recs.items()}, seed, ctx.scale,
               ctx.train_config(seed).epoch_scale, REAL_TRAIN, EPOCH_CHOICES, width]

        def compute(seed=seed):
            data = TensorData.from_view(views["train"], ctx.device)
            local, pb, chosen = train_selected(ctx, data, views, seed)
            wide, _, chosen_w = train_selected(ctx, data, views, seed, width)
            held = views["heldout"]
            parts = {"Local": real.target_errors(local, held, ctx.device),
                     "Capacity-matched Local": real.target_errors(wide, held, ctx.device),
                     "Zero history input": real.target_errors(pb, held, ctx.device, real.zero_evidence),
                     "Matched shuffled history": real.target_errors(pb, views["shuffled"], ctx.device),
                     "PileBelief": real.target_errors(pb, held, ctx.device)}
            errors = pd.concat([e.assign(condition=c) for c, e in parts.items()], ignore_index=True)
            return {"errors": errors.to_dict(orient="list"),
                    "chosen": chosen | {f"capacity_{k}": v for k, v in chosen_w.items()} | {"capacity_width": width}}

        r = ctx.cached("table5", key, compute)
        out[seed] = {"errors": pd.DataFrame(r["errors"]), "chosen": r["chosen"], "shuffle": counts}
    return out


def _segment_j(errors: pd.DataFrame) -> pd.Series:
    """Per-segment J_real (segment means of the height and volume errors)."""
    h, v = real.per_segment(errors, "height_m"), real.per_segment(errors, "volume_m3")
    return 0.5 * (h / J_REAL_HEIGHT_SCALE_M + v / J_REAL_VOLUME_SCALE_M3)


def table5(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Held-out segments: height mm, bucket m3 and J_real for the five conditions."""
    per_seed = seed_errors(ctx)
    rows = []
    for c in CONDITIONS:
        for j, m in enumerate(METRICS):
            vals = [real.scores(s["errors"][s["errors"]["condition"] == c])[m] for s in per_seed.values()]
            rows.append(lb.Row(c, m, vals, PAPER_TABLE5[c][j]))
    for c in CONDITIONS[:-1]:
        diffs = np.mean([(_segment_j(s["errors"][s["errors"]["condition"] == c])
                          - _segment_j(s["errors"][s["errors"]["condition"] == "PileBelief"])).to_numpy()
                         for s in per_seed.values()], 0)
        paper = PAPER_TABLE5[c][2] - PAPER_TABLE5["PileBelief"][2]
        rows.append(lb.Row(f"{c} - PileBelief", "J_real", list(diffs), paper, unit="segment",
                           note="`X - PileBelief` rows: per held-out segment J_real of X minus PileBelief's (mean "
                                "over seeds); their interval is over segments."))
    store = ctx.real_store()
    first = next(iter(per_seed.values()))
    meta = {"datasets": {"real": store.content_hash},
            "title": f"Scan-data prediction on held-out segments (paper Table 5); data: {ctx.real_description()}",
            "config": {"train": REAL_TRAIN, "epoch_choices": EPOCH_CHOICES, "scale": ctx.scale,
                       "epoch_scale": ctx.train_config(0).epoch_scale},
            "real_data": {"path": str(store.path), "description": ctx.real_description(),
                          "generator": store.meta.get("generator"), "targets": {
                              s: int(len(r)) for s, r in split_records(store).items()},
                          "segments": {s: int(store.index().loc[r, "episode_id"].nunique())
                                       for s, r in split_records(store).items()},
                          "shuffled_history_matching": first["shuffle"],
                          "selected": {str(k): v["chosen"] for k, v in per_seed.items()}}}
    return rows, meta


REAL_TABLES = {"table5": table5}
