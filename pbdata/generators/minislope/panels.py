"""MiniSlope panels (paper Sec. 5.1, App. B-E) as resumable generation plans.

Every panel is a list of work units; unit ``u`` draws only from
``np.random.default_rng([seed, PANEL_CODE, u])``, so ``--resume`` and a fresh run write the
same bytes. Episodes are continuous segments; the record a protocol scores is a *target*.

Panels (target counts at ``--scale paper``; smoke is tiny, large is 10x paper):

- ``sequential``: 256 training and 64 validation episodes of 10 scoops near one another on a
  fresh world (persistence controls, Fig. 3).
- ``ablation``: 1280 train / 320 val targets in matched groups of 4 (App. C.3).
- ``tiles``: 640 train / 320 val targets; the validation units come from 8 geometry-position
  clusters (pile kind x approach quadrant) that no training unit uses.
- ``rollout``: 64 episodes of successive nearby scoops on a fresh world: ``ROLLOUT_MEASURED``
  measured evidence scoops, then the 5 rollout steps (the store's config records
  ``rollout_measured``; the protocol writes the evidence into each belief first).
- ``decision``: 240 train / 80 calibration / 80 val states in matched groups of 4, each with
  7 feasible candidates from a fixed generator with fixed offsets, every candidate simulated
  from the same pre-action world (``candidate_action``, ``candidate_outcome``; App. E). The
  executed action is candidate 0 and its outcome is the record's outcome.
- ``revisit``: a first scoop digs a trench that is backfilled with its own spoil before the next
  scan (the surface looks nearly untouched; the ground below is loose fill and its pockets have
  run: a hidden change only memory knows of), then ``gap`` scoops elsewhere (>= 8 m away), then
  the same place is dug again 0.1 m deeper. Training gaps are drawn from 1..20; validation units
  are pairs sharing the world, the disturbance and the target action at gaps 1 and 20. Each
  target also stores ``delta_without_change_m`` (hidden): its terrain change had the disturbance
  left no hidden trace, which bounds what memory can buy.
- ``ambiguity``: the paper's Fig. 1: two worlds with identical current crop and action whose
  bucket volumes differ by >= 0.3 m3, whose deformations differ and whose best candidates differ.

Matched groups (SPEC §5): variants of one base geometry that differ in everything hidden
(material fields, support, loosened ground, pockets). Every world of one geometry starts from the
same heights (``make_world`` settles with the neutral material), so the base world's surface is
the group's reference. Three history actions are drawn once per group on the base world, 3.5-7.5 m
from the target's entry with sweeps that keep 2 m off every cell the target crop reads, and every
variant executes them on its own ground: the history probes the ground around the target, and the
outcomes differ only by what is hidden. Then each variant gets the reference heights on the cells
the target crop reads, with the seams settled, so the current crop, its validity and the action
are identical to the bit while the outcomes differ, and the current crop agrees with each
variant's own latest history surface to within millimetres (what history changed there, by
relaxation or a pocket run-out, is all that is reset). Only the target record carries the group id
(``matched_group``); history records carry -1. The named split of each record is in ``split``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pbdata.generate import Plan
from pbdata.generators.minislope import physics, sensing, world
from pbdata.generators.minislope.config import MiniSlopeConfig
from pbdata.scale import Scale
from pbdata.schema import CANDIDATE_COUNT, CROP_SHAPE, Episode, Record
from pbdata.utility import utility

PANELS = ("sequential", "ablation", "tiles", "rollout", "decision", "revisit", "ambiguity")
REFERENCE_DENSITIES_KG_M3 = (1400, 1475, 1550, 1625, 1700, 1775, 1850)
GROUP_SIZE = 4
HISTORY_SCOOPS = 3
SEQUENTIAL_SCOOPS = 10
ROLLOUT_SCOOPS = 5
REVISIT_GAPS = (1, 20)
AMBIGUITY_MIN_DV_M3 = 0.3

# targets per split at --scale paper (the paper's App. B counts); sequential counts episodes
PAPER_SIZES: dict[str, dict[str, int]] = {
    "sequential": {"train": 256, "val": 64},
    "ablation": {"train": 1280, "val": 320},
    "tiles": {"train": 640, "val": 320},
    "rollout": {"val": 64},
    "decision": {"train": 240, "calibration": 80, "val": 80},
    "revisit": {"train": 256, "val": 32},  # val counts gap pairs
    "ambiguity": {"val": 1},  # one pair
}
SMOKE_SIZES: dict[str, dict[str, int]] = {
    "sequential": {"train": 4, "val": 2},
    "ablation": {"train": 16, "val": 8},
    "tiles": {"train": 32, "val": 32},
    "rollout": {"val": 4},
    "decision": {"train": 8, "calibration": 4, "val": 4},
    "revisit": {"train": 6, "val": 2},
    "ambiguity": {"val": 1},
}
LARGE_FACTOR = 10  # --scale large: 10x the paper's targets (the ambiguity panel stays one pair)
SIZES: dict[Scale, dict[str, dict[str, int]]] = {
    Scale.SMOKE: SMOKE_SIZES,
    Scale.PAPER: PAPER_SIZES,
    Scale.LARGE: {panel: {k: v * (1 if panel == "ambiguity" else LARGE_FACTOR) for k, v in split.items()}
                  for panel, split in PAPER_SIZES.items()},
}
PANEL_CODE = {name: i + 1 for i, name in enumerate(PANELS)}

# decision candidates: fixed offsets (travel_m, depth_m, speed_mps, curl_deg) from the nominal action
CANDIDATE_OFFSETS = (
    (0.0, 0.0, 0.0, 0.0),
    (0.0, 0.2, 0.0, 0.0),
    (0.0, -0.15, 0.0, 0.0),
    (0.8, 0.0, 0.0, 0.0),
    (-0.6, 0.0, 0.0, 0.0),
    (0.0, 0.0, -0.5, 20.0),
    (0.0, 0.0, 0.8, -15.0),
)
TILE_KINDS = ("heap", "ramp", "ridge", "face")
TILE_CLUSTERS = tuple((k, q) for k in TILE_KINDS for q in range(4))  # (pile kind, approach quadrant)
VAL_CLUSTERS = tuple((k, q) for k, q in TILE_CLUSTERS if (TILE_KINDS.index(k) + q) % 2 == 1)  # 8, checkerboard
TRAIN_CLUSTERS = tuple(c for c in TILE_CLUSTERS if c not in VAL_CLUSTERS)

HIDDEN_SCALARS = ("repose_deg", "cohesion_kpa", "cutting_kpa", "density_kg_m3", "swell", "failure_height_m",
                  "pocket_runout_m3", "bucket_volume_true_m3", "peak_force_true_kn")
HIDDEN_CROPS = ("support_depth_m", "loosened", "cutting_kpa_map", "cohesion_kpa_map", "pocket_m")
# hidden blocks of the signal report: which hidden fields belong to which physical mechanism
HIDDEN_BLOCKS = {
    "material": ("repose_deg", "cohesion_kpa", "cutting_kpa", "density_kg_m3", "swell", "failure_height_m", "cutting_kpa_map",
                 "cohesion_kpa_map"),
    "support": ("support_depth_m",),
    "loosened": ("loosened",),
    "connectivity": ("pocket_runout_m3", "pocket_m"),
}
HISTORY_RADIUS_M = (3.5, 7.5)  # history entries lie this far from the target's entry
HISTORY_CLEARANCE_CELLS = 8  # history sweeps keep this many cells off every cell the target crop reads
HISTORY_DRAWS = 150  # draws per history action before the one with the fewest cells too near is taken
ROLLOUT_MEASURED = 3  # measured scoops before each rollout starts: the belief carries their evidence


def sizes(panel: str, scale: Scale | str) -> dict[str, int]:
    """Targets per split for ``panel`` at ``scale``."""
    if panel not in PANELS:
        raise ValueError(f"panel must be one of {PANELS}, got {panel!r}")
    return dict(SIZES[Scale.parse(scale)][panel])


def hidden_fields(candidates: bool, counterfactual: bool = False) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Hidden-group declaration for a store of these panels (``counterfactual``: the revisit panel's
    ``delta_without_change_m``, the target's terrain change had the earlier disturbance left no hidden trace)."""
    out = {n: ("float64", ()) for n in HIDDEN_SCALARS}
    out |= {n: ("float32", CROP_SHAPE) for n in HIDDEN_CROPS}
    if candidates:
        out["candidate_outcome_true"] = ("float64", (CANDIDATE_COUNT, 4))
    if counterfactual:
        out["delta_without_change_m"] = ("float32", CROP_SHAPE)
    return out


def material_group(density_kg_m3: float) -> int:
    """Label of the nearest reference density (the MPM groups of App. C.1)."""
    return int(min(REFERENCE_DENSITIES_KG_M3, key=lambda d: abs(d - density_kg_m3)))


def plan(panel: str, scale: Scale | str = Scale.SMOKE, seed: int = 0, cfg=None,
         split_sizes: dict[str, int] | None = None):
    """The generation plan of one panel (module docstring); ``split_sizes`` overrides the
    scale's targets per split (recorded in the config, so resume and hashes stay exact)."""
    if not isinstance(seed, int) or seed < 0:  # numpy seeds the unit generators with non-negative ints
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    scale = Scale.parse(scale)
    cfg = cfg or MiniSlopeConfig()
    split_sizes = dict(split_sizes) if split_sizes is not None else sizes(panel, scale)
    units, per_unit = _units(panel, split_sizes)
    builder = _Builder(cfg, panel, seed)
    make = getattr(builder, f"_unit_{panel}")

    def make_unit(u: int):
        split, k = units[u]
        return make(u, split, k, per_unit)

    return Plan(
        generator=f"minislope/{panel}",
        config={"panel": panel, "scale": scale.value, "seed": seed, "sizes": split_sizes, "minislope": cfg.to_dict()}
        | ({"rollout_measured": ROLLOUT_MEASURED} if panel == "rollout" else {}),
        unit_count=len(units),
        record_count=_record_count(panel, units),
        make_unit=make_unit,
        hidden_fields=hidden_fields(panel in ("decision", "ambiguity"), counterfactual=panel == "revisit"),
        optional_fields=("split",) + (("candidate_action", "candidate_outcome") if panel in ("decision", "ambiguity") else ()),
        batch_units=8 if panel in ("ablation", "tiles", "decision") else 16,
    )


def _record_count(panel: str, units: list[tuple[str, int]]) -> int | None:
    """Records the units will write (the unit builders below fix them), or None when they vary."""
    matched = GROUP_SIZE * (HISTORY_SCOOPS + 1)  # variants x (history + target)
    per_unit = {"sequential": SEQUENTIAL_SCOOPS, "ablation": matched, "tiles": matched, "decision": matched,
                "rollout": ROLLOUT_MEASURED + ROLLOUT_SCOOPS, "ambiguity": 2 * (HISTORY_SCOOPS + 1)}
    if panel == "revisit":  # val: first + gap elsewhere + target at gaps 1 and 20; train gaps are drawn
        if any(split != "val" for split, _ in units):
            return None
        return len(units) * sum(gap + 2 for gap in REVISIT_GAPS)
    return len(units) * per_unit[panel]


def _units(panel: str, split_sizes: dict[str, int]) -> tuple[list[tuple[str, int]], int]:
    """[(split, index within split)] per unit, and the episode-id stride per unit."""
    grouped = panel in ("ablation", "tiles", "decision")
    units = []
    for split, n in split_sizes.items():
        count = -(-n // GROUP_SIZE) if grouped else n
        units += [(split, k) for k in range(count)]
    per_unit = GROUP_SIZE if grouped else 2 if panel in ("revisit", "ambiguity") else 1
    return units, per_unit


@dataclasses.dataclass
class _Scoop:
    """One simulated scoop, ready to become a record."""

    action: object
    result: object
    pre_h: np.ndarray
    pre_v: np.ndarray
    post_h: np.ndarray
    post_v: np.ndarray
    hidden: dict


class _Builder:
    """Turns unit numbers into episodes; all randomness from the unit's own generator."""

    def __init__(self, cfg, panel: str, seed: int):
        self.cfg, self.panel, self.seed = cfg, panel, seed

    # ----------------------------------------------------------------- pieces
    def _rng(self, u: int, *extra: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, PANEL_CODE[self.panel], u, *extra])

    def _scene_seed(self, u: int) -> int:
        return int(self.seed) * 10_000_000 + PANEL_CODE[self.panel] * 1_000_000 + u

    def _window(self, action, rng: np.random.Generator):
        """Square scan window ahead of the entry, jittered by 1 m so sensing moves across the pile."""
        ahead = sensing.scan_window_ahead(action.entry_x_m, action.entry_y_m, action.heading_rad, self.cfg.sensing)
        return ahead.shifted(rng.normal(0.0, 1.0), rng.normal(0.0, 1.0))

    def _observe(self, w, action, window) -> tuple[np.ndarray, np.ndarray]:
        """(height (A, L) float32, NaN where invalid; valid (A, L) bool)."""
        return sensing.crop_observation(w.height_m, window, action.entry_x_m, action.entry_y_m,
                                        action.heading_rad, self.cfg.sensing, self.cfg.world.cell_size_m)

    def _hidden(self, w, action) -> dict:
        """Pre-action hidden state under the crop (nearest world cell of each sample)."""
        rows, cols, _ = sensing.crop_to_world_cells(action.entry_x_m, action.entry_y_m, action.heading_rad,
                                                    self.cfg.sensing, w.cell_size_m, w.cell_count)
        m = w.material
        return {
            "repose_deg": m.repose_deg,
            "cohesion_kpa": m.cohesion_kpa,
            "cutting_kpa": m.cutting_kpa,
            "density_kg_m3": m.density_kg_m3,
            "swell": m.swell,
            "failure_height_m": m.failure_height_m,
            "pocket_runout_m3": physics.pocket_runout_m3(w, action, self.cfg),
            "support_depth_m": w.support_depth_m[rows, cols].astype(np.float32),
            "loosened": w.loosened[rows, cols].astype(np.float32),
            "cutting_kpa_map": w.cutting_kpa[rows, cols].astype(np.float32),
            "cohesion_kpa_map": w.cohesion_kpa[rows, cols].astype(np.float32),
            "pocket_m": w.pocket_m[rows, cols].astype(np.float32),
        }

    def _scoop(self, w, action, rng, window=None, pre=None) -> _Scoop:
        """Sense, scoop ``w`` in place, sense again. ``pre`` overrides the pre-action view."""
        window = window or self._window(action, rng)
        pre_h, pre_v = pre if pre is not None else self._observe(w, action, window)
        hidden = self._hidden(w, action)
        result = physics.scoop(w, action, self.cfg, rng)
        post_h, post_v = self._observe(w, action, window)
        hidden["bucket_volume_true_m3"] = result.bucket_volume_true_m3
        hidden["peak_force_true_kn"] = result.peak_force_true_kn
        return _Scoop(action, result, pre_h, pre_v, post_h, post_v, hidden)

    def _episode(self, episode_id: int, scene_seed: int, scenario: str, split: str, scoops: list[_Scoop],
                 density_kg_m3: float, target_group: int = -1, candidates: list | None = None):
        records = []
        for t, s in enumerate(scoops, start=1):
            a = s.action
            values = {
                "episode_id": episode_id,
                "scoop_index": t,
                "source": "minislope",
                "scenario": scenario,
                "scene_seed": scene_seed,
                "material_group": material_group(density_kg_m3),
                "collection": "minislope-v1",
                "matched_group": target_group if t == len(scoops) else -1,
                "pre_height_m": np.where(s.pre_v, s.pre_h, np.nan).astype(np.float32),
                "post_height_m": np.where(s.post_v, s.post_h, np.nan).astype(np.float32),
                "pre_valid": s.pre_v,
                "post_valid": s.post_v,
                "action_to_world": np.array([a.entry_x_m, a.entry_y_m, a.heading_rad]),
                "action": a.to_vector().astype(np.float32),
                "outcome": s.result.outcome.astype(np.float32),
                "outcome_measured": np.ones(4, bool),
                "valid": True,
                "failure_reason": "",
                "split": split,
            }
            hidden = dict(s.hidden)
            if self.panel == "revisit":  # only the target has a counterfactual
                hidden.setdefault("delta_without_change_m", np.full(s.pre_h.shape, np.nan, np.float32))
            if candidates is not None:
                # only the decision state carries real candidates; history scoops repeat their own action
                acts, outs, outs_true = candidates if t == len(scoops) else _self_candidates(s)
                values["candidate_action"] = acts
                values["candidate_outcome"] = outs
                hidden["candidate_outcome_true"] = outs_true
            records.append(Record(values, hidden))
        return Episode(records)

    def _near_scoops(self, w, rng, count: int, near_xy=None, radius_m: float = 2.5) -> list[_Scoop]:
        """``count`` scoops, each entry within ``radius_m`` of ``near_xy`` (or of the previous entry)."""
        out = []
        for _ in range(count):
            action = physics.sample_action(w, self.cfg, rng, near_xy_m=near_xy, near_radius_m=radius_m)
            out.append(self._scoop(w, action, rng))
            near_xy = near_xy or (action.entry_x_m, action.entry_y_m)
        return out

    def _footprint_mask(self, w, action) -> np.ndarray:
        """(N, N) bool: every world cell of ``w`` that the crop at ``action`` reads (heights and sight lines)."""
        return sensing.crop_support_mask(w.height_m, action.entry_x_m, action.entry_y_m, action.heading_rad,
                                         self.cfg.sensing, w.cell_size_m)

    def _candidates(self, w, action, rng_seed: list[int]):
        """Simulate the 7 fixed-offset candidates from copies of the same pre-action world."""
        acts, outs, outs_true = [], [], []
        for j, cand in enumerate(candidate_actions(action, physics.Action)):
            res = physics.scoop(w.copy(), cand, self.cfg, np.random.default_rng(rng_seed + [j]))
            acts.append(cand.to_vector())
            outs.append(res.outcome)
            outs_true.append(res.outcome_true)
        return np.array(acts, np.float32), np.array(outs, np.float32), np.array(outs_true)

    def _history_actions(self, base, rng, target) -> list:
        """``HISTORY_SCOOPS`` actions drawn on the untouched base world ``HISTORY_RADIUS_M`` from the target's
        entry whose sweeps keep ``HISTORY_CLEARANCE_CELLS`` off every cell the target crop reads: the
        history probes the ground around the target (material, support and pockets extend over metres)
        without cutting what the current view shows. The first of HISTORY_DRAWS draws that clears, else the draw
        with the fewest such cells."""
        from scipy import ndimage

        keep_off = ndimage.binary_dilation(self._footprint_mask(base, target), iterations=HISTORY_CLEARANCE_CELLS)
        out = []
        for _ in range(HISTORY_SCOOPS):
            best, best_hits = None, None
            for _ in range(HISTORY_DRAWS):
                a = physics.sample_action(base, self.cfg, rng, near_xy_m=(target.entry_x_m, target.entry_y_m),
                                          near_radius_m=HISTORY_RADIUS_M[1], avoid=keep_off)
                if math.hypot(a.entry_x_m - target.entry_x_m, a.entry_y_m - target.entry_y_m) < HISTORY_RADIUS_M[0]:
                    continue
                rows, cols, _, _ = physics._sweep(base, a, self.cfg)
                on = rows >= 0
                hits = int(keep_off[rows[on], cols[on]].sum())
                if best_hits is None or hits < best_hits:
                    best, best_hits = a, hits
                if hits == 0:
                    break
            if best is None:  # every draw was too close: take one anyway (a tiny pile)
                best = physics.sample_action(base, self.cfg, rng)
            out.append(best)
        return out

    def _restore_reference(self, w, mask: np.ndarray, reference_m: np.ndarray) -> None:
        """Give ``w`` the group's reference heights on the cells the target crop reads and settle the seams
        around them; the reference is set once more after settling, so the view is identical to the bit."""
        w.overwrite_heights(mask, reference_m)
        rows, cols = np.nonzero(mask)
        n, g = w.cell_count, 3
        w.settle_region(self.cfg, (max(0, rows.min() - g), min(n, rows.max() + 1 + g), max(0, cols.min() - g),
                                   min(n, cols.max() + 1 + g)))
        w.overwrite_heights(mask, reference_m)

    def _matched_group(self, u: int, split: str, per_unit: int, geometry=None, near_xy=None,
                       variants: int = GROUP_SIZE, candidates: bool = False, scenario: str | None = None,
                       overrides: list[dict] | None = None):
        """Episodes of one matched group (module docstring)."""
        rng = self._rng(u)
        base = world.make_world(self.cfg, rng, geometry=geometry)
        target = physics.sample_action(base, self.cfg, rng, near_xy_m=near_xy, near_radius_m=3.0)
        history_actions = self._history_actions(base, rng, target)
        mask = self._footprint_mask(base, target)
        # every world of one geometry starts from the same heights (make_world settles with the neutral
        # material), so the base world's surface is the group's reference under the target crop
        reference = base.height_m
        worlds, histories = [], []
        for j in range(variants):
            rj = self._rng(u, j + 1)
            kw = (overrides or [{}] * variants)[j]
            wj = world.make_world(self.cfg, rj, geometry=base.geometry, **kw)
            histories.append([self._scoop(wj, a, rj) for a in history_actions])
            self._restore_reference(wj, mask, reference)
            worlds.append(wj)
        window = self._window(target, rng)
        view = self._observe(worlds[0], target, window)
        episodes = []
        group_id = self._scene_seed(u)
        for j, wj in enumerate(worlds):
            rj = self._rng(u, j + 1, 99)
            cands = self._candidates(wj, target, [self.seed, PANEL_CODE[self.panel], u, j + 1, 77]) if candidates else None
            if candidates:
                # the executed candidate 0 shares the candidate's generator, so its outcome is the label's
                rj = np.random.default_rng([self.seed, PANEL_CODE[self.panel], u, j + 1, 77, 0])
            last = self._scoop(wj, target, rj, window=window, pre=view)
            episodes.append(self._episode(u * per_unit + j, self._scene_seed(u), scenario or self.panel, split,
                                          histories[j] + [last], wj.material.density_kg_m3, group_id, cands))
        return episodes

    # ------------------------------------------------------------------ units
    def _unit_sequential(self, u, split, k, per_unit):
        rng = self._rng(u)
        w = world.make_world(self.cfg, rng)
        scoops, near = [], None
        for _ in range(SEQUENTIAL_SCOOPS):
            action = physics.sample_action(w, self.cfg, rng, near_xy_m=near, near_radius_m=2.5)
            scoops.append(self._scoop(w, action, rng))
            # mostly stay in the neighbourhood; sometimes move on across the pile
            near = (action.entry_x_m, action.entry_y_m) if rng.random() < 0.8 else None
        return [self._episode(u, self._scene_seed(u), "sequential", split, scoops, w.material.density_kg_m3)]

    def _unit_ablation(self, u, split, k, per_unit):
        return self._matched_group(u, split, per_unit)

    def _unit_tiles(self, u, split, k, per_unit):
        clusters = VAL_CLUSTERS if split == "val" else TRAIN_CLUSTERS
        kind, quadrant = clusters[k % len(clusters)]
        rng = self._rng(u, 555)
        geometry = world.sample_geometry(self.cfg, rng, kind)
        angle = math.pi / 4 + quadrant * math.pi / 2
        near = (geometry.center_x_m + 3.0 * math.cos(angle), geometry.center_y_m + 3.0 * math.sin(angle))
        return self._matched_group(u, split, per_unit, geometry=geometry, near_xy=near,
                                   scenario=f"tiles:{kind}:q{quadrant}")

    def _unit_decision(self, u, split, k, per_unit):
        return self._matched_group(u, split, per_unit, candidates=True)

    def _unit_rollout(self, u, split, k, per_unit):
        rng = self._rng(u)
        w = world.make_world(self.cfg, rng)
        scoops, near = [], None
        for _ in range(ROLLOUT_MEASURED + ROLLOUT_SCOOPS):
            action = physics.sample_action(w, self.cfg, rng, near_xy_m=near, near_radius_m=1.5)
            scoops.append(self._scoop(w, action, rng))
            near = (action.entry_x_m, action.entry_y_m)
        return [self._episode(u, self._scene_seed(u), "rollout", split, scoops, w.material.density_kg_m3)]

    def _unit_revisit(self, u, split, k, per_unit):
        # a pile too small to act 5 m away from the disturbance is redrawn (deterministically)
        for attempt in range(50):
            try:
                return self._revisit_attempt(u, split, per_unit, attempt)
            except _NoFarAction:
                continue
        raise RuntimeError("revisit: 50 worlds in a row too small for a distant action; check the MiniSlope config")

    def _revisit_attempt(self, u, split, per_unit, attempt):
        rng = self._rng(u, 1000 + attempt) if attempt else self._rng(u)
        w = world.make_world(self.cfg, rng)
        undisturbed = w.copy()
        first = self._scoop(w, physics.sample_action(w, self.cfg, rng), rng)
        a1 = first.action
        # the trench is backfilled with its own spoil before the next scan: the surface looks nearly
        # untouched, the ground below is loose fill and its pockets have run (hidden, remembered only)
        physics.backfill(w, undisturbed.height_m, first.result.ledger.bucket_m3, self.cfg)
        gaps = REVISIT_GAPS if split == "val" else (int(rng.integers(1, 21)),)
        # intervening scoops far from the disturbed region (opposite side of the pile)
        g = w.geometry
        far = (2 * g.center_x_m - a1.entry_x_m, 2 * g.center_y_m - a1.entry_y_m)
        after_first = w.copy()
        trace = (after_first.loosened != undisturbed.loosened) | (after_first.pocket_m != undisturbed.pocket_m)
        elsewhere_rng = self._rng(u, 1)
        elsewhere = []
        for _ in range(max(gaps)):
            action = self._far_action(w, elsewhere_rng, far, (a1.entry_x_m, a1.entry_y_m))
            elsewhere.append(action)
        target = physics.Action(a1.entry_x_m, a1.entry_y_m, a1.heading_rad, a1.travel_m,
                                     min(a1.depth_m + 0.1, 1.2), a1.speed_mps, a1.curl_deg)
        episodes = []
        for j, gap in enumerate(gaps):
            wj = after_first.copy()
            rj = self._rng(u, 2 + j)
            scoops = [first] + [self._scoop(wj, a, rj) for a in elsewhere[:gap]]
            # counterfactual: the same world with the disturbance's hidden trace undone (loosening, pockets)
            wc = wj.copy()
            wc.loosened[trace] = undisturbed.loosened[trace]
            wc.pocket_m[trace] = undisturbed.pocket_m[trace]
            window = self._window(target, self._rng(u, 51))
            clean = self._scoop(wc, target, self._rng(u, 50), window=window)
            last = self._scoop(wj, target, self._rng(u, 50), window=window)
            last.hidden["delta_without_change_m"] = (clean.post_h - clean.pre_h).astype(np.float32)
            scoops.append(last)
            episodes.append(self._episode(u * per_unit + j, self._scene_seed(u), f"revisit:gap{gap}", split,
                                          scoops, w.material.density_kg_m3, self._scene_seed(u)))
        return episodes

    def _far_action(self, w, rng, near_xy, avoid_xy, min_distance_m: float = 8.0, floor_m: float = 5.0):
        """A feasible action away from ``avoid_xy``: the first of up to 40 draws (near ``near_xy``, then
        anywhere) at least ``min_distance_m`` away, else the farthest draw if it is ``floor_m`` away."""
        best, best_d = None, -1.0
        for k in range(40):
            a = physics.sample_action(w, self.cfg, rng, near_xy_m=near_xy if k < 20 else None,
                                      near_radius_m=5.0)
            d = math.hypot(a.entry_x_m - avoid_xy[0], a.entry_y_m - avoid_xy[1])
            if d >= min_distance_m:
                return a
            if d > best_d:
                best, best_d = a, d
        if best_d >= floor_m:
            return best
        raise _NoFarAction(f"revisit: no feasible action {floor_m} m away from the disturbed region")

    def _unit_ambiguity(self, u, split, k, per_unit):
        """Search seeds in order for a pair meeting the Fig. 1 conditions (deterministic)."""
        overrides = [{"support_depth_mean_m": 0.62}, {"support_depth_mean_m": 0.38}]
        for attempt in range(400):
            eps = self._matched_group(u + 1000 * attempt, split, per_unit, variants=2, candidates=True,
                                      scenario="ambiguity", overrides=overrides)
            if ambiguity_holds(eps):
                # renumber to this unit so ids stay increasing whatever attempt succeeded
                return [_renumber(ep, u * per_unit + j) for j, ep in enumerate(eps)]
        raise RuntimeError("ambiguity: no pair found in 400 attempts; check the MiniSlope config")


class _NoFarAction(Exception):
    """The pile leaves no feasible entry far enough from the revisited region."""


def candidate_actions(action, action_cls) -> list:
    """The 7 candidates: nominal plus fixed (travel, depth, speed, curl) offsets, clipped feasible."""
    out = []
    for dt, dd, ds, dc in CANDIDATE_OFFSETS:
        out.append(action_cls(
            action.entry_x_m, action.entry_y_m, action.heading_rad,
            float(np.clip(action.travel_m + dt, 0.8, 5.0)), float(np.clip(action.depth_m + dd, 0.1, 1.2)),
            float(np.clip(action.speed_mps + ds, 0.3, 2.5)), float(np.clip(action.curl_deg + dc, 0.0, 60.0)),
        ))  # fmt: skip
    return out


def ambiguity_holds(episodes) -> bool:
    """Fig. 1 conditions on the two target records: same crop and action, dV >= 0.3 m3,
    different deformation, different best candidate."""
    a, b = (ep.records[-1] for ep in episodes)
    same_input = all(np.array_equal(a[n], b[n], equal_nan=True) for n in ("pre_height_m", "pre_valid", "action"))
    dv = abs(float(a["outcome"][0]) - float(b["outcome"][0]))
    da = np.nan_to_num(a["post_height_m"] - a["pre_height_m"])
    db = np.nan_to_num(b["post_height_m"] - b["pre_height_m"])
    best_a = int(np.argmax(utility(a["candidate_outcome"], a["candidate_action"])))
    best_b = int(np.argmax(utility(b["candidate_outcome"], b["candidate_action"])))
    return same_input and dv >= AMBIGUITY_MIN_DV_M3 and float(np.abs(da - db).max()) > 0.02 and best_a != best_b


def _self_candidates(s: _Scoop):
    """History scoops are not decision states: all 7 slots repeat the executed action and outcome."""
    act = np.repeat(s.action.to_vector()[None].astype(np.float32), CANDIDATE_COUNT, 0)
    out = np.repeat(s.result.outcome[None].astype(np.float32), CANDIDATE_COUNT, 0)
    return act, out, np.repeat(s.result.outcome_true[None], CANDIDATE_COUNT, 0)


def _renumber(episode, episode_id: int):
    return Episode([Record(r.values | {"episode_id": episode_id}, r.hidden) for r in episode.records])

