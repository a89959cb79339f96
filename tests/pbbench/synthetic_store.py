"""A small synthetic store for training tests (not a simulator).

``structured_episodes`` builds schema-valid episodes in matched groups: the members of a
group share every current crop and action, and differ only in a hidden per-episode
material factor ``m`` that scales both the cut (terrain change inside the sweep) and the
outcomes. A current-only model can at best predict the group mean; completed outcomes in
the history reveal ``m``. Use MiniSlope panels for anything beyond tests.
``structured_store`` writes them to a store.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from pbbench.features import sweep_channels
from pbdata.schema import CROP_SHAPE, Episode, Record
from pbdata.store import Store

HIDDEN = {"material_factor": ("float64", ())}


def _scoop(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One current view and action shared by a matched group: pre height, valid, action, transform, sweep."""
    a_idx, l_idx = np.meshgrid(np.arange(CROP_SHAPE[0]), np.arange(CROP_SHAPE[1]), indexing="ij")
    slope = rng.uniform(-0.1, 0.3)
    pre = (1.5 + slope * a_idx * 5 / 32 + 0.05 * rng.standard_normal(CROP_SHAPE)).astype(np.float32)
    valid = rng.random(CROP_SHAPE) > 0.05
    heading = rng.uniform(-np.pi, np.pi)
    x, y = rng.uniform(8, 22, 2)
    travel, depth, speed, curl = rng.uniform(1.5, 3.5), rng.uniform(0.2, 0.6), rng.uniform(0.5, 2.0), rng.uniform(10, 50)
    action = np.array([np.sin(heading), np.cos(heading), travel, depth, speed, curl, x, y], np.float32)
    del l_idx
    sweep = sweep_channels(torch.from_numpy(action)[None])[0, 0].numpy()
    return pre, valid, action, np.array([x, y, heading]), sweep


def structured_episodes(rng: np.random.Generator, groups: int = 8, variants: int = 4, length: int = 5,
                        first_episode: int = 0) -> list[Episode]:
    """``groups * variants`` episodes of ``length`` scoops; scoop t of a group's variants is
    one matched group (identical crop and action, different hidden material factor)."""
    episodes = []
    for g in range(groups):
        scoops = [_scoop(rng) for _ in range(length)]
        for v in range(variants):
            eid = first_episode + g * variants + v
            m = rng.uniform(0.5, 1.5)
            records = []
            for t, (pre, valid, action, tf, sweep) in enumerate(scoops, start=1):
                travel, depth, speed = float(action[2]), float(action[3]), float(action[4])
                post = pre - (0.5 * depth * m * sweep).astype(np.float32)
                noise = 1 + 0.03 * rng.standard_normal(4)
                outcome = np.array([1.4 * travel * depth * m, 40 * m * depth * (1 + 0.3 * speed),
                                    0.1 * m * travel, 0.2 * m * depth], np.float64) * noise
                records.append(Record(
                    dict(episode_id=eid, scoop_index=t, source="synthetic", scenario="structured",
                         scene_seed=eid, material_group=1400, collection="w1",
                         matched_group=(g * length + t - 1) if variants > 1 else -1,
                         pre_height_m=np.where(valid, pre, np.nan).astype(np.float32),
                         post_height_m=np.where(valid, post, np.nan).astype(np.float32),
                         pre_valid=valid, post_valid=valid, action_to_world=tf, action=action,
                         outcome=outcome.astype(np.float32), outcome_measured=np.ones(4, bool),
                         valid=True, failure_reason=""),
                    hidden={"material_factor": np.float64(m)},
                ))  # fmt: skip
            episodes.append(Episode(records))
    return episodes


def structured_store(path: str | Path, seed: int = 0, **kw) -> Store:
    """Write ``structured_episodes(default_rng(seed), **kw)`` to a new store at ``path``; reopen it."""
    with Store.create(path, generator="synthetic/structured", config={"seed": seed, **kw},
                      hidden_fields=HIDDEN) as s:
        s.append(structured_episodes(np.random.default_rng(seed), **kw))
    return Store.open(path)
