"""Closed-loop excavation in MiniSlope: a policy picks one of 7 candidates at every scoop.

An episode is a fresh MiniSlope world (``held_out_world``: generator streams whose second word is
``STREAM_CODE``, which no panel uses, so no panel holds these piles) dug ``steps`` times. At every
step the decision panel's own generator proposes the candidates: a nominal action near the last
entry (``physics.sample_action``, as the sequential panel walks) and its 7 fixed offsets
(``panels.candidate_actions``, clipped feasible); all 7 share the entry and heading, so they share
one pre-action crop. The policy picks one and only that one is dug into the world
(``execute``); a candidate scored or simulated but not executed leaves the world as it was
(candidates are simulated on ``World.copy()``).

Policies (``Policy``: ``(step) -> candidate index``):

- a world model with its decision head (``ModelPolicy``): the candidates are scored from the
  model's belief of the episode so far, the executed scoops' measured surfaces and outcomes as
  history events (``step_batch``: the same ``TransitionView`` keys the decision protocol reads,
  the latest ``k`` events, oldest first), read through ``features_from_batch`` and the head;
- the oracle (``oracle``): simulates every candidate from a copy of the world with the noise
  stream that executing it would draw, and picks the best measured utility, so its realised
  utility is the maximum over the simulated candidates;
- random (``RandomPolicy``): uniform over the 7 feasible candidates.

Per episode (``run_episode``): cumulative realised utility (``pbdata.utility``, from the
executed scoop's measured outcome, the decision panel's labels), bucket volume per metre of
travel, force-limit violations (true peak force above the bucket's breakout limit: the lip had
to lift), failures triggered (localized failure moving more than ``FAILURE_MIN_M3``), per-step
regret and top-1 against all 7 simulated candidates on the states the policy itself reached
(the offline decision metrics, on-policy), and decisions/s (the policy plus the dig, wall clock;
the regret's simulations are not counted).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.models.decision_head import DecisionHead, features_from_batch
from pbdata.generators.minislope import physics, sensing, world
from pbdata.generators.minislope.config import MiniSlopeConfig
from pbdata.generators.minislope.panels import candidate_actions
from pbdata.utility import utility

STREAM_CODE = 101
"""Second word of every closed-loop random stream; the panels use their PANEL_CODE, 1..7."""
FAILURE_MIN_M3 = 0.01
"""A scoop counts as triggering a failure when localized failure moved more than this [m3]."""
NEAR_RADIUS_M = 2.5
"""The next nominal entry lies this near the last executed one (the sequential panel's walk)."""
STAY_PROBABILITY = 0.8
"""Chance that the next nominal stays near the last entry; else anywhere on the pile (sequential panel)."""
HISTORY_K = 3
"""History events a model reads: the latest three executed scoops (table1's ``window="recent"``)."""


@dataclasses.dataclass
class Step:
    """One decision state: the world before the scoop, its candidates and their shared crop."""

    world: world.World
    """The measured world (mutated only by ``execute``)."""
    candidates: list
    """The 7 ``physics.Action`` candidates."""
    window: sensing.ScanWindow
    """Scan window of this step's crops."""
    pre_height_m: np.ndarray
    """(A, L) float32 pre-action crop, NaN where invalid."""
    pre_valid: np.ndarray
    """(A, L) bool."""
    noise_seeds: list[list[int]]
    """Seed of the measurement-noise stream executing candidate j draws (7 lists)."""
    events: tuple[dict, ...]
    """The episode's executed scoops before this step (``execute``'s event dicts, oldest first)."""
    cfg: MiniSlopeConfig


Policy = Callable[[Step], int]


def held_out_world(cfg: MiniSlopeConfig, data_seed: int, episode: int) -> world.World:
    """A fresh MiniSlope world from a stream no panel draws from (module docstring)."""
    return world.make_world(cfg, np.random.default_rng([data_seed, STREAM_CODE, episode]))


def propose(w: world.World, cfg: MiniSlopeConfig, data_seed: int, episode: int, t: int,
            near_xy_m: tuple[float, float] | None, events: Sequence[dict]) -> Step:
    """The decision state of step ``t``: nominal action, its 7 candidates and their crop."""
    rng = np.random.default_rng([data_seed, STREAM_CODE, episode, t, 1])
    near = near_xy_m if near_xy_m is not None and rng.random() < STAY_PROBABILITY else None
    nominal = physics.sample_action(w, cfg, rng, near_xy_m=near, near_radius_m=NEAR_RADIUS_M)
    window = sensing.scan_window_ahead(nominal.entry_x_m, nominal.entry_y_m, nominal.heading_rad, cfg.sensing)
    window = window.shifted(rng.normal(0.0, 1.0), rng.normal(0.0, 1.0))  # the panels' 1-m jitter
    pre_h, pre_v = _observe(w, nominal, window, cfg)
    seeds = [[data_seed, STREAM_CODE, episode, t, 2, j] for j in range(7)]
    return Step(w, candidate_actions(nominal, physics.Action), window, pre_h, pre_v, seeds, tuple(events), cfg)


def _observe(w: world.World, action, window, cfg: MiniSlopeConfig) -> tuple[np.ndarray, np.ndarray]:
    return sensing.crop_observation(w.height_m, window, action.entry_x_m, action.entry_y_m, action.heading_rad,
                                    cfg.sensing, cfg.world.cell_size_m)


def simulate(step: Step, j: int) -> physics.ScoopResult:
    """Candidate ``j`` dug into a copy of the world with the noise stream executing it would draw."""
    return physics.scoop(step.world.copy(), step.candidates[j], step.cfg, np.random.default_rng(step.noise_seeds[j]))


def execute(step: Step, j: int) -> tuple[physics.ScoopResult, dict]:
    """Dig candidate ``j`` into the measured world (in place); the result and its history event."""
    a = step.candidates[j]
    res = physics.scoop(step.world, a, step.cfg, np.random.default_rng(step.noise_seeds[j]))
    post_h, post_v = _observe(step.world, a, step.window, step.cfg)
    # the event exactly as TransitionView builds it from a stored record (NaN -> 0 with a mask)
    both = step.pre_valid & post_v
    pre = np.where(step.pre_valid, np.nan_to_num(step.pre_height_m), 0).astype(np.float32)
    delta = np.where(both, np.nan_to_num(post_h - step.pre_height_m), 0).astype(np.float32)
    event = {"height_m": pre, "valid": both, "deformation_m": delta,
             "action": a.to_vector().astype(np.float32),
             "transform": np.array([a.entry_x_m, a.entry_y_m, a.heading_rad]),
             "outcome": res.outcome.astype(np.float32), "outcome_measured": np.ones(4, bool)}
    return res, event


def step_batch(step: Step, k: int = HISTORY_K) -> dict[str, np.ndarray]:
    """One-row batch of ``TransitionView`` keys: the current crop, the latest ``k`` executed scoops
    as history (oldest first, padded), and the 7 candidates (1, 7, 8)."""
    a0 = step.candidates[0]
    hist = step.events[-k:]
    n = len(hist)
    A, L = step.pre_height_m.shape

    def stack(key, shape, dtype):
        out = np.zeros((1, k, *shape), dtype)
        for i, ev in enumerate(hist):
            out[0, i] = ev[key]
        return out

    return {
        "height_m": np.where(step.pre_valid, np.nan_to_num(step.pre_height_m), 0).astype(np.float32)[None],
        "valid": step.pre_valid[None],
        "action": a0.to_vector().astype(np.float32)[None],
        "transform": np.array([[a0.entry_x_m, a0.entry_y_m, a0.heading_rad]]),
        "hist_mask": (np.arange(k) < n)[None],
        "hist_height_m": stack("height_m", (A, L), np.float32),
        "hist_valid": stack("valid", (A, L), bool),
        "hist_deformation_m": stack("deformation_m", (A, L), np.float32),
        "hist_action": stack("action", (8,), np.float32),
        "hist_transform": stack("transform", (3,), np.float64),
        "hist_outcome": stack("outcome", (4,), np.float32),
        "hist_outcome_measured": stack("outcome_measured", (4,), bool),
        "candidate_action": np.stack([c.to_vector() for c in step.candidates]).astype(np.float32)[None],
    }


def candidate_utilities(step: Step) -> np.ndarray:
    """(7,) measured utility of every candidate, each simulated from a copy of the world."""
    outs = np.stack([simulate(step, j).outcome for j in range(len(step.candidates))])
    acts = np.stack([c.to_vector() for c in step.candidates])
    return utility(outs, acts)


def oracle(step: Step) -> int:
    """The candidate of best simulated utility (first of ties)."""
    return int(np.argmax(candidate_utilities(step)))


class RandomPolicy:
    """Uniform over the feasible candidates, from its own stream."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng([seed, STREAM_CODE, 3])

    def __call__(self, step: Step) -> int:
        return int(self.rng.integers(len(step.candidates)))


class ModelPolicy:
    """A world model and its trained, calibrated decision head: the best predicted score."""

    def __init__(self, model, head: DecisionHead, device: str = "cpu"):
        self.model, self.head, self.device = model.eval(), head.eval(), device

    @torch.no_grad()
    def scores(self, step: Step) -> np.ndarray:
        """(7,) predicted scores of the step's candidates."""
        b = to_torch(step_batch(step), self.device)
        feats = features_from_batch(self.model, b, b["candidate_action"].float(), wrong=False)
        return self.head(feats).score[0].cpu().numpy()

    def __call__(self, step: Step) -> int:
        return int(np.argmax(self.scores(step)))


def run_episode(policy: Policy, cfg: MiniSlopeConfig, data_seed: int, episode: int, steps: int,
                trace: list | None = None, score_steps: bool = True) -> dict[str, float]:
    """One episode of ``steps`` scoops under ``policy`` on held-out world ``episode``.

    Returns utility (sum of realised utility), payload_m3 and travel_m (sums), force_limit_violations
    and failures (counts), decisions and seconds (wall clock of the policy and the dig). With
    ``score_steps`` also regret (sum over steps of the best simulated candidate's utility minus the
    chosen one's, on the states this policy reached) and top1 (steps that chose a best candidate);
    those simulations run outside ``seconds``. ``trace`` (a list) receives one (Step, chosen index,
    ScoopResult) per step."""
    w = held_out_world(cfg, data_seed, episode)
    events: list[dict] = []
    near = None
    out = {"utility": 0.0, "payload_m3": 0.0, "travel_m": 0.0, "force_limit_violations": 0.0, "failures": 0.0,
           "regret": 0.0, "top1": 0.0}
    scoring_s = 0.0
    t0 = time.perf_counter()
    for t in range(steps):
        step = propose(w, cfg, data_seed, episode, t, near, events)
        j = policy(step)
        if score_steps:  # on copies: the world stays as it is; the executed j realises u[j] exactly
            t1 = time.perf_counter()
            u = candidate_utilities(step)
            out["regret"] += float(u.max() - u[j])
            out["top1"] += float(u[j] == u.max())
            scoring_s += time.perf_counter() - t1
        res, event = execute(step, j)
        a = step.candidates[j]
        events.append(event)
        near = (a.entry_x_m, a.entry_y_m)
        out["utility"] += float(utility(res.outcome, a.to_vector()))
        out["payload_m3"] += float(res.bucket_volume_m3)
        out["travel_m"] += a.travel_m
        out["force_limit_violations"] += float(res.peak_force_true_kn > cfg.bucket.breakout_force_kn)
        out["failures"] += float(res.failure_volume_m3 > FAILURE_MIN_M3)
        if trace is not None:
            trace.append((step, j, res))
    out["seconds"] = time.perf_counter() - t0 - scoring_s
    out["decisions"] = float(steps)
    return out


def evaluate(policies: dict[str, Policy], cfg: MiniSlopeConfig, data_seed: int, episodes: Sequence[int],
             steps: int) -> dict[str, dict[str, float]]:
    """{policy: metrics} over ``episodes``: mean per-episode utility, violations and failures,
    payload per metre over all scoops; per-step regret and top-1 on the policy's own states,
    decisions/s over all steps."""
    out = {}
    for name, policy in policies.items():
        eps = [run_episode(policy, cfg, data_seed, e, steps) for e in episodes]
        total = {k: sum(e[k] for e in eps) for k in eps[0]}
        n = len(eps)
        out[name] = {"utility_cum": total["utility"] / n,
                     "payload_m3_per_m": total["payload_m3"] / max(total["travel_m"], 1e-9),
                     "force_limit_violations": total["force_limit_violations"] / n,
                     "failures": total["failures"] / n,
                     "step_regret": total["regret"] / total["decisions"],
                     "step_top1": total["top1"] / total["decisions"],
                     "decisions_per_s": total["decisions"] / max(total["seconds"], 1e-9),
                     "episodes": float(n), "steps": float(steps)}
    return out
