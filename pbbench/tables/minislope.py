"""The MiniSlope recipes: table1-3, table6 and the rollout, decision and persistence studies, each
data -> models -> protocol -> leaderboard rows; the protocols live in ``pbbench.protocols``.
"""

from __future__ import annotations

import numpy as np

from pbbench import leaderboard as lb
from pbbench.context import RunContext
from pbbench.data import to_torch
from pbbench.models import is_plugin, plugin_identity
from pbbench.models.ablation import ARM_LABELS, ARMS
from pbbench.protocols import ablation, decision, onestep, persistence, rollout
from pbbench.protocols import interventions as iv
from pbdata.dataset import TransitionView

MODEL_LABELS = {"local": "Local", "convgru": "ConvGRU", "transformer": "History Transformer",
                "pilebelief": "PileBelief"}
PAPER_TABLE1 = {  # J1, J1:5, regret (paper Table 1)
    "local": (0.5404, 0.9408, 0.2757),
    "convgru": (0.4698, 0.8891, 0.1432),
    "transformer": (0.4575, 0.8710, 0.1346),
    "pilebelief": (0.4202, 0.8393, 0.0950),
}
MODELS = tuple(PAPER_TABLE1)
WITHIN_GROUP_KEY = "within-group-v1"
"""Tag in the table1/table2 cache keys: their payload gained ``onestep.WITHIN_GROUP_METRICS``."""


def table1(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Matched-history comparison: J1 on the tiles panel, J1:5 on the rollout panel, regret on
    the decision panel, models trained on the tiles training split (App. C.2); on the tiles
    targets also the within-group R^2 of V, F, dH and J_within (``onestep.within_group_scores``).

    The paper's four models, or ``ctx.models`` (`--models`: built-in names and plug-ins, trained with
    the same config and scored by the same protocols; a plug-in's identity joins its cache keys)."""
    keys = ("J1", "J1:5", "regret", "top1", "pairwise", *onestep.WITHIN_GROUP_METRICS)
    names = MODELS if ctx.models is None else tuple(ctx.models)
    plugins = {n: plugin_identity(n) for n in names if is_plugin(n)}
    # the local prior trains first in every selection (the history models correct it)
    selection = {} if ctx.models is None else {"models": ("local", *(n for n in names if n != "local"))}
    values = {m: {k: [] for k in keys} for m in names}
    val = ctx.transitions("tiles", "val", window="recent")
    dec = {s: ctx.transitions("decision", s, window="recent") for s in ("train", "calibration", "val")}
    for seed in ctx.seeds:
        models = ctx.trained("tiles", "train", seed, window="recent", **selection)
        for name in names:
            m = models[name]

            def compute(m=m, seed=seed):
                one = onestep.evaluate(m, val, ctx.device, within_group=True)
                roll = rollout.joint_rollout(m, ctx.store("rollout"), device=ctx.device)
                dsc = decision.regret(m, dec["train"], dec["calibration"], dec["val"], seed, ctx.device,
                                      epochs=ctx.decision_epochs)
                within = {k: one[k] for k in onestep.WITHIN_GROUP_METRICS}
                return {"J1": one["J"], "J1:5": roll["J_1:h"][-1], **dsc, **within}

            identity = [plugins[name]] if name in plugins else []  # none for built-ins: their keys stay
            r = ctx.cached("table1", [name, seed, ctx.store("tiles").content_hash, ctx.store("rollout").content_hash,
                                      ctx.store("decision").content_hash, ctx.scale, WITHIN_GROUP_KEY, *identity],
                           compute)
            for k in values[name]:
                values[name][k].append(r[k])
    rows = []
    for name in names:
        paper = PAPER_TABLE1.get(name, (None, None, None))  # a plug-in has no paper value
        label = MODEL_LABELS.get(name, name)
        rows += [lb.Row(label, "J1", values[name]["J1"], paper[0]),
                 lb.Row(label, "J1:5", values[name]["J1:5"], paper[1]),
                 lb.Row(label, "regret", values[name]["regret"], paper[2]),
                 lb.Row(label, "top1", values[name]["top1"]),
                 lb.Row(label, "pairwise", values[name]["pairwise"])]
        rows += [lb.Row(label, k, values[name][k], note=onestep.WITHIN_GROUP_NOTE) for k in onestep.WITHIN_GROUP_METRICS]
    datasets = {p: ctx.store(p).content_hash for p in ("tiles", "rollout", "decision")}
    meta = {"datasets": datasets, "title": "Matched-history model comparison (paper Table 1)"}
    if ctx.models is not None:  # the config that trained these models, and the plug-ins' packages
        cfg = ctx.train_config(0, **selection)
        meta |= {"config": {"train": cfg.to_dict(), "scale": ctx.scale}, "plugins": plugins,
                 "title": f"Matched-history model comparison (paper Table 1), models {', '.join(names)}"}
    return rows, meta


PAPER_TABLE2 = {  # H mm, V m3, F kN, q m3, R m3, J (paper Table 2)
    "Local / empty": (46.54, 1.0875, 55.33, 0.0735, 0.2858, 0.5404),
    "Response": (49.44, 0.9297, 33.55, 0.0804, 0.2332, 0.5068),
    "Sparse spatial": (45.92, 0.9327, 28.41, 0.0689, 0.2096, 0.4699),
    "Response + dense": (42.02, 0.8901, 23.61, 0.0390, 0.1770, 0.4203),
    "PileBelief": (42.11, 0.8887, 23.31, 0.0392, 0.1762, 0.4202),
    "Shifted spatial": (48.81, 0.9203, 32.81, 0.0673, 0.2263, 0.4962),
    "Misaligned action": (48.14, 0.8897, 24.16, 0.0395, 0.1771, 0.4594),
    "Wrong response": (42.33, 1.3478, 55.66, 0.0630, 0.3109, 0.5400),
}
TABLE2_METRICS = ("height_mm", "V_m3", "F_kn", "q_m3", "R_m3", "J")


def table2(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Fixed-network memory interventions on PileBelief trained on the tiles panel, each arm with
    the within-group R^2 of V, F, dH and J_within beside its MAEs and J; also the mean number of
    historical tiles the sparse and dense reads touch."""

    arms = {
        "Local / empty": ("sparse", iv.empty), "Response": ("sparse", iv.response_only),
        "Sparse spatial": ("sparse", iv.spatial_only), "Response + dense": ("dense", None),
        "PileBelief": ("sparse", None), "Shifted spatial": ("sparse", iv.shifted_spatial),
        "Misaligned action": ("sparse", iv.misaligned_action), "Wrong response": ("sparse", iv.wrong_response),
    }
    val = ctx.transitions("tiles", "val", window="recent")
    reported = (*TABLE2_METRICS, *onestep.WITHIN_GROUP_METRICS)
    values = {a: {m: [] for m in reported} for a in arms}
    tiles = {"sparse": [], "dense": []}
    for seed in ctx.seeds:
        model = ctx.trained("tiles", "train", seed, window="recent")["pilebelief"]

        def compute(model=model):
            out = {}
            for arm, (mode, fn) in arms.items():
                model.read_mode = mode
                out[arm] = onestep.evaluate(model, val, ctx.device, intervene=fn, within_group=True)
            model.read_mode = "sparse"
            out["tiles"] = onestep.tiles_touched(model, val, ctx.device)
            return out

        r = ctx.cached("table2", [seed, ctx.store("tiles").content_hash, ctx.scale, WITHIN_GROUP_KEY], compute)
        for arm in arms:
            for m in reported:
                values[arm][m].append(r[arm][m])
        for k in tiles:
            tiles[k].append(r["tiles"][k])
    rows = []
    for arm in arms:
        rows += [lb.Row(arm, m, values[arm][m], PAPER_TABLE2[arm][j]) for j, m in enumerate(TABLE2_METRICS)]
        rows += [lb.Row(arm, m, values[arm][m], note=onestep.WITHIN_GROUP_NOTE) for m in onestep.WITHIN_GROUP_METRICS]
    rows += [lb.Row("PileBelief", "tiles_read_sparse", tiles["sparse"], 12.0),
             lb.Row("Response + dense", "tiles_read_dense", tiles["dense"], 36.2)]
    return rows, {"datasets": {"tiles": ctx.store("tiles").content_hash},
                  "title": "Fixed-network memory interventions (paper Table 2)"}


PAPER_TABLE3 = {"Zero memory": (26.84, 26.92), "PileBelief (correct memory)": (21.46, 21.44)}  # mm, gaps 1 / 20
REVISIT_K = 21  # the first scoop plus up to 20 intervening ones


def table3(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Revisit height MAE at gaps 1 and 20: the recursive PileBelief (one raw event plus a masked
    spatial ConvGRU state) trained on revisit episodes with gaps 1..20; zero vs correct memory on
    the same validation targets with fixed weights (paper Table 3, App. C.4)."""

    store = ctx.store("revisit")
    idx = store.index()
    val = {g: TransitionView(store, idx.index[(idx["split"] == "val") & (idx["matched_group"] >= 0)
                                              & (idx["scenario"] == f"revisit:gap{g}")].to_numpy(),
                             window="all", k=REVISIT_K) for g in (1, 20)}
    values = {a: {g: [] for g in (1, 20)} for a in PAPER_TABLE3}
    for seed in ctx.seeds:
        model = ctx.trained("revisit", "train", seed, window="all", k=REVISIT_K, models=("local", "pilebelief"),
                            model_configs={"pilebelief": {"recursive": True, "raw_events": 1}})["pilebelief"]

        def compute(model=model):
            return {f"{arm}|{g}": onestep.evaluate(model, val[g], ctx.device, intervene=fn)["height_mm"]
                    for arm, fn in (("Zero memory", iv.empty), ("PileBelief (correct memory)", None)) for g in (1, 20)}

        r = ctx.cached("table3", [seed, store.content_hash, ctx.scale], compute)
        for arm in PAPER_TABLE3:
            for g in (1, 20):
                values[arm][g].append(r[f"{arm}|{g}"])
    rows = [lb.Row(arm, f"height_mm_gap{g}", values[arm][g], PAPER_TABLE3[arm][j])
            for arm in PAPER_TABLE3 for j, g in enumerate((1, 20))]
    return rows, {"datasets": {"revisit": store.content_hash},
                  "title": "Revisit height MAE (mm), zero vs correct memory (paper Table 3)"}


PAPER_TABLE6 = {  # J, H mm, V m3, F kN (paper Table 6)
    "height": (0.7074, 70.08, 1.1049, 55.41),
    "gradient": (0.7064, 69.93, 1.1046, 55.41),
    "envelope": (0.5386, 43.46, 1.0985, 55.41),
    "sweep_volume": (0.5356, 43.06, 1.0966, 55.41),
    "mass_flow": (0.5287, 41.78, 1.0994, 55.41),
    "history": (0.1491, 10.50, 0.2160, 15.34),
}
TABLE6_METRICS = ("J", "height_mm", "V_m3", "F_kn")


def table6(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Cumulative information ablation on the ablation panel: six arms of one super-network,
    disabled inputs zeroed, same initialisation, batch order and 35-epoch budget (App. priors)."""

    store = ctx.store("ablation")
    train, val = ctx.transitions("ablation", "train", window="recent"), ctx.transitions("ablation", "val", window="recent")
    values = {a: {m: [] for m in TABLE6_METRICS} for a in ARMS}
    for seed in ctx.seeds:
        cfg = ctx.train_config(seed)
        r = ctx.cached("table6", [seed, store.content_hash, ctx.scale, cfg.key_dict()],
                       lambda cfg=cfg: ablation.information_ablation(train, val, cfg))
        for a in ARMS:
            for m in TABLE6_METRICS:
                values[a][m].append(r[a][m])
    rows = [lb.Row(ARM_LABELS[a], m, values[a][m], PAPER_TABLE6[a][j]) for a in ARMS for j, m in enumerate(TABLE6_METRICS)]
    return rows, {"datasets": {"ablation": store.content_hash},
                  "title": "Cumulative deployment-information ablation (paper Table 6)"}


PAPER_ROLLOUT = {  # J_1:h by horizon h (paper Fig. 4a, App. C.5); None where the paper gives none
    "Local": {1: 0.1738, 3: 0.3675, 5: 0.9408},
    "ConvGRU": {5: 0.8891},
    "History Transformer": {5: 0.8710},
    "PileBelief": {1: 0.1738, 3: 0.3207, 5: 0.8393},
    "PileBelief, shifted spatial": {3: 0.3471, 5: 0.9173},
    "PileBelief, wrong response": {3: 0.3765, 5: 0.9305},
}
PAPER_HEIGHT_ONLY = {"Local": 93.56, "PileBelief": 89.52}  # five-step height MAE [mm], height-only control
ROLLOUT_STEPS = 5


def fig_rollout(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Observation-free rollout J_1:h, h = 1..5, on the rollout panel for the four table1 models,
    PileBelief under shifted spatial evidence and wrong response history (each imagined event
    edited before it is written), and the height-only feedback control (imagined outcomes not
    written; five-step height MAE, Local vs PileBelief)."""

    store = ctx.store("rollout")
    arms = {label: (name, corrupt) for label, name, corrupt in (
        ("Local", "local", None), ("ConvGRU", "convgru", None), ("History Transformer", "transformer", None),
        ("PileBelief", "pilebelief", None), ("PileBelief, shifted spatial", "pilebelief", iv.shifted_event),
        ("PileBelief, wrong response", "pilebelief", iv.wrong_response_event))}
    values: dict[str, dict[str, list]] = {}
    for seed in ctx.seeds:
        models = ctx.trained("tiles", "train", seed, window="recent")

        def compute(models=models):
            out = {label: rollout.joint_rollout(models[name], store, ROLLOUT_STEPS, ctx.device, corrupt)
                   for label, (name, corrupt) in arms.items()}
            for name in ("local", "pilebelief"):
                out[f"height-only|{name}"] = rollout.joint_rollout(models[name], store, ROLLOUT_STEPS, ctx.device,
                                                                   iv.height_only_event)
            return out

        r = ctx.cached("fig-rollout", [seed, ctx.store("tiles").content_hash, store.content_hash, ctx.scale], compute)
        for label in arms:
            for h in range(1, ROLLOUT_STEPS + 1):
                values.setdefault(label, {}).setdefault(f"J_1:{h}", []).append(r[label]["J_1:h"][h - 1])
        for name, label in (("local", "Local"), ("pilebelief", "PileBelief")):
            values.setdefault(f"{label} (height-only feedback)", {}).setdefault("height_mm_step5", []).append(
                r[f"height-only|{name}"]["height_mm_step"][-1])
    rows = [lb.Row(label, f"J_1:{h}", values[label][f"J_1:{h}"], PAPER_ROLLOUT[label].get(h))
            for label in arms for h in range(1, ROLLOUT_STEPS + 1)]
    rows += [lb.Row(f"{label} (height-only feedback)", "height_mm_step5",
                    values[f"{label} (height-only feedback)"]["height_mm_step5"], PAPER_HEIGHT_ONLY[label])
             for label in ("Local", "PileBelief")]
    return rows, {"datasets": {"tiles": ctx.store("tiles").content_hash, "rollout": store.content_hash},
                  "title": "Observation-free rollout J_1:h and controls (paper Fig. 4a, App. C.5)",
                  "figure": ("fig4a_rollout", "rollout_curves")}


PAPER_DECISION = {"Local": 0.2757, "ConvGRU": 0.1432, "History Transformer": 0.1346, "PileBelief": 0.0950}


def fig_decision(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Offline decision regret, Top-1 and pairwise accuracy of one head per table1 model, and the
    PileBelief head under shifted spatial evidence and wrong response history on the
    validation states (head and world model fixed; paper Fig. 4b-d)."""

    dec = {s: ctx.transitions("decision", s, window="recent") for s in ("train", "calibration", "val")}
    values: dict[str, dict[str, list]] = {}
    for seed in ctx.seeds:
        models = ctx.trained("tiles", "train", seed, window="recent")

        def compute(models=models, seed=seed):
            out = {}
            for label, name in (("Local", "local"), ("ConvGRU", "convgru"), ("History Transformer", "transformer"),
                                ("PileBelief", "pilebelief")):
                variants = {"": None}
                if name == "pilebelief":
                    variants |= {", shifted spatial": iv.shifted_spatial, ", wrong response": iv.wrong_response}
                r = decision.regret_variants(models[name], dec["train"], dec["calibration"], dec["val"], seed,
                                             ctx.device, ctx.decision_epochs, variants)
                out |= {label + v: r[v] for v in variants}
            return out

        r = ctx.cached("fig-decision", [seed, ctx.store("tiles").content_hash, ctx.store("decision").content_hash,
                                        ctx.scale], compute)
        for label, m in r.items():
            for k, v in m.items():
                values.setdefault(label, {}).setdefault(k, []).append(v)
    rows = [lb.Row(label, k, values[label][k], PAPER_DECISION.get(label) if k == "regret" else None)
            for label in values for k in ("regret", "top1", "pairwise")]
    return rows, {"datasets": {"tiles": ctx.store("tiles").content_hash, "decision": ctx.store("decision").content_hash},
                  "title": "Offline decision: regret, Top-1, pairwise, with evidence interventions (paper Fig. 4b-d)",
                  "figure": ("fig4b_decision", "decision_bars")}


PAPER_PERSISTENCE = {"Current-only (Local)": 27.46, "Global recurrent": 26.78, "Spatial ConvGRU": 26.00}
SEQUENTIAL_K = 9  # every earlier scoop of a 10-scoop sequential episode
PERSISTENCE_BUDGET = {"residual_epochs": 12, "rollout_epochs": 4}
"""Stage-two/three epochs of the persistence controls, the same for both recurrent arms: a quarter
of table1's 50 + 18, because a recurrent write over nine events trains at 100-370 samples/s on
one CPU core (2,560 sequential targets); the local prior keeps its 35 epochs."""


def fig_persistence(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Persistence (paper Fig. 3, App. C.4): (a) current-only, global recurrent and spatial ConvGRU
    memory in one super-network (recursive PileBelief, one raw event), trained on sequential
    episodes, height MAE on held-out sequential targets; (b) the revisit study (table3);
    (c) recursive vs replay on real revisit histories (96 transitions, 12 vs 66 updates) and the
    latest-event-only cache at the ten-interaction endpoint."""

    seq, rev = ctx.store("sequential"), ctx.store("revisit")
    idx = seq.index()
    val_all = idx.index[idx["split"] == "val"].to_numpy()
    endpoint = idx.index[(idx["split"] == "val") & (idx["scoop_index"] == idx["scoop_index"].max())].to_numpy()
    views = {"val": TransitionView(seq, val_all, window="all", k=SEQUENTIAL_K),
             "end_full": TransitionView(seq, endpoint, window="all", k=SEQUENTIAL_K),
             "end_latest": TransitionView(seq, endpoint, window="recent", k=1)}
    ridx = rev.index()
    long = ridx.index[(ridx["split"] == "val") & (ridx["matched_group"] >= 0)
                      & (ridx["scenario"] == "revisit:gap20")].to_numpy()[:8]
    replay_view = TransitionView(rev, long, window="all", k=12)
    values: dict[str, dict[str, list]] = {}
    for seed in ctx.seeds:
        trained = {mem: ctx.trained("sequential", "train", seed, window="all", k=SEQUENTIAL_K,
                                    models=("local", "pilebelief"),
                                    model_configs={"pilebelief": {"recursive": True, "raw_events": 1, "memory": mem}},
                                    **PERSISTENCE_BUDGET)
                   for mem in ("global", "spatial")}

        def compute(trained=trained):
            spatial = trained["spatial"]["pilebelief"]
            out = {"Current-only (Local)": onestep.evaluate(trained["spatial"]["local"], views["val"], ctx.device),
                   "Global recurrent": onestep.evaluate(trained["global"]["pilebelief"], views["val"], ctx.device),
                   "Spatial ConvGRU": onestep.evaluate(spatial, views["val"], ctx.device),
                   "endpoint_full": onestep.evaluate(spatial, views["end_full"], ctx.device),
                   "endpoint_latest": onestep.evaluate(spatial, views["end_latest"], ctx.device)}
            out["replay"] = persistence.replay_equivalence(spatial, to_torch(replay_view.batch(
                np.arange(len(replay_view))), ctx.device))
            return out

        r = ctx.cached("fig-persistence", [seed, seq.content_hash, rev.content_hash, ctx.scale], compute)
        for label in PAPER_PERSISTENCE:
            values.setdefault(label, {}).setdefault("height_mm", []).append(r[label]["height_mm"])
        ends = values.setdefault("Ten-interaction endpoint", {})
        ends.setdefault("height_mm_full_state", []).append(r["endpoint_full"]["height_mm"])
        ends.setdefault("height_mm_latest_event_only", []).append(r["endpoint_latest"]["height_mm"])
        ends.setdefault("latest_only_increase_mm", []).append(r["endpoint_latest"]["height_mm"]
                                                            - r["endpoint_full"]["height_mm"])
        rep = values.setdefault("Recursive vs replay", {})
        for k in ("transitions", "max_abs_diff_delta_m", "max_abs_diff_outcome", "recursive_updates",
                  "replay_updates"):
            rep.setdefault(k, []).append(r["replay"][k])
    rows = [lb.Row(label, "height_mm", values[label]["height_mm"], PAPER_PERSISTENCE[label]) for label in PAPER_PERSISTENCE]
    paper_end = {"latest_only_increase_mm": 8.12}
    rows += [lb.Row("Ten-interaction endpoint", k, v, paper_end.get(k)) for k, v in values["Ten-interaction endpoint"].items()]
    paper_rep = {"transitions": 96.0, "recursive_updates": 12.0, "replay_updates": 66.0}
    rows += [lb.Row("Recursive vs replay", k, v, paper_rep.get(k)) for k, v in values["Recursive vs replay"].items()]
    revisit_rows, _ = table3(ctx)  # (b): the revisit study, from its own cache
    rows += [lb.Row(f"Revisit: {r.group}", r.metric, r.values, r.paper) for r in revisit_rows]
    return rows, {"datasets": {"sequential": seq.content_hash, "revisit": rev.content_hash},
                  "title": "Persistence: memory structure, revisit, recursive state (paper Fig. 3, App. C.4)",
                  "figure": ("fig3_persistence", "persistence")}
