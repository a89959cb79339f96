"""``pbdata import-scans``: a scan folder (manifest + pre/post scans) into a transition store.

One unit of the resumable ``pbdata.generate.Plan`` is one segment (one episode, SPEC §3): its
rows are read, gridded and cropped in a worker and committed whole, so an interrupted import
continues with ``--resume`` and writes the same bytes as an uninterrupted one.

Frames. Scans and entries are in one site frame (metres, z up). Each segment gets a world map of
30 x 30 m whose origin (``world_origin_m``, x and y on the 0.25 m grid, z = 0) centres the
bounding box of the segment's entries; records hold world-frame transforms and absolute heights
(site z). A segment whose entries spread over more than the map loses crop samples off its edge.

Per record (schema fields): pre/post crops and masks, ``outcome`` = [logged bucket volume, F, q,
R] with F, q, R NaN and ``outcome_measured`` False unless the manifest has those columns,
``valid``/``failure_reason``, ``split``, ``collection`` = the segment's acquisition date,
``scenario`` = "scans", ``scene_seed`` = ``episode_id``. ``action`` carries the heading, the
entry and the logged travel/depth/speed/curl where the manifest has them, else 0 (not logged;
the real-data interface reads no planned-action parameters, paper App. D). A record that could
not be read carries zeros in ``action`` and ``action_to_world`` where its values were unreadable
and is never a target or a history event.

Per-record metadata in ``hidden/`` (numeric; ``scan_metadata`` joins it with the rest):
``manifest_row`` (-1 for a placeholder of a scoop the manifest lacks), ``world_origin_m`` (3,),
``{pre,post}_point_count`` (-1 when not read), ``{pre,post}_outlier_count``, ``icp_status``
(0 off, 1 aligned, 2 rejected), ``icp_residual_m``, ``icp_residual_before_m``,
``icp_transform_m`` (4, 4), ``scan_net_volume_m3`` (pre - post over the crop). The manifest's
rows, every column as text, are in the store's config (``config["manifest"]["rows"]``).

Failure reasons (``failure_reason`` of an invalid record): ``missing_{pre,post}_scan``,
``unreadable_{pre,post}_scan``, ``empty_{pre,post}_scan``, ``units_{pre,post}_scan``,
``{pre,post}_scan_misses_crop``, ``bad_manifest_value``, ``no_manifest_row`` (a scoop index the
manifest skips), or the manifest's own ``failure_reason``. Rows not placed in any segment
(``no_segment_id``, ``bad_scoop_index``, ``duplicate_scoop``) are listed in
``config["manifest"]["unplaced"]``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pbdata import generate
from pbdata.config import Config
from pbdata.loaders.scans import grid as G
from pbdata.loaders.scans import icp as I
from pbdata.loaders.scans.errors import ScanError
from pbdata.loaders.scans.formats import UNIT_SCALE_M, read_points
from pbdata.loaders.scans.manifest import SPLIT_NAMES, Manifest, ManifestRow, read_manifest
from pbdata.schema import CROP_SHAPE, CropGrid, Episode, Record
from pbdata.splits import segment_split

GENERATOR = "scans"
SCENARIO = "scans"
PAPER_SPLIT_SEGMENTS = (32, 8, 20)  # train / dev / held-out segments of the paper's real data (Sec. 5.6.2)
HIDDEN_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "manifest_row": ("int64", ()),
    "world_origin_m": ("float64", (3,)),
    "pre_point_count": ("int64", ()),
    "post_point_count": ("int64", ()),
    "pre_outlier_count": ("int64", ()),
    "post_outlier_count": ("int64", ()),
    "icp_status": ("int64", ()),
    "icp_residual_m": ("float64", ()),
    "icp_residual_before_m": ("float64", ()),
    "icp_transform_m": ("float64", (4, 4)),
    "scan_net_volume_m3": ("float64", ()),
}
_LOGGED_ACTION = ("travel_m", "depth_m", "speed_mps", "curl_deg")
_MEASURED = ("peak_force_kn", "boundary_flow_m3", "failure_volume_m3")


@dataclasses.dataclass(frozen=True)
class ImportConfig(Config):
    """Everything that decides an import's records besides the folder; stored in the store's config."""

    grid: G.GridConfig = dataclasses.field(default_factory=G.GridConfig)
    """Points to cell heights: statistic, support, outlier rule."""
    icp: I.IcpConfig = dataclasses.field(default_factory=I.IcpConfig)
    """Optional post-to-pre refinement outside the dig footprint."""
    source: str = "real"
    """``source`` of every record (e.g. real-site-a)."""
    split_seed: int = 0
    """Seed of the segment split (a manifest ``split`` column fixes it instead)."""
    split_segments: tuple[int, int, int] = PAPER_SPLIT_SEGMENTS
    """Relative train / dev / heldout shares, in segments (paper: 32 / 8 / 20)."""

    def __post_init__(self) -> None:
        if not self.source or not re.fullmatch(r"[\w.\-]+", self.source):
            raise ValueError(f"source must be a non-empty label of letters, digits, '.', '-', '_', got {self.source!r}")
        if int(self.split_seed) != self.split_seed or self.split_seed < 0:
            raise ValueError(f"split_seed must be an integer >= 0, got {self.split_seed!r}")
        shares = tuple(self.split_segments)
        if len(shares) != 3 or any(s < 0 for s in shares) or sum(shares) <= 0:
            raise ValueError(f"split_segments must be three shares >= 0 (train, dev, heldout), got {shares!r}")


@dataclasses.dataclass
class Segment:
    """One continuous segment of the manifest: rows by scoop index, its world origin and split."""

    segment_id: str
    episode_id: int
    rows: dict[int, ManifestRow]
    origin_m: tuple[float, float, float]
    split: str
    date: str

    @property
    def scoop_count(self) -> int:
        return max(self.rows)


def _natural_key(text: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text))


def _origin(rows: list[ManifestRow], grid: CropGrid) -> tuple[float, float, float]:
    """World-map origin centring the segment's entries, on the cell grid."""
    xs = [r.numbers["entry_x_m"] for r in rows if math.isfinite(r.numbers["entry_x_m"])]
    ys = [r.numbers["entry_y_m"] for r in rows if math.isfinite(r.numbers["entry_y_m"])]
    if not xs or not ys:
        return (0.0, 0.0, 0.0)
    half, cell = grid.world_size_m / 2, grid.world_cell_m
    cx, cy = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
    return (round((cx - half) / cell) * cell, round((cy - half) / cell) * cell, 0.0)


def assign_splits(segment_ids: list[str], scoop_counts: list[int], cfg: ImportConfig) -> list[str]:
    """Split of each segment, drawn by ``cfg.split_seed``: ``pbdata.splits.segment_split`` over whole
    segments with the ``split_segments`` shares (its "test" is called "heldout" here)."""
    shares = np.asarray(cfg.split_segments, np.float64) / sum(cfg.split_segments)
    fractions = {n: float(s) for n, s in zip(("train", "dev", "test"), shares) if s > 0}
    fractions[next(iter(fractions))] += 1.0 - sum(fractions.values())  # exact sum of 1 after rounding
    index = pd.DataFrame({"source": cfg.source, "scenario": SCENARIO,
                          "scene_seed": np.repeat(np.arange(len(segment_ids)), scoop_counts)})
    per_record = segment_split(index, seed=cfg.split_seed, fractions=fractions)
    first = np.concatenate([[0], np.cumsum(scoop_counts)[:-1]]).astype(int)
    return ["heldout" if per_record[i] == "test" else str(per_record[i]) for i in first]


def segments(manifest: Manifest, cfg: ImportConfig, grid: CropGrid = G.DEFAULT_GRID) -> list[Segment]:
    """The manifest's placed rows grouped into segments, ordered by segment id (natural order)."""
    by_id: dict[str, dict[int, ManifestRow]] = {}
    for row in manifest.rows:
        if not row.unplaced:
            by_id.setdefault(row.segment_id, {})[row.scoop_index] = row
    if not by_id:
        raise ScanError(f"{manifest.path}: no row can be placed (every row lacks a segment id or a scoop index >= 1)")
    ids = sorted(by_id, key=_natural_key)
    counts = [max(by_id[s]) for s in ids]
    if "split" in manifest.columns:
        splits = [next(iter(by_id[s].values())).values["split"] for s in ids]
    else:
        splits = assign_splits(ids, counts, cfg)
    out = []
    for e, s in enumerate(ids):
        rows = dict(sorted(by_id[s].items()))
        first = next(iter(rows.values()))
        out.append(Segment(s, e, rows, _origin(list(rows.values()), grid), splits[e],
                           first.values.get("acquisition_date", "")[:10]))
    return out


# ------------------------------------------------------------------------------------------- one scan
def _unit_suspect(xyz_m: np.ndarray) -> str | None:
    """Which axis looks like millimetres (after the declared scaling), as a phrase, or None.

    Rule (documented in docs/scans.md): robust spans s = p99 - p1 per axis; all of x, y over
    1,000 m (a pile scan spans tens of metres); z over 50 m and over 20 x the larger horizontal span;
    or x (y) over 1,000 m and over 100 x the other."""
    if len(xyz_m) < 10:
        return None
    lo, hi = np.percentile(xyz_m, [1, 99], axis=0)
    sx, sy, sz = hi - lo
    if min(sx, sy) > 1000:
        return f"x and y span {sx:,.0f} and {sy:,.0f} m"
    if sz > 50 and sz > 20 * max(sx, sy):
        return f"column z spans {sz:,.0f} while x and y span {sx:,.1f} and {sy:,.1f} m"
    for name, a, b in (("x", sx, sy), ("y", sy, sx)):
        if a > 1000 and a > 100 * b:
            return f"column {name} spans {a:,.0f} while the other horizontal axis spans {b:,.1f} m"
    return None


def _read_scan(manifest: Manifest, row: ManifestRow, which: str) -> tuple[np.ndarray | None, str, str]:
    """(points in site metres (P, 3) or None, reason code, message) of one of a row's scans."""
    text = row.values.get(f"{which}_scan", "")
    path = manifest.scan_path(text)
    if path is None or not path.is_file():
        return None, f"missing_{which}_scan", f"{row.where}: {which} scan {text or '(empty)'!s} not found"
    try:
        cloud = read_points(path)
    except ScanError as e:
        return None, f"unreadable_{which}_scan", f"{row.where}: {which} scan unreadable: {e}"
    declared = cloud.units
    if row.units is not None:
        conflict = [u for u in declared if u is not None and u != row.units]
        if conflict:
            return None, f"units_{which}_scan", (f"{row.where}: {which} scan {text} declares {conflict[0]} but the "
                                                 f"manifest says units = {row.units}; make them agree")
        declared = (row.units,) * 3
    scale = np.array([UNIT_SCALE_M[u or "m"] for u in declared])
    xyz = cloud.xyz * scale
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if len(xyz) == 0:
        return None, f"empty_{which}_scan", f"{row.where}: {which} scan {text} holds no points"
    suspect = _unit_suspect(xyz)
    if suspect:
        return None, f"units_{which}_scan", (f"{row.where}: {which} scan {text}: {suspect}, which looks like "
                                             "millimetres; declare the units (manifest column units = mm, or a header "
                                             "column z_mm) or convert the file to metres")
    return xyz, "", ""


# ----------------------------------------------------------------------------------------- one record
def _empty_hidden(row: ManifestRow | None, seg: Segment) -> dict[str, Any]:
    return {"manifest_row": np.int64(-1 if row is None else row.row), "world_origin_m": np.asarray(seg.origin_m),
            "pre_point_count": np.int64(-1), "post_point_count": np.int64(-1), "pre_outlier_count": np.int64(0),
            "post_outlier_count": np.int64(0), "icp_status": np.int64(0), "icp_residual_m": np.float64(np.nan),
            "icp_residual_before_m": np.float64(np.nan), "icp_transform_m": np.eye(4),
            "scan_net_volume_m3": np.float64(np.nan)}


def _values(seg: Segment, t: int, cfg: ImportConfig, row: ManifestRow | None, reason: str) -> dict[str, Any]:
    """Schema values of one record, crops empty (NaN, invalid) until filled."""
    num = row.numbers if row is not None else {}

    def get(col: str, default: float = 0.0) -> float:
        v = num.get(col, math.nan)
        return v if math.isfinite(v) else default

    ex, ey, h = get("entry_x_m") - seg.origin_m[0], get("entry_y_m") - seg.origin_m[1], get("heading_rad")
    if not (math.isfinite(num.get("entry_x_m", math.nan)) and math.isfinite(num.get("entry_y_m", math.nan))):
        ex = ey = 0.0
    outcome = np.array([num.get("bucket_volume_m3", math.nan)] + [num.get(c, math.nan) for c in _MEASURED],
                       np.float32)
    nan = np.full(CROP_SHAPE, np.nan, np.float32)
    return {
        "episode_id": seg.episode_id, "scoop_index": t, "source": cfg.source, "scenario": SCENARIO,
        "scene_seed": seg.episode_id, "material_group": int(get("material_group")), "collection": seg.date,
        "matched_group": -1, "pre_height_m": nan, "post_height_m": nan.copy(),
        "pre_valid": np.zeros(CROP_SHAPE, bool), "post_valid": np.zeros(CROP_SHAPE, bool),
        "action_to_world": np.array([ex, ey, h]),
        "action": np.array([math.sin(h), math.cos(h), *(get(c) for c in _LOGGED_ACTION), ex, ey], np.float32),
        "outcome": outcome, "outcome_measured": np.isfinite(outcome),
        "valid": not reason, "failure_reason": reason, "split": seg.split,
    }


def _scoop(manifest: Manifest, seg: Segment, t: int, cfg: ImportConfig, grid: CropGrid,
           messages: list[str]) -> Record:
    """The record of scoop ``t`` of ``seg`` (module docstring); problems go to ``messages``."""
    row = seg.rows.get(t)
    if row is None:
        messages.append(f"segment {seg.segment_id}, scoop {t}: no manifest row; kept as an invalid placeholder")
        return Record(_values(seg, t, cfg, None, "no_manifest_row"), _empty_hidden(None, seg))
    problems = list(row.problems)
    hidden = _empty_hidden(row, seg)
    origin = np.asarray(seg.origin_m)
    clouds = {}
    for which in ("pre", "post"):
        xyz, code, msg = _read_scan(manifest, row, which)
        if code:
            problems.append((code, msg))
        else:
            clouds[which] = xyz - origin
    values = _values(seg, t, cfg, row, problems[0][0] if problems else "")
    ex, ey, h = values["action_to_world"]
    grids: dict[str, G.WorldGrid] = {}
    if "pre" in clouds:
        grids["pre"] = G.grid_points(clouds["pre"], cfg.grid, grid)
    if "post" in clouds and cfg.icp.enabled and "pre" in grids:
        rng = np.random.default_rng([seg.episode_id, t])
        res = I.align(clouds["pre"], clouds["post"], cfg.icp, rng, cfg.grid, grid, pre_grid=grids["pre"])
        hidden |= {"icp_status": np.int64(res.status), "icp_residual_m": np.float64(res.residual_m),
                   "icp_residual_before_m": np.float64(res.residual_before_m), "icp_transform_m": res.transform}
        if res.status == 2:
            messages.append(f"{row.where}: ICP rejected ({res.pair_count} stable pairs); post scan kept as registered")
        clouds["post"] = I.apply(res.transform, clouds["post"])
    if "post" in clouds:
        grids["post"] = G.grid_points(clouds["post"], cfg.grid, grid)
    can_crop = all(math.isfinite(row.numbers[c]) for c in ("entry_x_m", "entry_y_m", "heading_rad"))
    for which, g in grids.items():
        hidden[f"{which}_point_count"] = np.int64(g.point_count)
        hidden[f"{which}_outlier_count"] = np.int64(g.outlier_count)
        if not can_crop:
            continue
        height, valid = G.crop(g, ex, ey, h, grid)
        values[f"{which}_height_m"], values[f"{which}_valid"] = height, valid
        if not valid.any():
            problems.append((f"{which}_scan_misses_crop", f"{row.where}: {which} scan has no point within the 5 x 5 m "
                             f"crop at entry ({row.numbers['entry_x_m']:.2f}, {row.numbers['entry_y_m']:.2f}); check "
                             "entry_x_m / entry_y_m and that scans and entries share one site frame"))
    if problems:
        values["valid"], values["failure_reason"] = False, problems[0][0]
        messages.extend(m for _, m in problems)
    hidden["scan_net_volume_m3"] = np.float64(G.net_volume_m3(values["pre_height_m"], values["post_height_m"], grid))
    return Record(values, hidden)


# ---------------------------------------------------------------------------------------------- plan
def plan(folder: str | Path, cfg: ImportConfig = ImportConfig(), grid: CropGrid = G.DEFAULT_GRID):
    """The import of ``folder`` as a resumable ``pbdata.generate.Plan`` (one unit per segment)."""
    manifest = read_manifest(folder)
    segs = segments(manifest, cfg, grid)
    files = {}
    for row in manifest.rows:
        for which in ("pre", "post"):
            text = row.values.get(f"{which}_scan", "")
            p = manifest.scan_path(text)
            files[text] = p.stat().st_size if p is not None and p.is_file() else -1
    config = {
        "import": cfg.to_dict(),
        "manifest": {"path": str(manifest.path.resolve()), "columns": manifest.columns,
                     "rows": [r.values for r in manifest.rows],
                     "unplaced": [{"row": r.row, "reason": r.unplaced} for r in manifest.rows if r.unplaced],
                     "file_bytes": files},
        "segments": [{"segment_id": s.segment_id, "episode_id": s.episode_id, "split": s.split,
                      "acquisition_date": s.date, "world_origin_m": list(s.origin_m), "scoops": s.scoop_count}
                     for s in segs],
    }

    def make_unit(u: int) -> list[Episode]:
        seg, messages = segs[u], []
        records = [_scoop(manifest, seg, t, cfg, grid, messages) for t in range(1, seg.scoop_count + 1)]
        for m in messages:
            print(f"pbdata: {m}", file=sys.stderr, flush=True)
        return [Episode(records)]

    return generate.Plan(generator=GENERATOR, config=config, unit_count=len(segs), make_unit=make_unit,
                         hidden_fields=HIDDEN_FIELDS, optional_fields=("split",), batch_units=8,
                         record_count=sum(s.scoop_count for s in segs))


def import_scans(folder: str | Path, out: str | Path, cfg: ImportConfig = ImportConfig(), mode: str = "create",
                 progress: bool = True, workers: int | None = None):
    """Import a scan folder into the store ``out`` (mode: create | resume | overwrite); return the open store."""
    return generate.run(plan(folder, cfg), out, mode=mode, progress=progress, workers=workers)


# ------------------------------------------------------------------------------------------- reading
def scan_metadata(store) -> pd.DataFrame:
    """One row per record: the index fields, the hidden scan metadata and every manifest column.

    Manifest columns keep their names (``acquisition_date``, ``segment_id``, extra columns); a
    placeholder record (``manifest_row`` -1) has them empty."""
    if store.meta.get("generator") != GENERATOR:
        raise ScanError(f"{store.path}: not a store of `pbdata import-scans` (generator {store.meta.get('generator')})")
    df = store.index()
    for name, (_, shape) in HIDDEN_FIELDS.items():
        a = store.read_hidden(name)
        if shape == ():
            df[name] = a
        elif name == "world_origin_m":
            df["world_origin_x_m"], df["world_origin_y_m"], df["world_origin_z_m"] = a.T
    rows = store.config["manifest"]["rows"]
    columns = store.config["manifest"]["columns"]
    mrow = df["manifest_row"].to_numpy()
    for col in columns:
        key = col if col not in df else f"manifest_{col}"
        df[key] = [rows[r].get(col, "") if r >= 0 else "" for r in mrow]
    return df


def summary(store) -> str:
    """One line: rows, segments, valid/invalid by reason, rows not placed, splits, content hash."""
    idx = store.index()
    valid = idx["valid"].astype(bool)
    bad = Counter(idx.loc[~valid, "failure_reason"])
    unplaced = Counter(u["reason"] for u in store.config["manifest"]["unplaced"])
    segs = store.config["segments"]
    by_split = Counter(s["split"] for s in segs)
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(bad.items())) or "none"
    skipped = (f"; {sum(unplaced.values())} rows not placed ({', '.join(f'{k} {v}' for k, v in sorted(unplaced.items()))})"
               if unplaced else "")
    splits = " / ".join(f"{by_split.get(n, 0)} {n}" for n in SPLIT_NAMES)
    return (f"{store.path}: {store.n_records} records in {store.n_episodes} segments: {int(valid.sum())} valid, "
            f"{int((~valid).sum())} invalid ({reasons}){skipped}; segments {splits}; hash {store.content_hash[:16]}")
