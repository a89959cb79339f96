"""Registration drift: seeded random-walk errors on the action-to-world transforms the models
receive, and re-registration of the events by matching observed surfaces (docs/drift.md).

The walk. For a target at scoop index n of its episode, the estimated transform of the event at
scoop s (1 <= s <= n; the history events and the target itself) is the true one plus

    d_1 = 0,   d_s = d_{s-1} + (sigma_xy z_x, sigma_xy z_y, sigma_h z_h),   z ~ N(0, 1) per step,
    sigma_xy = translation_m / sqrt(2 (n - 1)),   sigma_h = heading_rad / sqrt(n - 1),

added to (x_m, y_m, heading_rad) component-wise (the crop keeps its shape and turns about its own
entry point). The first scoop anchors the map (no error); the error grows step by step and its
root-mean-square at the target is exactly the level: E|d_n,xy|^2 = translation_m^2 and
E d_n,h^2 = heading_rad^2. The z of a target come from ``np.random.default_rng([seed, record])``, so a
target's walk does not depend on the batch it is in, every model sees the same walks, and the
levels differ only by scale (common random numbers). Only the transforms a model receives change,
never the crops, actions, outcomes, targets or the simulator's truth.

Modes: "both" (the history events and the current action carry their walk), "history" (the
current transform is exact: a re-localised machine reading a map built with drifting poses),
"current" (the map is exact, the current transform carries d_n).

Re-registration (``reregister``): a model-independent correction of the drifted transforms of a
torch batch. The first event is the anchor; each later event's pre-action surface, then the
current crop, is matched against the world height map built from the post-action surfaces of
the events before it (registered at their corrected transforms), by a coarse-to-fine grid search
over (dx, dy, dheading) that minimises the mean |height mismatch| over cells seen by both.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from pbbench.data import to_torch
from pbbench.errors import ConfigError
from pbbench.features import A, L, crop_uv_m
from pbbench.models import world_grid
from pbdata.dataset import TransitionView

MODES = ("both", "history", "current")
LEVELS: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.1, 1.0), (0.25, 2.5), (0.5, 5.0))
"""Drift levels (translation_m, heading_deg): RMS error at the target, the end of the walk."""


def level_label(translation_m: float, heading_deg: float) -> str:
    """Row label of a drift level, e.g. "0.25 m / 2.5 deg"."""
    return f"{translation_m:g} m / {heading_deg:g} deg"


def walk_sigmas(steps: int, translation_m: float, heading_rad: float) -> tuple[float, float]:
    """Per-step (sigma_xy [m] per axis, sigma_h [rad]) of a walk of ``steps`` scoops whose RMS
    end-point error is (translation_m, heading_rad); (0, 0) for a single scoop (nothing to drift)."""
    if steps <= 1:
        return 0.0, 0.0
    return translation_m / math.sqrt(2 * (steps - 1)), heading_rad / math.sqrt(steps - 1)


def standard_walk(seed: int, record: int, steps: int) -> np.ndarray:
    """(steps, 3) cumulative standard-normal increments of one target's walk, row 0 zero: the walk of
    ``drift_walk`` before scaling. Seeded by (seed, record) alone."""
    z = np.random.default_rng([seed, int(record)]).standard_normal((max(steps - 1, 0), 3))
    return np.concatenate([np.zeros((1, 3)), np.cumsum(z, 0)])


def drift_walk(seed: int, record: int, steps: int, translation_m: float, heading_rad: float) -> np.ndarray:
    """(steps, 3) drift [dx_m, dy_m, dheading_rad] at scoops 1..steps of one target (module docstring)."""
    s_xy, s_h = walk_sigmas(steps, translation_m, heading_rad)
    return standard_walk(seed, record, steps) * np.array([s_xy, s_xy, s_h])


@dataclasses.dataclass(frozen=True)
class Drift:
    """One drift condition of an evaluation."""

    translation_m: float = 0.0
    """RMS translation error at the target [m] (0-0.5 in the drift table)."""
    heading_deg: float = 0.0
    """RMS heading error at the target [deg] (0-5 in the drift table)."""
    mode: str = "both"
    """Which transforms carry the walk: "both", "history" or "current"."""
    seed: int = 0
    """Seed of the walks (with each target's record number)."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"drift mode must be one of {MODES}, got {self.mode!r}")
        for name in ("translation_m", "heading_deg"):
            if not 0 <= getattr(self, name) <= 90:
                raise ConfigError(f"{name} must be in [0, 90], got {getattr(self, name)}")

    @property
    def zero(self) -> bool:
        return self.translation_m == 0 and self.heading_deg == 0


def view_offsets(view: TransitionView, drift: Drift) -> tuple[np.ndarray, np.ndarray]:
    """Drift of every target of ``view``: (T, 3) at the target and (T, K, 3) at its history events
    (zero for absent events), [dx_m, dy_m, dheading_rad], following ``drift.mode``."""
    scoop = view.index["scoop_index"].to_numpy()
    T, K = view.history.shape
    cur, hist = np.zeros((T, 3)), np.zeros((T, K, 3))
    for i, (rec, h) in enumerate(zip(view.records, view.history)):
        n = int(scoop[rec])
        d = drift_walk(drift.seed, int(rec), n, drift.translation_m, math.radians(drift.heading_deg))  # (n, 3)
        if drift.mode in ("both", "current"):
            cur[i] = d[n - 1]
        if drift.mode in ("both", "history"):
            present = h >= 0
            hist[i, present] = d[scoop[h[present]] - 1]
    return cur, hist


def intervention(view: TransitionView, drift: Drift) -> Callable[[dict], dict] | None:
    """An evidence intervention (``onestep.predictions``, ``decision.regret_variants``) adding
    ``drift`` to the transforms of a torch batch of ``view``; None for zero drift (inputs untouched)."""
    if drift.zero:
        return None
    cur, hist = view_offsets(view, drift)
    row = {int(r): i for i, r in enumerate(view.records)}

    def apply(b: dict) -> dict:
        rows = [row[int(r)] for r in b["record"].tolist()]
        t, ht = b["transform"], b["hist_transform"]
        dc = torch.as_tensor(cur[rows], dtype=t.dtype, device=t.device)
        dh = torch.as_tensor(hist[rows], dtype=ht.dtype, device=ht.device) * b["hist_mask"][..., None].to(ht.dtype)
        return b | {"transform": t + dc, "hist_transform": ht + dh}

    return apply


# --------------------------------------------------------------------- re-registration


@dataclasses.dataclass(frozen=True)
class Registration:
    """Coarse-to-fine grid search of ``reregister``: each stage searches (2 n + 1)^2 translations x
    (2 n + 1) headings around the previous stage's best (343, then 27 per refinement), steps
    halving from stage to stage."""

    translation_step_m: float = 0.25
    """First stage's translation step [m] (the world map's cell size)."""
    heading_step_deg: float = 3.0
    """First stage's heading step [deg]."""
    half_width: int = 3
    """n: steps either side of the centre in the first stage (+-0.75 m, +-9 deg by default: three
    per-step sigmas of the largest drift level on four-scoop episodes)."""
    refine_stages: int = 3
    """Further stages of half-width 1, each halving both steps (final 0.03 m, 0.375 deg)."""
    min_overlap: int = 40
    """Crop samples seen by both surfaces (of the 17 x 13 every-other-sample subgrid the search
    scores) below which a candidate is not scored."""
    register_current: bool = False
    """Also match the current crop against the events' map (else only the events are re-registered)."""
    min_gain_m: float = 0.005
    """Mean mismatch [m] the best candidate must beat the search centre by to be taken; else the
    centre stays (a crop barely overlapping the map, or a different surface, moves nothing)."""
    penalty_per_m: float = 0.002
    """Added mismatch [m] per metre (and per 0.1 rad) of correction: among equally good fits
    (a surface flat along one direction) the smallest correction wins."""

    def stages(self) -> list[tuple[float, float, int]]:
        """(translation step m, heading step rad, half-width) of each stage."""
        out = [(self.translation_step_m, math.radians(self.heading_step_deg), self.half_width)]
        for _ in range(self.refine_stages):
            t, h, _n = out[-1]
            out.append((t / 2, h / 2, 1))
        return out


def _grid(step_m: float, step_rad: float, n: int, device) -> torch.Tensor:
    """(G, 3) offsets [dx, dy, dh] of one stage."""
    r = torch.arange(-n, n + 1, dtype=torch.float32, device=device)
    dx, dy, dh = torch.meshgrid(r * step_m, r * step_m, r * step_rad, indexing="ij")
    return torch.stack([dx.flatten(), dy.flatten(), dh.flatten()], 1)


def _subgrid(device) -> torch.Tensor:
    """Flat indices of every other crop sample along both axes (17 x 13 of 33 x 25)."""
    a = torch.arange(0, A, 2, device=device)
    return (a[:, None] * L + torch.arange(0, L, 2, device=device)[None]).flatten()


def _stencil(transform: torch.Tensor, uv: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear stencil on the world cell grid of crop samples at (u, v) (N,) each [m] for
    transforms (B, 3): flat cell indices (B, 4, N) and weights (B, 4, N), zero for corners outside the
    world (``world_grid.bilinear_cells`` on a subset of the samples)."""
    u, v = uv
    x0, y0, h = transform[:, 0, None], transform[:, 1, None], transform[:, 2, None]
    c, s = torch.cos(h), torch.sin(h)
    fx = (x0 + u * c - v * s) / world_grid.CELL_M - 0.5  # (B, N) continuous cell coordinates
    fy = (y0 + u * s + v * c) / world_grid.CELL_M - 0.5
    ix, iy = torch.floor(fx), torch.floor(fy)
    tx, ty = fx - ix, fy - iy
    cx = torch.stack([ix, ix + 1, ix, ix + 1], 1)  # (B, 4, N)
    cy = torch.stack([iy, iy, iy + 1, iy + 1], 1)
    w = torch.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty], 1)
    last = world_grid.W - 1
    inside = (cx >= 0) & (cx <= last) & (cy >= 0) & (cy <= last)
    idx = (cy.clamp(0, last) * world_grid.W + cx.clamp(0, last)).long()
    return idx, w * inside


def _mismatch(height: torch.Tensor, known: torch.Tensor, crop: torch.Tensor, valid: torch.Tensor,
              transform: torch.Tensor, grid: torch.Tensor, cfg: Registration) -> torch.Tensor:
    """(B, G) mean |map - crop| [m] over cells both see, for transforms (B, 3) + grid (G, 3);
    inf where fewer than ``min_overlap`` cells overlap. height, known: (B, 1, W, W); crop, valid: (B, A, L)."""
    B, G = transform.shape[0], grid.shape[0]
    maps = torch.cat([height * known, known.to(height.dtype)], 1).reshape(B, 2, -1)  # (B, 2, W*W)
    sub = _subgrid(crop.device)  # (N,) flat crop samples scored
    u, v = crop_uv_m(crop.device)
    uv = (u.expand(A, L).flatten()[sub], v.expand(A, L).flatten()[sub])  # (N,) each
    crop, valid = crop.flatten(1)[:, sub], valid.flatten(1)[:, sub]  # (B, N)
    N = sub.numel()
    out = []
    for chunk in range(0, G, 32):  # bounded memory: 32 candidates x B crops at a time
        g = grid[chunk:chunk + 32]  # (g, 3)
        tf = (transform[:, None] + g[None]).reshape(-1, 3)  # (B*g, 3)
        idx, wts = _stencil(tf, uv)  # (B*g, 4, N): the bilinear stencil, no copy of the map
        idx = idx.reshape(B, -1)  # (B, g*4*N)
        read = maps.gather(2, idx[:, None].expand(B, 2, idx.shape[1])).reshape(B, 2, len(g), 4, N)
        read = (read * wts.reshape(B, 1, len(g), 4, N)).sum(3)  # (B, 2, g, N) bilinear values
        w = read[:, 1]
        both = (w > 0.999) & valid.reshape(B, 1, N)  # all four bilinear corners known
        err = torch.where(both, (read[:, 0] / w.clamp_min(1e-6) - crop.reshape(B, 1, N)).abs(), 0)
        n = both.sum(2)  # (B, g)
        m = err.sum(2) / n.clamp_min(1)
        out.append(torch.where(n >= cfg.min_overlap, m, torch.full_like(m, float("inf"))))
    score = torch.cat(out, 1)  # (B, G)
    size = grid[:, :2].norm(dim=1) + grid[:, 2].abs() * 10  # m, and 0.1 rad counted as 1 m
    return score + cfg.penalty_per_m * size[None]


def register_surface(height: torch.Tensor, known: torch.Tensor, crop: torch.Tensor, valid: torch.Tensor,
                     transform: torch.Tensor, cfg: Registration = Registration()) -> torch.Tensor:
    """(B, 3) correction [dx_m, dy_m, dh_rad] to add to ``transform`` (B, 3) so the crop (B, A, L)
    on ``valid`` best matches the world height map ``height`` (B, 1, W, W) where ``known``;
    zero for rows with no candidate of enough overlap."""
    best = torch.zeros_like(transform)
    centre = _mismatch(height, known, crop, valid, transform, best[:1] * 0, cfg)[:, 0]  # (B,)
    for step_m, step_rad, n in cfg.stages():
        grid = _grid(step_m, step_rad, n, transform.device)  # (G, 3)
        score = _mismatch(height, known, crop, valid, transform + best, grid, cfg)
        value, pick = score.min(1)
        best = torch.where(torch.isfinite(value)[:, None], best + grid[pick], best)
    final = _mismatch(height, known, crop, valid, transform + best, best[:1] * 0, cfg)[:, 0]
    take = torch.isfinite(final) & ~(centre - final < cfg.min_gain_m)  # an unscorable centre counts as inf
    return torch.where(take[:, None], best, torch.zeros_like(best))


@torch.no_grad()
def reregister(b: Mapping[str, torch.Tensor], cfg: Registration = Registration()) -> dict:
    """The batch with its ``hist_transform`` (B, K, 3) and ``transform`` (B, 3) re-registered.

    The latest present event anchors the map (the one whose pose is nearest the current one in
    time); going back, each earlier event's post-action surface is matched against the next
    event's pre-action surface (``register_surface``), each search centred on the correction of the
    event after it (drift accumulates). Then the current crop is matched against the map of every
    event's post-action surface (latest on top); a correction counts only where it lowers the
    mismatch by ``min_gain_m``. Only transforms change.
    """
    ht = b["hist_transform"].float().clone()
    mask = b["hist_mask"].bool()
    B, K = mask.shape
    W = world_grid.W
    pre = b["hist_height_m"].float()  # (B, K, A, L)
    post = pre + b["hist_deformation_m"].float()
    valid = b["hist_valid"].bool() & mask[..., None, None]
    carry = torch.zeros(B, 3, device=ht.device)  # correction of the later event registered last
    later = torch.zeros(B, dtype=torch.bool, device=ht.device)  # a later event exists
    for k in range(K - 1, -1, -1):
        p = mask[:, k]
        tf = ht[:, k] + carry
        if k + 1 < K and (p & later).any():
            nxt, sup = world_grid.register(pre[:, k + 1, None], valid[:, k + 1], ht[:, k + 1])
            ok = (p & later & mask[:, k + 1])[:, None, None]
            tf = tf + register_surface(nxt, sup, post[:, k], valid[:, k] & ok, tf, cfg)
        carry = torch.where(p[:, None], tf - ht[:, k], carry)
        ht[:, k] = torch.where(p[:, None], tf, ht[:, k])
        later |= p
    height = torch.zeros(B, 1, W, W, device=ht.device)
    known = torch.zeros(B, 1, W, W, dtype=torch.bool, device=ht.device)
    for k in range(K):  # later events overwrite earlier ones
        mean, sup = world_grid.register(post[:, k, None], valid[:, k], ht[:, k])
        height, known = torch.where(sup, mean, height), known | sup
    t = b["transform"].float()
    if cfg.register_current and known.any():
        t = t + register_surface(height, known, b["height_m"].float(), b["valid"].bool(), t, cfg)
    return dict(b) | {"hist_transform": ht.to(b["hist_transform"].dtype), "transform": t.to(b["transform"].dtype)}


def then_reregister(fn: Callable[[dict], dict] | None, cfg: Registration = Registration()) -> Callable[[dict], dict]:
    """The intervention ``fn`` (drift) followed by ``reregister``."""
    return lambda b: reregister(fn(b) if fn is not None else b, cfg)


def registration_error(view: TransitionView, drift: Drift, cfg: Registration = Registration(),
                       batch_size: int = 128, device: str = "cpu") -> dict[str, float]:
    """RMS error against the true transforms of the current transform, drifted and re-registered:
    ``current_m`` / ``current_deg`` (drifted), ``rereg_current_m`` / ``rereg_current_deg``."""
    fn = intervention(view, drift)
    sq = np.zeros(4)
    n = 0
    for nb in view.batches(batch_size):
        b = to_torch(nb, device)
        d = fn(dict(b)) if fn is not None else dict(b)
        r = reregister(d, cfg)
        truth = b["transform"].float()
        for j, x in enumerate((d["transform"], r["transform"])):
            e = x.float() - truth
            sq[2 * j] += float((e[:, :2] ** 2).sum(1).sum())
            sq[2 * j + 1] += float((e[:, 2] ** 2).sum())
        n += len(truth)
    rms = np.sqrt(sq / max(n, 1))
    return {"current_m": rms[0], "current_deg": math.degrees(rms[1]), "rereg_current_m": rms[2],
            "rereg_current_deg": math.degrees(rms[3])}


def levels(spec: Sequence[tuple[float, float]] = LEVELS, mode: str = "both", seed: int = 0) -> list[Drift]:
    """``Drift`` of each (translation_m, heading_deg) level."""
    return [Drift(t, h, mode, seed) for t, h in spec]
