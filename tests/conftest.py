"""Shared test helpers: random but schema-valid episodes, and the small stores several test files build from them."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pbdata.generators.minislope import MiniSlopeConfig, World, make_world
from pbdata.schema import CROP_SHAPE, Episode, Record
from pbdata.store import Store


def make_record(rng: np.random.Generator, episode_id: int, t: int, *, source="test", scenario="unit",
                scene_seed=0, material_group=1400, valid=True, matched_group=-1) -> Record:
    pre = rng.normal(1.0, 0.3, CROP_SHAPE).astype(np.float32)
    pre_valid = rng.random(CROP_SHAPE) > 0.1
    post_valid = pre_valid & (rng.random(CROP_SHAPE) > 0.05)
    pre = np.where(pre_valid, pre, np.nan).astype(np.float32)
    post = np.where(post_valid, pre - rng.random(CROP_SHAPE).astype(np.float32) * 0.1, np.nan).astype(np.float32)
    heading = rng.uniform(-np.pi, np.pi)
    x, y = rng.uniform(5, 25, 2)
    action = np.array([np.sin(heading), np.cos(heading), 2.0, 0.4, 1.0, 30.0, x, y], np.float32)
    outcome = rng.random(4).astype(np.float32) if valid else np.full(4, np.nan, np.float32)
    return Record(
        dict(episode_id=episode_id, scoop_index=t, source=source, scenario=scenario, scene_seed=scene_seed,
             material_group=material_group, collection="w1", matched_group=matched_group,
             pre_height_m=pre, post_height_m=post, pre_valid=pre_valid, post_valid=post_valid,
             action_to_world=np.array([x, y, heading]), action=action, outcome=outcome,
             outcome_measured=np.ones(4, bool), valid=valid, failure_reason="" if valid else "incomplete_retreat"),
        hidden={"repose_deg": np.float64(rng.uniform(28, 40)), "support_m": rng.random(CROP_SHAPE)},
    )


HIDDEN = {"repose_deg": ("float64", ()), "support_m": ("float64", CROP_SHAPE)}


def make_episode(rng: np.random.Generator, episode_id: int, n: int, invalid: tuple[int, ...] = (), **kw) -> Episode:
    return Episode([make_record(rng, episode_id, t, valid=t not in invalid, **kw) for t in range(1, n + 1)])


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Small CPU kernels: one torch thread avoids oversubscription on a shared 2-core machine."""
    import torch  # the pbdata tests never load torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def scene_seed_store(folder) -> Store:
    """24 eight-scoop segments, two per scene seed, three material groups, two sources; scoop 6 of
    episode 3 invalid (the split and dataset tests' store)."""
    rng = np.random.default_rng(1)
    eps, eid = [], 0
    for seed in range(12):
        for _rep in range(2):  # two segments share each scene seed
            eps.append(make_episode(rng, eid, 8, invalid=(6,) if eid == 3 else (),
                                    scene_seed=seed, material_group=[1400, 1475, 1550][seed % 3],
                                    source=f"src{seed % 2}"))
            eid += 1
    with Store.create(folder / "s.zarr", generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append(eps)
    return Store.open(folder / "s.zarr")


@pytest.fixture(scope="module")
def worlds() -> list[World]:
    """Four MiniSlope worlds of the default config, one per geometry kind (seeds 0-3)."""
    return [make_world(MiniSlopeConfig(), np.random.default_rng(seed), geometry=kind)
            for seed, kind in enumerate(("heap", "ramp", "ridge", "face"))]


def action_row(travel=2.0, depth=0.6, speed=1.25, curl=30.0, heading=0.0):
    """One planned action as the models take it: (1, 8) [sin, cos of heading, travel m, depth m,
    speed m/s, curl deg, entry x m, entry y m]."""
    import torch

    return torch.tensor([[math.sin(heading), math.cos(heading), travel, depth, speed, curl, 10.0, 10.0]])


MPM_GROUPS = (1400, 1625, 1850)
"""Material groups of ``mpm_store``."""
SCAN_DATES = ("2024-06-03", "2024-06-03", "2024-06-04", "2024-06-04", "2024-06-04", "2024-06-05")
"""Acquisition dates (``collection``) of the six segments of ``dated_segments_store``."""


def mpm_episode(rng: np.random.Generator, episode_id: int, group: int, source: str, collection: str,
                n: int = 6) -> Episode:
    """A segment of ``n`` scoops of material ``group`` (scene seed = episode id), every outcome scaled by
    group / 1400: the response depends on the material, as in an MPM collection."""
    recs = []
    for t in range(1, n + 1):
        r = make_record(rng, episode_id, t, source=source, scene_seed=episode_id, material_group=group)
        r.values["outcome"] = r.values["outcome"] * np.float32(group / 1400)
        recs.append(Record({**r.values, "collection": collection}, r.hidden))
    return Episode(recs)


def mpm_store(path: Path, planned_units: int | None = None, units_done: int | None = None) -> Path:
    """The MPM tables' test store at ``path``: per group of ``MPM_GROUPS`` a 10 m segment (source
    "mpm-10m-a", collection "initial") and a 15 m one ("mpm-15m", "added"), six scoops each, 36
    records (generator "mpm/test"); ``planned_units`` / ``units_done`` make it a partial collection."""
    rng = np.random.default_rng(0)
    eps = [mpm_episode(rng, 2 * k + j, g, src, wave) for k, g in enumerate(MPM_GROUPS)
           for j, (src, wave) in enumerate((("mpm-10m-a", "initial"), ("mpm-15m", "added")))]
    with Store.create(path, generator="mpm/test", config={"scale": "test"}, hidden_fields=HIDDEN,
                      planned_units=planned_units) as s:
        s.append(eps, units_done=units_done)
    return path


@pytest.fixture(scope="module")
def mpm_path(tmp_path_factory) -> Path:
    """``mpm_store`` written once per test module."""
    return mpm_store(tmp_path_factory.mktemp("mpm") / "mpm.zarr")


def dated_segments_store(path: Path) -> Path:
    """Six segments of 4, 2, 5, 3, 4 and 2 scoops (scene seed = episode id) on the three acquisition
    dates of ``SCAN_DATES`` (generator "test"): table5's data before they are rendered as scans."""
    rng = np.random.default_rng(3)
    eps = []
    for e, (n, date) in enumerate(zip((4, 2, 5, 3, 4, 2), SCAN_DATES)):
        ep = make_episode(rng, e, n, scene_seed=e)
        for r in ep.records:
            r.values["collection"] = date
        eps.append(ep)
    with Store.create(path, generator="test", config={}, hidden_fields=HIDDEN) as s:
        s.append(eps)
    return path


# Key edits of one prediction set ({field: (N, ...) array}) for the bad-key tests of `pbbench score`.
def swap_first_two(s: dict) -> dict:
    order = np.arange(len(s["record"]))
    order[[0, 1]] = order[[1, 0]]
    return {k: v[order] for k, v in s.items()}


def drop_first(s: dict) -> dict:
    return {k: v[1:] for k, v in s.items()}


def repeat_last(s: dict) -> dict:
    return {k: np.concatenate([v, v[-1:]]) for k, v in s.items()}


def foreign_hash_at(row: int):
    """An edit giving row ``row`` another store's hash."""
    def edit(s: dict) -> dict:
        h = s["store_hash"].copy()
        h[row] = "f" * 64
        return s | {"store_hash": h}
    return edit
