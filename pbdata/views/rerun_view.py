"""Rerun recording of one stored episode: world terrain, local crops and dH, action, outcomes.

``record_episode`` logs every scoop of an episode on the ``scoop`` timeline (sequence =
``scoop_index``) to a ``.rrd`` file, a spawned viewer, or both. Entity tree (docs/viewing.md
says what each shows)::

    world                      view coordinates: x east, y north, z up [m]
    ├── terrain                Mesh3D: registered world height map after the scoop
    ├── action                 Arrows3D: executed travel (along the heading) and plunge depth
    └── footprint              LineStrips3D: outline of the swept rectangle, on the surface
    imagined/terrain           Mesh3D: the predictor's open-loop world map   [with predictor]
    local/pre_height_m         Image: pre-action crop, coloured by height
    local/post_height_m        Image: post-action crop, same colours
    local/delta_h_m            Image: post - pre; blue removal, orange deposition (Fig. 5)
    local/valid                SegmentationImage: 0 neither, 1 pre only, 2 post only, 3 both
    local/delta_h_predicted_m  Image: predicted dH from the measured history [with predictor]
    local/delta_h_imagined_m   Image: predicted dH inside the imagined rollout [with predictor]
    outcome/<name>/measured    Scalars per outcome channel (pbdata.schema.OUTCOME_NAMES)
    outcome/<name>/predicted   Scalars                                        [with predictor]
    outcome/<name>/imagined    Scalars                                        [with predictor]
    events                     TextLog: a warning with failure_reason per invalid scoop
    meta                       static AnyValues + TextDocument: material group, source, seed

``rrd_version`` reads which rerun-sdk release wrote a ``.rrd`` from its header and
``viewer_hint`` names the viewers that open it (that minor release and the next).

Crop images are drawn as seen from above with the heading pointing up: image row 0 is the
far end of the crop (a = 32) and column 0 its left edge (l = 24), i.e. ``crop[::-1, ::-1]``.

Shape letters: n scoops of the episode, B batch, A = 33 along-track and L = 25 lateral crop
samples, W = 120 world cells per side, N vertices, M triangles.
"""

from __future__ import annotations

import os
import shutil
import sys
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pbdata.dataset import TransitionView
from pbdata.errors import PbdataError
from pbdata.schema import CROP_SHAPE, OUTCOME_NAMES, CropGrid
from pbdata.store import Store

Predictor = Callable[[Mapping[str, np.ndarray]], tuple[Any, Any]]
"""batch (``pbdata.dataset.TransitionView.batch`` keys) -> (delta_m (B, A, L) [m], outcome (B, 4))."""

APP_ID = "pilebelief"
TIMELINE = "scoop"
OUTCOME_LABELS = ("V [m3]", "F [kN]", "q [m3]", "R [m3]")
DEFAULT_BUCKET_WIDTH_M = 1.35  # MiniSlope BucketConfig.width_m; used when the store's config names no bucket width
ARROW_LIFT_M = 0.3  # the action arrow floats this far above the pre-action surface so terrain does not hide it
DRAPE_LIFT_M = 0.03  # the footprint outline sits this far above the surface to avoid z-fighting
DRAPE_STEP_M = 0.125  # footprint outline sample spacing [m], half a world cell
REMOVAL_RGB = (31, 119, 180)  # blue: material removed (dH < 0), paper Fig. 5
DEPOSIT_RGB = (255, 127, 14)  # orange: material deposited (dH > 0), paper Fig. 5
MIN_DELTA_SCALE_M = 0.05  # floor of the dH colour scale [m], so a nearly unchanged crop is not amplified into noise
VALID_CLASSES = ((0, "invalid", (0, 0, 0, 0)), (1, "pre only", (230, 159, 0, 255)),
                 (2, "post only", (86, 180, 233, 255)), (3, "pre and post", (0, 158, 115, 255)))
SERIES_RGB = {"measured": (40, 40, 40), "predicted": (214, 39, 40), "imagined": (148, 103, 189)}


class ViewError(PbdataError):
    """A view cannot be made: no such episode, nothing to write to, rerun missing, bad predictor."""


# ------------------------------------------------------------------------------ geometry


def frame_to_world_xy_m(transform: np.ndarray, u_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
    """(..., 2) world (x, y) [m] of action-frame points (u along the heading, v to the left).

    transform: (3,) = (x_m, y_m, heading_rad); u_m, v_m broadcast to the output's leading shape.
    """
    x0, y0, h = (float(t) for t in transform)
    c, s = np.cos(h), np.sin(h)
    u, v = np.broadcast_arrays(np.asarray(u_m, float), np.asarray(v_m, float))
    return np.stack([x0 + u * c - v * s, y0 + u * s + v * c], axis=-1)


def crop_world_xy_m(transform: np.ndarray, grid: CropGrid) -> np.ndarray:
    """(A, L, 2) world (x, y) [m] of every crop sample (pbdata.schema crop frame)."""
    u = grid.u0_m + np.arange(CROP_SHAPE[0])[:, None] * grid.du_m  # (A, 1)
    v = grid.v0_m + np.arange(CROP_SHAPE[1])[None, :] * grid.dv_m  # (1, L)
    return frame_to_world_xy_m(transform, u, v)


class WorldMap:
    """World height map built by registering crops (paper App. A.2).

    ``height_m`` (W, W) [m], rows along y: cell ``[iy, ix]`` covers x in [ix c, (ix + 1) c)
    and y in [iy c, (iy + 1) c) for cell size c (0.25 m); NaN where never observed. Each
    valid crop sample goes to its nearest cell, samples of one crop sharing a cell are
    averaged (as ``pbbench.models.world_grid.register``), later crops overwrite earlier ones, and
    samples outside the 30 x 30 m world are dropped.
    """

    def __init__(self, grid: CropGrid | None = None):
        self.grid = grid or CropGrid()
        w = self.grid.world_cells
        self.height_m = np.full((w, w), np.nan)

    def cells(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell index (...) of world points (..., 2), clipped, and inside (...) bool."""
        w = self.grid.world_cells
        ij = np.floor(np.asarray(xy_m) / self.grid.world_cell_m).astype(np.int64)  # (..., 2) = (ix, iy)
        inside = ((ij >= 0) & (ij < w)).all(axis=-1)
        ij = np.clip(ij, 0, w - 1)
        return ij[..., 1] * w + ij[..., 0], inside

    def register(self, height_m: np.ndarray, valid: np.ndarray, transform: np.ndarray,
                 only_unknown: bool = False) -> None:
        """Write a crop (A, L) [m] with mask (A, L); ``only_unknown`` keeps cells already known."""
        flat, inside = self.cells(crop_world_xy_m(transform, self.grid))  # (A, L)
        keep = (np.asarray(valid, bool) & inside & np.isfinite(height_m)).ravel()
        idx, val = flat.ravel()[keep], np.asarray(height_m, float).ravel()[keep]
        size = self.height_m.size
        count = np.bincount(idx, minlength=size)
        total = np.bincount(idx, weights=val, minlength=size)
        cells = self.height_m.reshape(-1)  # (W*W,) view
        hit = count > 0
        if only_unknown:
            hit &= np.isnan(cells)
        cells[hit] = total[hit] / count[hit]

    def gather(self, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest-cell read at a crop: height (A, L) [m] (NaN where unknown) and known (A, L)."""
        return self.height_at(crop_world_xy_m(transform, self.grid))

    def height_at(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Height (...) [m] at world points (..., 2), NaN where unknown or outside; and known (...)."""
        flat, inside = self.cells(xy_m)
        h = self.height_m.reshape(-1)[flat]
        known = inside & np.isfinite(h)
        return np.where(known, h, np.nan), known


def terrain_mesh(height_m: np.ndarray, grid: CropGrid) -> tuple[np.ndarray, np.ndarray]:
    """Mesh of the known cells of a world map (W, W): vertices (N, 3) [m] at cell centres and
    triangles (M, 3), two per cell quad, each kept only when its three corners are known."""
    known = np.isfinite(height_m)
    vid = np.full(height_m.shape, -1, np.int64)
    vid[known] = np.arange(int(known.sum()))
    iy, ix = np.nonzero(known)
    c = grid.world_cell_m
    vertices = np.stack([(ix + 0.5) * c, (iy + 0.5) * c, height_m[known]], axis=-1).astype(np.float32)
    q00, q01, q10, q11 = vid[:-1, :-1], vid[:-1, 1:], vid[1:, :-1], vid[1:, 1:]  # (W-1, W-1) corners (y, x)
    tris = np.concatenate([np.stack([q00, q01, q11], -1).reshape(-1, 3),  # counter-clockwise seen from +z
                           np.stack([q00, q11, q10], -1).reshape(-1, 3)])
    return vertices, tris[(tris >= 0).all(axis=1)].astype(np.uint32)


def footprint_uv_m(travel_m: float, width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed outline (P,) of the swept rectangle u in [0, travel], |v| <= width / 2, sampled
    every DRAPE_STEP_M so it can follow the terrain."""
    def edge(a, b):
        n = max(2, int(np.ceil(np.hypot(b[0] - a[0], b[1] - a[1]) / DRAPE_STEP_M)) + 1)
        t = np.linspace(0.0, 1.0, n)[:-1]
        return a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])

    half = width_m / 2
    corners = [(0.0, -half), (travel_m, -half), (travel_m, half), (0.0, half), (0.0, -half)]
    parts = [edge(a, b) for a, b in zip(corners[:-1], corners[1:])]
    u = np.concatenate([p[0] for p in parts] + [[0.0]])
    v = np.concatenate([p[1] for p in parts] + [[-half]])
    return u, v


def bucket_width_m(config: Mapping[str, Any]) -> float:
    """Bucket cutting width [m] from a store's generator config, else DEFAULT_BUCKET_WIDTH_M."""
    stack = [config]
    while stack:
        d = stack.pop()
        bucket = d.get("bucket")
        if isinstance(bucket, Mapping):
            for key in ("width_m", "inner_width_m"):
                if isinstance(bucket.get(key), int | float):
                    return float(bucket[key])
        stack.extend(v for v in d.values() if isinstance(v, Mapping))
    return DEFAULT_BUCKET_WIDTH_M


# ------------------------------------------------------------------------------- colours


def height_rgba(height_m: np.ndarray, lo_m: float, hi_m: float) -> np.ndarray:
    """(..., 4) uint8 viridis colours of heights over [lo, hi] [m]; NaN is transparent."""
    import matplotlib

    t = np.clip((np.asarray(height_m, float) - lo_m) / max(hi_m - lo_m, 1e-6), 0.0, 1.0)
    rgba = matplotlib.colormaps["viridis"](np.nan_to_num(t), bytes=True)  # (..., 4) uint8
    rgba[..., 3] = np.where(np.isfinite(height_m), 255, 0)
    return rgba


def delta_rgba(delta_m: np.ndarray, valid: np.ndarray, scale_m: float) -> np.ndarray:
    """(..., 4) uint8 colours of dH [m]: white at 0, blue removal and orange deposition at
    full strength at +-scale_m (paper Fig. 5); invalid cells are transparent."""
    t = np.clip(np.nan_to_num(np.asarray(delta_m, float)) / scale_m, -1.0, 1.0)[..., None]
    white = np.array([255.0, 255.0, 255.0])
    target = np.where(t < 0, np.array(REMOVAL_RGB, float), np.array(DEPOSIT_RGB, float))
    rgb = white + np.abs(t) * (target - white)
    alpha = np.where(np.asarray(valid, bool), 255, 0)[..., None]
    return np.concatenate([rgb, alpha], axis=-1).round().astype(np.uint8)


def crop_image(crop: np.ndarray) -> np.ndarray:
    """A crop (A, L, ...) as seen from above, heading up: rows far-to-near, columns left-to-right."""
    return np.ascontiguousarray(crop[::-1, ::-1])


# ------------------------------------------------------------------------------- reading

_READ = ("scoop_index", "pre_height_m", "post_height_m", "pre_valid", "post_valid", "action",
         "action_to_world", "outcome", "outcome_measured", "valid", "failure_reason")
_META = ("episode_id", "source", "scenario", "scene_seed", "material_group", "collection")


def _open(store):
    return store if isinstance(store, Store) else Store.open(store)


def _id_list(ids: np.ndarray) -> str:
    ids = np.sort(ids)
    if len(ids) and np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids))):
        return f"{ids[0]}..{ids[-1]}"
    shown = ", ".join(str(i) for i in ids[:8])
    return shown + (", ..." if len(ids) > 8 else "")


def episode_records(store, episode: int) -> np.ndarray:
    """(n,) record numbers of the episode whose ``episode_id`` is ``episode``; ViewError if none."""
    if store.n_episodes == 0:
        raise ViewError(f"{store.path}: the store holds no episodes; fill it with `pbdata generate ... --out {store.path}`")
    starts = store.episode_starts()  # (E + 1,)
    ids = store.read("episode_id", starts[:-1])  # (E,)
    hit = np.flatnonzero(ids == episode)
    if hit.size == 0:
        raise ViewError(
            f"{store.path}: no episode {episode}; its {len(ids)} episodes are {_id_list(ids)}, "
            f"pass one of them to --episode (`pbdata info {store.path}` lists the store)"
        )
    e = int(hit[0])
    return np.arange(starts[e], starts[e + 1])


def _read_episode(store, records: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    cols = {n: store.read(n, slice(int(records[0]), int(records[-1]) + 1)) for n in _READ}
    meta = {n: store.read(n, slice(int(records[0]), int(records[0]) + 1))[0] for n in _META}
    return cols, meta


def _scales(cols: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Episode-wide colour ranges, fixed so colours compare across scoops."""
    heights = np.concatenate([cols["pre_height_m"][cols["pre_valid"]], cols["post_height_m"][cols["post_valid"]]])
    heights = heights[np.isfinite(heights)]
    lo, hi = (float(heights.min()), float(heights.max())) if heights.size else (0.0, 1.0)
    both = cols["pre_valid"] & cols["post_valid"]
    delta = np.abs(cols["post_height_m"] - cols["pre_height_m"])[both]
    delta = delta[np.isfinite(delta)]
    scale = max(MIN_DELTA_SCALE_M, float(np.percentile(delta, 99)) if delta.size else 0.0)
    return {"height_lo_m": lo, "height_hi_m": hi, "delta_scale_m": scale}


# ---------------------------------------------------------------------------- prediction


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor, possibly on a GPU
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


def _call(predictor: Predictor, batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Run the predictor; check it returned delta_m (B, A, L) and outcome (B, 4)."""
    b = len(batch["record"])
    out = predictor(batch)
    try:
        delta, outcome = out
    except (TypeError, ValueError):
        raise ViewError(f"predictor returned {type(out).__name__}; it must return (delta_m, outcome)") from None
    delta, outcome = _to_numpy(delta), _to_numpy(outcome)
    if delta.shape != (b, *CROP_SHAPE) or outcome.shape != (b, len(OUTCOME_NAMES)):
        raise ViewError(
            f"predictor returned delta_m {delta.shape} and outcome {outcome.shape}; "
            f"expected {(b, *CROP_SHAPE)} and {(b, len(OUTCOME_NAMES))} for a batch of {b}"
        )
    return delta, outcome


def predict_measured(view, predictor: Predictor, batch_size: int = 64) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Record -> (delta_m (A, L), outcome (4,)) predicted from the measured crop and history."""
    out = {}
    for batch in view.batches(batch_size):
        delta, outcome = _call(predictor, batch)
        out.update({int(r): (d, o) for r, d, o in zip(batch["record"], delta, outcome)})
    return out


def imagine(view, cols: Mapping[str, np.ndarray], first: int, predictor: Predictor,
            grid: CropGrid) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Open-loop rollout: record -> (world height (W, W), delta_m (A, L), known (A, L), outcome (4,)).

    The imagined world starts empty. Before each valid scoop, cells the rollout has never
    seen take the measured pre-action heights (new terrain comes into view as scanned); cells
    it has seen keep their imagined heights. The predictor reads that imagined crop with a
    history of imagined events (predicted deformation and outcomes, all channels marked
    measured, as ``pbbench.models.types.imagined_event``), and its dH is written back.
    ``first`` is the record number of the episode's first scoop (row 0 of ``cols``).
    """
    world = WorldMap(grid)
    events: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
    out = {}
    for row, record in enumerate(view.records):
        i, transform = int(record) - first, cols["action_to_world"][int(record) - first]
        world.register(cols["pre_height_m"][i], cols["pre_valid"][i], transform, only_unknown=True)
        height, known = world.gather(transform)  # (A, L)
        batch = view.batch([row])
        batch["height_m"][0], batch["valid"][0] = np.where(known, height, 0.0), known
        for k, past in enumerate(view.history[row]):
            if int(past) in events:
                h, v, d, o = events[int(past)]
                batch["hist_height_m"][0, k], batch["hist_valid"][0, k] = h, v
                batch["hist_deformation_m"][0, k], batch["hist_outcome"][0, k] = d, o
                batch["hist_outcome_measured"][0, k] = True
        delta, outcome = _call(predictor, batch)
        delta = np.where(known, delta[0], 0.0)
        world.register(height + delta, known, transform)
        events[int(record)] = (np.where(known, height, 0.0), known, delta, outcome[0])
        out[int(record)] = (world.height_m.copy(), delta, known, outcome[0])
    return out


# ------------------------------------------------------------------------------ versions

RRD_MAGIC = b"RRF2"  # rerun's .rrd stream header: this magic, then the writing SDK's version as u8 major, minor, patch, meta


def rrd_version(path) -> tuple[int, int, int]:
    """(major, minor, patch) of the rerun-sdk that wrote an ``.rrd``, read from its stream header
    (rerun's crates/store/re_log_encoding/rrd.hexpat: ``RRF2`` then u8 major, minor, patch).
    Raises ViewError (one line) when the file is missing or is not a rerun recording."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            head = f.read(8)
    except OSError as e:
        raise ViewError(f"{path}: cannot read the recording ({e.strerror}); pass an .rrd written by `pbdata view --out`") from None
    if len(head) < 8 or head[:4] != RRD_MAGIC:
        raise ViewError(f"{path}: not a rerun recording (no {RRD_MAGIC.decode()} header); write one with `pbdata view --out FILE.rrd`")
    return head[4], head[5], head[6]


def viewers(version: tuple[int, int, int]) -> str:
    """The rerun viewers that open a recording written by rerun-sdk ``version``: 'rerun viewer 0.46 or 0.47'.

    A viewer opens recordings of its own minor release and of the previous one (rerun docs,
    "RRD file backwards compatibility": 0.24 opens 0.23 files), so a 0.M file opens in 0.M and 0.(M+1).
    """
    major, minor = int(version[0]), int(version[1])
    return f"rerun viewer {major}.{minor} or {major}.{minor + 1}"


def viewer_hint(version: tuple[int, int, int], path=None) -> str:
    """``viewers`` and how to get one: 'rerun viewer 0.46 or 0.47 (pip install rerun-sdk==0.46.1,
    then `rerun e.rrd`)'; the pip line installs the SDK that wrote the file, whose wheel carries the viewer."""
    exact = ".".join(str(int(v)) for v in version)
    return f"{viewers(version)} (pip install rerun-sdk=={exact}, then `rerun {path or 'FILE.rrd'}`)"


def sdk_version() -> tuple[int, int, int]:
    """(major, minor, patch) of the installed rerun-sdk, the one ``record_episode`` logs with."""
    return tuple(int(v) for v in _import_rerun().__version__.split(".")[:3])


# ------------------------------------------------------------------------------- logging


def _import_rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ViewError("rerun-sdk is not installed; install the viewer extra: pip install -e '.[viz]'") from None
    return rr


def _viewer_missing() -> str | None:
    """Why no rerun viewer window can open here, or None when one can."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    if shutil.which("rerun") is None:
        return "the `rerun` viewer executable is not on PATH"
    return None


def _check_targets(out, spawn: bool) -> tuple[Path | None, bool]:
    """Validate --out / --spawn before any work; return (out, whether to spawn)."""
    out = None if out is None else Path(out)
    if out is None and not spawn:
        raise ViewError("nothing to write to; pass --out FILE.rrd to save a recording or --spawn to open the viewer")
    if out is not None and out.suffix != ".rrd":
        raise ViewError(f"{out}: a rerun recording must end in .rrd; pass --out {out.with_suffix('.rrd')}")
    missing = _viewer_missing() if spawn else None
    if missing and out is None:
        raise ViewError(f"cannot open the rerun viewer: {missing}; pass --out FILE.rrd and open it with `rerun FILE.rrd`")
    if missing:
        warnings.warn(f"cannot open the rerun viewer: {missing}; writing {out} only", stacklevel=3)
    return out, spawn and not missing


def default_blueprint(with_model: bool):
    """Layout: 3D world (and imagined world) left; crops, outcome plots, episode facts right."""
    import rerun.blueprint as rrb

    crops = [("pre_height_m", "pre H"), ("post_height_m", "post H"), ("delta_h_m", "ΔH measured"), ("valid", "valid")]
    if with_model:
        crops += [("delta_h_predicted_m", "ΔH predicted"), ("delta_h_imagined_m", "ΔH imagined")]
    worlds = [rrb.Spatial3DView(origin="world", name="world height map")]
    if with_model:
        worlds.append(rrb.Spatial3DView(origin="imagined", name="imagined rollout",
                                        contents=["$origin/**", "/world/action", "/world/footprint"]))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*worlds, rrb.TextLogView(origin="events", name="failures"),
                         row_shares=[4] * len(worlds) + [1]),
            rrb.Vertical(
                rrb.Grid(*(rrb.Spatial2DView(origin=f"local/{n}", name=t) for n, t in crops), grid_columns=3),
                rrb.Grid(*(rrb.TimeSeriesView(origin=f"outcome/{n}", name=t) for n, t in zip(OUTCOME_NAMES, OUTCOME_LABELS)),
                         grid_columns=2),
                rrb.TextDocumentView(origin="meta", name="episode"),
                row_shares=[3, 3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _log_static(rec, rr, store, meta: Mapping[str, Any], n: int, scales: Mapping[str, float], with_model: bool) -> None:
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("local/valid", rr.AnnotationContext([rr.AnnotationInfo(i, label, color) for i, label, color in VALID_CLASSES]),
            static=True)
    kinds = ("measured", "predicted", "imagined") if with_model else ("measured",)
    for name, label in zip(OUTCOME_NAMES, OUTCOME_LABELS):
        for kind in kinds:
            style = dict(names=f"{label} {kind}", colors=SERIES_RGB[kind])
            rec.log(f"outcome/{name}/{kind}", rr.SeriesLines(**style), rr.SeriesPoints(**style, marker_sizes=3.0),
                    static=True)
    facts = {k: (v.item() if hasattr(v, "item") else v) for k, v in meta.items()}
    facts.update(scoop_count=n, store=str(store.path), content_hash=store.content_hash,
                 generator=store.meta.get("generator", ""))
    rec.log("meta", rr.AnyValues(**facts), static=True)
    rows = "\n".join(f"| {k} | {v} |" for k, v in facts.items())
    doc = (f"| episode | |\n|---|---|\n{rows}\n\nColours: height {scales['height_lo_m']:.2f} .. "
           f"{scales['height_hi_m']:.2f} m (viridis); ΔH ±{scales['delta_scale_m']:.2f} m, "
           "blue removal, orange deposition.")
    rec.log("meta", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True)


def _log_outcome(rec, rr, kind: str, outcome: np.ndarray, measured: np.ndarray) -> None:
    """One Scalars per measured, finite channel; NaN and unmeasured channels are skipped."""
    for name, value, ok in zip(OUTCOME_NAMES, outcome, measured):
        if ok and np.isfinite(value):
            rec.log(f"outcome/{name}/{kind}", rr.Scalars(float(value)))


def _log_terrain(rec, rr, path: str, height_m: np.ndarray, grid: CropGrid, scales) -> None:
    vertices, triangles = terrain_mesh(height_m, grid)
    colors = height_rgba(vertices[:, 2], scales["height_lo_m"], scales["height_hi_m"])
    rec.log(path, rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_colors=colors))


def _log_action(rec, rr, world: WorldMap, transform: np.ndarray, action: np.ndarray, width_m: float) -> None:
    """Arrow of the executed travel plus plunge depth at the entry, and the draped footprint."""
    travel, depth, speed, curl = (float(action[j]) for j in (2, 3, 4, 5))
    h = float(transform[2])
    entry_z, known = world.height_at(np.asarray(transform[:2], float))
    z0 = float(entry_z) if known else float(np.nanmean(world.height_m)) if np.isfinite(world.height_m).any() else 0.0
    origin = np.array([transform[0], transform[1], z0 + ARROW_LIFT_M])
    rec.log("world/action", rr.Arrows3D(
        origins=[origin, origin],
        vectors=[[travel * np.cos(h), travel * np.sin(h), 0.0], [0.0, 0.0, -depth - ARROW_LIFT_M]],
        colors=[(220, 20, 60), (120, 120, 120)],
        labels=[f"travel {travel:.2f} m, {speed:.2f} m/s, curl {curl:.0f}°", f"depth {depth:.2f} m"],
    ))
    u, v = footprint_uv_m(travel, width_m)
    xy = frame_to_world_xy_m(transform, u, v)  # (P, 2)
    z, known = world.height_at(xy)
    z = np.where(known, z, z0) + DRAPE_LIFT_M
    rec.log("world/footprint", rr.LineStrips3D([np.column_stack([xy, z])], colors=[(220, 20, 60)], radii=0.03))


def _log_scoop(rec, rr, i: int, cols, world: WorldMap, scales, width_m: float) -> None:
    """Measured entities of scoop row i; registers its pre and post crops into ``world``."""
    pre, post = cols["pre_height_m"][i], cols["post_height_m"][i]
    pre_ok, post_ok = cols["pre_valid"][i], cols["post_valid"][i]
    transform = cols["action_to_world"][i]
    lo, hi = scales["height_lo_m"], scales["height_hi_m"]
    rec.log("local/pre_height_m", rr.Image(crop_image(height_rgba(np.where(pre_ok, pre, np.nan), lo, hi))))
    rec.log("local/post_height_m", rr.Image(crop_image(height_rgba(np.where(post_ok, post, np.nan), lo, hi))))
    rec.log("local/delta_h_m", rr.Image(crop_image(delta_rgba(post - pre, pre_ok & post_ok, scales["delta_scale_m"]))))
    rec.log("local/valid", rr.SegmentationImage(crop_image(pre_ok.astype(np.uint8) + 2 * post_ok.astype(np.uint8))))
    world.register(pre, pre_ok, transform)
    _log_action(rec, rr, world, transform, cols["action"][i], width_m)
    world.register(post, post_ok, transform)
    _log_terrain(rec, rr, "world/terrain", world.height_m, world.grid, scales)
    if cols["valid"][i]:
        _log_outcome(rec, rr, "measured", cols["outcome"][i], cols["outcome_measured"][i])
    else:
        reason = cols["failure_reason"][i] or "unknown"
        rec.log("events", rr.TextLog(f"scoop {cols['scoop_index'][i]} invalid: {reason}; outcomes not measured, "
                                     "excluded from targets", level=rr.TextLogLevel.WARN))


def _log_model(rec, rr, i: int, cols, predicted, imagined, grid: CropGrid, scales) -> None:
    scale = scales["delta_scale_m"]
    all4 = np.ones(len(OUTCOME_NAMES), bool)
    if predicted is not None:
        delta, outcome = predicted
        rec.log("local/delta_h_predicted_m", rr.Image(crop_image(delta_rgba(delta, cols["pre_valid"][i], scale))))
        _log_outcome(rec, rr, "predicted", outcome, all4)
    if imagined is not None:
        height, delta, known, outcome = imagined
        rec.log("local/delta_h_imagined_m", rr.Image(crop_image(delta_rgba(delta, known, scale))))
        _log_terrain(rec, rr, "imagined/terrain", height, grid, scales)
        _log_outcome(rec, rr, "imagined", outcome, all4)


def record_episode(store, episode: int, out: Path | None, spawn: bool = False, predictor: Predictor | None = None,
                   *, window: str = "recent", k: int = 3) -> Path | None:
    """Log one episode to a rerun recording; return the ``.rrd`` path written, or None.

    store: an open ``pbdata.store.Store`` or its path. episode: an ``episode_id`` of the
    store. out: ``.rrd`` file to write (parents are created). spawn: also stream to a new
    viewer window; without a display this only warns when ``out`` is given.
    predictor: optional (see ``Predictor``); adds predicted dH and outcomes beside the
    measured ones and an imagined rollout. It receives ``pbdata.dataset.TransitionView``
    batches of the episode's valid scoops with history ``window`` and budget ``k`` (pass
    the ones the model was trained with).
    Raises ViewError / StoreError (one line naming the thing and the fix) on bad input.
    """
    store = _open(store)
    records = episode_records(store, int(episode))
    out, spawn = _check_targets(out, spawn)
    rr = _import_rerun()
    cols, meta = _read_episode(store, records)
    grid, scales, first = store.grid, _scales(cols), int(records[0])
    predicted, imagined = {}, {}
    if predictor is not None:
        view = TransitionView(store, records, window=window, k=k)
        predicted = predict_measured(view, predictor)
        imagined = imagine(view, cols, first, predictor, grid)

    rec = rr.RecordingStream(APP_ID, recording_id=f"{store.content_hash[:16]}-episode{int(episode)}")
    sinks = []
    if spawn:
        rec.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(out))
    rec.set_sinks(*sinks, default_blueprint=default_blueprint(predictor is not None))
    try:
        _log_static(rec, rr, store, meta, len(records), scales, predictor is not None)
        world, width = WorldMap(grid), bucket_width_m(store.config)
        for i, record in enumerate(records):
            rec.set_time(TIMELINE, sequence=int(cols["scoop_index"][i]))
            if i == 0:
                rec.log("events", rr.TextLog(f"episode {int(episode)}: {len(records)} scoops, "
                                             f"{int((~cols['valid']).sum())} invalid", level=rr.TextLogLevel.INFO))
            _log_scoop(rec, rr, i, cols, world, scales, width)
            if predictor is not None:
                _log_model(rec, rr, i, cols, predicted.get(int(record)), imagined.get(int(record)), grid, scales)
    finally:
        rec.flush()
        rec.disconnect()
    return out
