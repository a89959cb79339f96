"""The closed-loop study: each table1 model's decision head digs held-out MiniSlope piles, one of
7 candidates per scoop, against an oracle that simulates every candidate and a random feasible
policy (``pbbench.protocols.closed_loop``; docs/closed-loop.md).
"""

from __future__ import annotations

from pbbench import leaderboard as lb
from pbbench.context import RunContext
from pbbench.protocols import closed_loop as cl
from pbbench.protocols.decision import fit_head
from pbbench.tables.minislope import MODEL_LABELS, MODELS
from pbdata.generators.minislope.config import MiniSlopeConfig
from pbdata.scale import Scale

EPISODES_STEPS = {Scale.SMOKE: (2, 20), Scale.PAPER: (16, 24), Scale.LARGE: (64, 24)}
"""(held-out episodes, scoops per episode) by scale; every seed digs the same piles."""
ORACLE, RANDOM = "Oracle (simulates all 7)", "Random feasible"
METRICS = {
    "utility_cum": "cumulative realised utility per episode (App. E utility of each executed scoop's measured outcome)",
    "utility_gap_to_oracle": "oracle's cumulative utility minus this policy's, per episode, paired by seed",
    "payload_m3_per_m": "bucket volume per metre of travel over all scoops [m3/m]",
    "force_limit_violations": "scoops per episode whose true peak force exceeded the 70-kN breakout limit",
    "failures": f"scoops per episode whose localized failure moved more than {cl.FAILURE_MIN_M3} m3",
    "step_regret": "best simulated candidate's utility minus the chosen one's, per step, on the policy's own states",
    "step_top1": "share of steps that chose a best simulated candidate",
    "decisions_per_s": "decisions per second, the policy plus the simulator's dig (wall clock, this machine)",
}
RESULT_KEY = "closed-loop-v2"
"""Tag in the result cache key: bump when the protocol's numbers change."""


def closed_loop(ctx: RunContext) -> tuple[list[lb.Row], dict]:
    """Closed loop on held-out MiniSlope piles: the four table1 models (trained on tiles, as
    table1/fig-decision; their checkpoints are reused) with the decision head that fig-decision
    trains and calibrates on the decision panel, the oracle and random feasible."""
    episodes, steps = EPISODES_STEPS[Scale.parse(ctx.scale)]
    decision = ctx.store("decision")
    cfg = MiniSlopeConfig.from_dict(decision.config["minislope"])  # the panels' physics (one per run)
    dec = {s: ctx.transitions("decision", s, window="recent") for s in ("train", "calibration")}
    values: dict[str, dict[str, list]] = {}
    for seed in ctx.seeds:
        models = ctx.trained("tiles", "train", seed, window="recent")

        def compute(models=models, seed=seed):
            policies = {ORACLE: cl.oracle}
            for name in MODELS:
                head = fit_head(models[name], dec["train"], dec["calibration"], seed, ctx.device,
                                   ctx.decision_epochs)
                policies[MODEL_LABELS[name]] = cl.ModelPolicy(models[name], head, ctx.device)
            policies[RANDOM] = cl.RandomPolicy(seed)
            return cl.evaluate(policies, cfg, ctx.data_seed, range(episodes), steps)

        r = ctx.cached("closed-loop", [seed, ctx.store("tiles").content_hash, decision.content_hash, ctx.scale,
                                       episodes, steps, RESULT_KEY], compute)
        for label, m in r.items():
            m = dict(m, utility_gap_to_oracle=r[ORACLE]["utility_cum"] - m["utility_cum"])
            for k in METRICS:
                values.setdefault(label, {}).setdefault(k, []).append(m[k])
    rows = [lb.Row(label, k, values[label][k], note=f"{k}: {note}") for label in values for k, note in METRICS.items()
            if not (label == ORACLE and k == "utility_gap_to_oracle")]
    return rows, {"datasets": {"tiles": ctx.store("tiles").content_hash, "decision": decision.content_hash},
                  "title": f"Closed-loop excavation on held-out MiniSlope piles ({episodes} episodes x {steps} scoops)"}
