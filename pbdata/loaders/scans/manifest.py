"""``manifest.csv``: one row per scoop of a scan folder (docs/scans.md).

A manifest that cannot be read as a whole (no file, a missing or misspelt required column, a
column in other units than its name says, a split that is not train/dev/heldout) raises one
ScanError naming the column and the fix, before anything is written. A row with a bad value is
kept: it becomes an invalid record with its reason (``bad_manifest_value``), or, where it cannot
be placed in a segment at all (no segment id, a scoop index that is not an integer >= 1, a second
row for the same scoop), it is counted as not placed with its reason.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import difflib
import math
import re
from pathlib import Path

from pbdata.loaders.scans.errors import ScanError
from pbdata.loaders.scans.formats import canonical_unit

MANIFEST = "manifest.csv"
REQUIRED_COLUMNS = ("segment_id", "scoop_index", "pre_scan", "post_scan", "bucket_volume_m3", "acquisition_date",
                    "entry_x_m", "entry_y_m", "heading_rad")
OPTIONAL_COLUMNS = {
    "units": "length unit of both scans' coordinates (m, cm, mm, ft, us-ft); overrides the files' own notes",
    "split": "fixed split of the segment: train, dev or heldout (the same on every row of a segment)",
    "failure_reason": "non-empty: the scoop failed in the field (e.g. manual_interruption); kept invalid",
    "material_group": "material label, reference density in kg/m3 as an integer (default 0: unknown)",
    "travel_m": "logged bucket travel [m] (default 0: not logged)",
    "depth_m": "logged cut depth [m] (default 0: not logged)",
    "speed_mps": "logged bucket speed [m/s] (default 0: not logged)",
    "curl_deg": "logged curl angle [deg] (default 0: not logged)",
    "peak_force_kn": "measured peak force [kN] (default: not measured, NaN)",
    "boundary_flow_m3": "measured boundary flow [m3] (default: not measured, NaN)",
    "failure_volume_m3": "measured failure volume [m3] (default: not measured, NaN)",
}
SPLIT_NAMES = ("train", "dev", "heldout")
_SPLIT_ALIASES = {"train": "train", "training": "train", "dev": "dev", "val": "dev", "validation": "dev",
                  "heldout": "heldout", "held-out": "heldout", "held_out": "heldout", "test": "heldout"}
_UNIT_SUFFIX = re.compile(r"^(.*)_(m|mm|cm|km|ft|in|l|litre|liter|litres|liters|m3|mm3|cm3|deg|rad|kn|n)$")
_FIX = {("m", "mm"): "divide by 1000", ("m", "cm"): "divide by 100", ("m", "km"): "multiply by 1000",
        ("m", "ft"): "multiply by 0.3048", ("m3", "l"): "divide by 1000", ("m3", "litre"): "divide by 1000",
        ("m3", "liter"): "divide by 1000", ("m3", "litres"): "divide by 1000", ("m3", "liters"): "divide by 1000",
        ("rad", "deg"): "multiply by pi / 180"}
BUCKET_LIMIT_M3 = 100.0  # no excavator bucket holds more: a larger logged volume is in litres or dm3


@dataclasses.dataclass
class ManifestRow:
    """One parsed row; ``values`` keeps every column as text (extra columns are metadata)."""

    row: int
    """0-based data row of the manifest (line ``row + 2`` of the file)."""
    values: dict[str, str]
    """Column -> text, stripped."""
    segment_id: str
    scoop_index: int | None
    """None when the row cannot be placed (see ``unplaced``)."""
    numbers: dict[str, float]
    """Parsed numeric columns (NaN where empty or unreadable)."""
    units: str | None
    """Declared unit of the scans, None when the manifest gives none."""
    problems: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    """(reason code, one-line message) of bad values; the first one makes the record invalid."""
    unplaced: str = ""
    """Reason the row is not placed in a segment ("" when placed)."""

    @property
    def where(self) -> str:
        return f"row {self.row + 1} (segment {self.segment_id or '?'}, scoop {self.values.get('scoop_index', '?')})"


@dataclasses.dataclass
class Manifest:
    """A scan folder's manifest: rows in file order and the folder scan paths are relative to."""

    path: Path
    columns: list[str]
    rows: list[ManifestRow]

    @property
    def folder(self) -> Path:
        return self.path.parent

    def scan_path(self, text: str) -> Path | None:
        """Absolute path of a scan column's value (relative to the manifest's folder); None if empty."""
        if not text:
            return None
        p = Path(text).expanduser()
        return p if p.is_absolute() else self.folder / p


def _column_problem(missing: str, present: list[str]) -> str:
    """The one-line fix for a required column that is absent."""
    stem = _UNIT_SUFFIX.match(missing)
    for col in present:
        m = _UNIT_SUFFIX.match(col.lower())
        if stem and m and m.group(1) == stem.group(1) and m.group(2) != stem.group(2):
            fix = _FIX.get((stem.group(2), m.group(2)), f"convert {m.group(2)} to {stem.group(2)}")
            return (f"column '{col}' is in {m.group(2)}; the manifest needs '{missing}' in {stem.group(2)} "
                    f"({fix}) under that name")
    close = difflib.get_close_matches(missing, present, n=1, cutoff=0.75)
    if close:
        return f"missing column '{missing}' (found '{close[0]}': rename it to '{missing}')"
    return f"missing column '{missing}'; add it (required: {', '.join(REQUIRED_COLUMNS)}; see docs/scans.md)"


def _number(row: ManifestRow, col: str, required: bool) -> float:
    text = row.values.get(col, "")
    if text == "":
        if required:
            row.problems.append(("bad_manifest_value", f"{row.where}: '{col}' is empty; give a number"))
        return math.nan
    try:
        value = float(text)
    except ValueError:
        row.problems.append(("bad_manifest_value", f"{row.where}: '{col}' = {text!r} is not a number"))
        return math.nan
    if not math.isfinite(value):
        row.problems.append(("bad_manifest_value", f"{row.where}: '{col}' = {text!r} is not finite"))
        return math.nan
    return value


def _parse_row(i: int, values: dict[str, str]) -> ManifestRow:
    row = ManifestRow(i, values, values.get("segment_id", ""), None, {}, None)
    text = values.get("scoop_index", "")
    try:
        index = float(text)
        if index != int(index) or index < 1:
            raise ValueError
        row.scoop_index = int(index)
    except ValueError:
        row.unplaced = "bad_scoop_index"
    if not row.segment_id:
        row.unplaced = "no_segment_id"
    for col in ("entry_x_m", "entry_y_m", "heading_rad"):
        row.numbers[col] = _number(row, col, required=True)
    h = row.numbers["heading_rad"]
    if math.isfinite(h) and abs(h) > 2 * math.pi + 1e-6:
        row.problems.append(("bad_manifest_value", f"{row.where}: heading_rad = {h:g} lies outside [-2 pi, 2 pi]; "
                             "it looks like degrees: give radians (multiply by pi / 180)"))
        row.numbers["heading_rad"] = math.nan
    v = row.numbers["bucket_volume_m3"] = _number(row, "bucket_volume_m3", required=False)
    if math.isfinite(v) and not 0 <= v <= BUCKET_LIMIT_M3:
        hint = "it looks like litres: give m3 (divide by 1000)" if v > 0 else "a volume cannot be negative"
        row.problems.append(("bad_manifest_value", f"{row.where}: bucket_volume_m3 = {v:g}; {hint}"))
        row.numbers["bucket_volume_m3"] = math.nan
    for col in ("travel_m", "depth_m", "speed_mps", "curl_deg", "peak_force_kn", "boundary_flow_m3",
                "failure_volume_m3", "material_group"):
        if col in values:
            row.numbers[col] = _number(row, col, required=False)
    date = values.get("acquisition_date", "")
    try:
        datetime.date.fromisoformat(date[:10])
    except ValueError:
        row.problems.append(("bad_manifest_value", f"{row.where}: acquisition_date = {date!r} is not an ISO date "
                             "(YYYY-MM-DD)"))
    if values.get("units"):
        row.units = canonical_unit(values["units"])
        if row.units is None:
            row.problems.append(("bad_manifest_value", f"{row.where}: units = {values['units']!r} is not one of "
                                 "m, cm, mm, ft, us-ft"))
    if values.get("failure_reason"):
        row.problems.insert(0, (values["failure_reason"], f"{row.where}: logged as failed "
                                f"({values['failure_reason']})"))
    return row


def read_manifest(folder: str | Path) -> Manifest:
    """Parse ``folder/manifest.csv`` (or a manifest file given directly); raise ScanError on column problems."""
    folder = Path(folder)
    path = folder if folder.is_file() else folder / MANIFEST
    if not path.is_file():
        raise ScanError(f"{path}: no manifest; write {MANIFEST} with columns {', '.join(REQUIRED_COLUMNS)} "
                        "(docs/scans.md)")
    with open(path, newline="", encoding="utf-8-sig") as f:
        lines = [line for line in f if line.strip() and not line.lstrip().startswith("#")]
    reader = csv.reader(lines)
    header = [c.strip() for c in next(reader, [])]
    if not header:
        raise ScanError(f"{path}: empty manifest; write a header row {','.join(REQUIRED_COLUMNS)} and one row per scoop")
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise ScanError(f"{path}: column '{dup[0]}' appears twice; keep one")
    for col in REQUIRED_COLUMNS:
        if col not in header:
            raise ScanError(f"{path}: {_column_problem(col, header)}")
    rows = []
    for i, cells in enumerate(reader):
        if len(cells) > len(header):
            raise ScanError(f"{path}: row {i + 1} has {len(cells)} cells but the header {len(header)}; "
                            "quote values that contain commas")
        values = {c: (cells[k].strip() if k < len(cells) else "") for k, c in enumerate(header)}
        rows.append(_parse_row(i, values))
    if not rows:
        raise ScanError(f"{path}: no rows; add one row per scoop under the header")
    _check_splits(path, rows)
    seen: set[tuple[str, int]] = set()
    for row in rows:
        key = (row.segment_id, row.scoop_index)
        if not row.unplaced and key in seen:
            row.unplaced = "duplicate_scoop"
        seen.add(key)
    return Manifest(path, header, rows)


def _check_splits(path: Path, rows: list[ManifestRow]) -> None:
    """Normalise the optional ``split`` column; one split per segment."""
    if "split" not in rows[0].values:
        return
    by_segment: dict[str, str] = {}
    for row in rows:
        text = row.values["split"]
        name = _SPLIT_ALIASES.get(text.lower())
        if name is None:
            raise ScanError(f"{path}: {row.where}: split = {text!r}; use one of {', '.join(SPLIT_NAMES)} "
                            "(or leave the split column out to draw one by --split-seed)")
        if by_segment.setdefault(row.segment_id, name) != name:
            raise ScanError(f"{path}: segment {row.segment_id} has rows in splits {by_segment[row.segment_id]} and "
                            f"{name}; a segment lies in one split")
        row.values["split"] = name
