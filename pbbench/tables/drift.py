"""`pbbench run drift`: J1 and regret of table1's models when the action-to-world transforms they
receive drift as a seeded random walk along the episode, and PileBelief with re-registration
(``pbbench.protocols.drift``; docs/drift.md). Nothing is trained here: the models are table1's
(tiles training split, same checkpoints) and each decision head is trained and calibrated on the
undrifted states exactly as in table1; only the validation inputs drift.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from pbbench import leaderboard as lb
from pbbench.context import RunContext
from pbbench.data import to_torch
from pbbench.protocols import decision, onestep
from pbbench.protocols import drift as dr
from pbbench.tables.minislope import MODEL_LABELS, MODELS

MODE = "both"
REREG = dr.Registration()
REREG_LABEL = "PileBelief + re-registration"
DRIFT_KEY = "drift-v1"
"""Tag in the cache key: bump when the walk, the levels or the re-registration change."""

INCREASE_NOTE = ("J1_increase / regret_increase: the row's value minus the same model's at zero drift, paired by "
                 "seed (for the re-registered variant: minus PileBelief's at zero drift). J1_recovered / "
                 "regret_recovered: PileBelief's value minus the re-registered variant's at the same drift, "
                 "paired by seed (positive: re-registration recovers that much).")
REG_NOTE = ("event_error_m / event_error_deg: RMS over the validation targets' history events of the error of each "
            "event's pose relative to the current transform (the misregistration the models read), as drifted and "
            "after re-registration (the same walks at every seed, so n = 1).")


def _rereg_intervention(view, drift: dr.Drift):
    """Drift then re-registration of ``view``'s targets, computed once for the view (model-independent):
    an intervention setting each target's transforms to the re-registered ones."""
    fn = dr.intervention(view, drift)
    cur, hist, row = [], [], {}
    for nb in view.batches(128):
        b = to_torch(nb, "cpu")
        r = dr.reregister(fn(dict(b)) if fn is not None else dict(b), REREG)
        for rec in nb["record"]:
            row[int(rec)] = len(row)
        cur.append(r["transform"].float().numpy())
        hist.append(r["hist_transform"].float().numpy())
    cur, hist = np.concatenate(cur), np.concatenate(hist)

    def apply(b: dict) -> dict:
        rows = [row[int(x)] for x in b["record"].tolist()]
        t, ht = b["transform"], b["hist_transform"]
        return b | {"transform": torch.as_tensor(cur[rows], dtype=t.dtype, device=t.device),
                    "hist_transform": torch.as_tensor(hist[rows], dtype=ht.dtype, device=ht.device)}

    return apply, cur, hist


def _event_error(view, cur: np.ndarray, hist: np.ndarray) -> tuple[float, float]:
    """RMS [m] and [deg] of the events' poses relative to the current one, against the truth."""
    b = view.batch(np.arange(len(view)))
    m = b["hist_mask"]
    rel = (hist - cur[:, None]) - (b["hist_transform"] - b["transform"][:, None])  # (T, K, 3)
    rel[..., 2] = (rel[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return (float(np.sqrt((rel[..., :2] ** 2).sum(-1)[m].mean())) if m.any() else 0.0,
            float(np.degrees(np.sqrt((rel[..., 2] ** 2)[m].mean()))) if m.any() else 0.0)


def drift(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """J1 (tiles validation targets) and regret (decision validation states) of Local, ConvGRU,
    History Transformer and PileBelief at each drift level of ``dr.LEVELS`` (mode "both"), and of
    PileBelief reading re-registered transforms; Local is the drift-free reference (it reads no
    transform)."""
    levels = dr.levels(dr.LEVELS, MODE)
    val = ctx.transitions("tiles", "val", window="recent")
    dec = {s: ctx.transitions("decision", s, window="recent") for s in ("train", "calibration", "val")}
    fns = {"tiles": {i: dr.intervention(val, d) for i, d in enumerate(levels)},
           "decision": {i: dr.intervention(dec["val"], d) for i, d in enumerate(levels)}}
    rereg: dict[str, dict] = {"tiles": {}, "decision": {}}
    reg_err = {}
    for i, d in enumerate(levels):
        for panel, view in (("tiles", val), ("decision", dec["val"])):
            fn, cur, hist = _rereg_intervention(view, d)
            rereg[panel][i] = fn
            if panel == "tiles":
                b = view.batch(np.arange(len(view)))
                dc, dh = dr.view_offsets(view, d)
                reg_err[i] = {"drifted": _event_error(view, b["transform"] + dc, b["hist_transform"] + dh),
                              "rereg": _event_error(view, cur, hist)}
    key = [DRIFT_KEY, MODE, dr.LEVELS, dataclasses.asdict(REREG)]
    arms = [(MODEL_LABELS[n], n, fns) for n in MODELS] + [(REREG_LABEL, "pilebelief", rereg)]
    values: dict[tuple[str, int], dict[str, list]] = {}
    for seed in ctx.seeds:
        models = ctx.trained("tiles", "train", seed, window="recent")
        for label, name, table in arms:
            m = models[name]

            def compute(m=m, seed=seed, table=table):
                out = {}
                for i in range(len(levels)):
                    out[f"J1|{i}"] = onestep.evaluate(m, val, ctx.device, intervene=table["tiles"][i])["J"]
                dsc = decision.regret_variants(m, dec["train"], dec["calibration"], dec["val"], seed, ctx.device,
                                               ctx.decision_epochs, {str(i): table["decision"][i]
                                                                     for i in range(len(levels))})
                return out | {f"regret|{i}": dsc[str(i)]["regret"] for i in range(len(levels))}

            r = ctx.cached("drift", [label, seed, ctx.store("tiles").content_hash, ctx.store("decision").content_hash,
                                     ctx.scale, *key], compute)
            for i in range(len(levels)):
                v = values.setdefault((label, i), {})
                for metric in ("J1", "regret"):
                    v.setdefault(metric, []).append(r[f"{metric}|{i}"])
    rows = []
    for label, _name, _ in arms:
        base = MODEL_LABELS["pilebelief"] if label == REREG_LABEL else label
        for i, d in enumerate(levels):
            group = f"{label}, drift {dr.level_label(d.translation_m, d.heading_deg)}"
            v = values[(label, i)]
            rows += [lb.Row(group, "J1", v["J1"]), lb.Row(group, "regret", v["regret"])]
            if i == 0 and label != REREG_LABEL:
                continue
            for metric in ("J1", "regret"):
                zero = values[(base, 0)][metric]
                rows.append(lb.Row(group, f"{metric}_increase", list(np.subtract(v[metric], zero)), note=INCREASE_NOTE))
            if label == REREG_LABEL:
                for metric in ("J1", "regret"):
                    rows.append(lb.Row(group, f"{metric}_recovered",
                                       list(np.subtract(values[(base, i)][metric], v[metric])), note=INCREASE_NOTE))
    for i, d in enumerate(levels):
        group = f"Registration, drift {dr.level_label(d.translation_m, d.heading_deg)}"
        for arm, (e_m, e_deg) in reg_err[i].items():
            suffix = "" if arm == "drifted" else "_rereg"
            rows += [lb.Row(group, f"event_error_m{suffix}", [e_m], note=REG_NOTE),
                     lb.Row(group, f"event_error_deg{suffix}", [e_deg], note=REG_NOTE)]
    datasets = {p: ctx.store(p).content_hash for p in ("tiles", "decision")}
    meta = {"datasets": datasets,
            "title": "Registration drift: J1 and regret against a random-walk error on the action-to-world transforms "
                     f"(mode {MODE}; levels RMS at the target), table1's models, PileBelief with re-registration",
            "config": {"train": ctx.train_config(0).to_dict(), "scale": ctx.scale,
                       "drift": {"levels_m_deg": dr.LEVELS, "mode": MODE, "walk": "docs/drift.md",
                                 "reregistration": dataclasses.asdict(REREG)}}}
    return rows, meta


DRIFT_TABLES = {"drift": drift}
DRIFT_DESCRIPTIONS = {"drift": "J1 and regret under random-walk registration drift, and PileBelief re-registered "
                               "(beyond the paper; tiles, decision)"}
