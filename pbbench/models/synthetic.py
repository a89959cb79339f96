"""Small synthetic data for tests and throughput measurements (not a simulator).

``structured_episodes`` builds schema-valid episodes in matched groups: the members of a
group share every current crop and action, and differ only in a hidden per-episode
material factor ``m`` that scales both the cut (terrain change inside the sweep) and the
outcomes. A current-only model can at best predict the group mean; completed outcomes in
the history reveal ``m``. Use MiniSlope panels for anything beyond tests.

``random_batch`` gives a torch batch with TransitionView's keys and shapes for timing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from pbdata.schema import CROP_SHAPE, Episode, Record
from pbdata.store import Store

HIDDEN = {"material_factor": ("float64", ())}


def _scoop(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One current view and action shared by a matched group: pre height, valid, action, transform."""
    from pbbench.features import sweep_channels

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


def random_batch(batch_size: int, k: int = 3, seed: int = 0, device: str | torch.device = "cpu",
                 history: bool = True) -> dict[str, torch.Tensor]:
    """A random batch with TransitionView's keys and shapes (timing only, no signal)."""
    g = torch.Generator().manual_seed(seed)
    B, (A_, L_) = batch_size, CROP_SHAPE

    def actions(*lead):
        h = torch.rand(*lead, generator=g) * 6.283 - 3.1416
        xy = 8 + 14 * torch.rand(*lead, 2, generator=g)
        rest = torch.rand(*lead, 4, generator=g) * torch.tensor([2.0, 0.4, 1.5, 40.0]) + torch.tensor([1.5, 0.2, 0.5, 10.0])
        return torch.cat([torch.sin(h)[..., None], torch.cos(h)[..., None], rest, xy], -1), torch.cat([xy, h[..., None]], -1)

    action, tf = actions(B)
    h_action, h_tf = actions(B, k)
    mask = torch.ones(B, k, dtype=torch.bool) if history else torch.zeros(B, k, dtype=torch.bool)
    out = {
        "height_m": 1.5 + 0.1 * torch.randn(B, A_, L_, generator=g),
        "valid": torch.rand(B, A_, L_, generator=g) > 0.05,
        "action": action, "transform": tf,
        "hist_mask": mask,
        "hist_height_m": 1.5 + 0.1 * torch.randn(B, k, A_, L_, generator=g),
        "hist_valid": torch.rand(B, k, A_, L_, generator=g) > 0.05,
        "hist_deformation_m": -0.1 * torch.rand(B, k, A_, L_, generator=g),
        "hist_action": h_action, "hist_transform": h_tf,
        "hist_outcome": torch.rand(B, k, 4, generator=g) * torch.tensor([2.0, 100.0, 0.3, 0.3]),
        "hist_outcome_measured": torch.ones(B, k, 4, dtype=torch.bool),
        "target_delta_m": -0.1 * torch.rand(B, A_, L_, generator=g),
        "target_valid": torch.rand(B, A_, L_, generator=g) > 0.05,
        "target_outcome": torch.rand(B, 4, generator=g) * torch.tensor([2.0, 100.0, 0.3, 0.3]),
        "target_outcome_measured": torch.ones(B, 4, dtype=torch.bool),
        "matched_group": torch.arange(B) // 4,
    }  # fmt: skip
    return {key: v.to(device) for key, v in out.items()}
