"""Point-cloud files: read and write PLY, LAS/LAZ, E57 and XYZ/CSV text as (N, 3) float64 arrays.

Every reader returns a ``PointCloud``: coordinates in the file's own units and the units the file
declares, per axis (None where it declares none). Declarations read:

- PLY: a header comment or obj_info ``units mm`` (also ``unit: millimetre``, ``units=m``);
- LAS/LAZ: the linear unit of the CRS, from a WKT VLR (``UNIT["metre",1]``) or the GeoTIFF keys
  ProjLinearUnits (3076) / VerticalUnits (4099) (EPSG 9001 metre, 9002 foot, 9003 US survey foot,
  1025 millimetre); points classified 7 (low noise) or 18 (high noise) are dropped;
- E57: always metres (the E57 standard fixes them); every scan of the file is read with its pose
  applied, points flagged invalid are dropped;
- XYZ/CSV/TXT/PTS text: a comment line ``# units: mm`` or column names with a unit suffix
  (``x_m, y_m, z_mm``, ``Z [mm]``); without a header the first three columns are x, y, z; a .pts
  point-count first line is skipped.

Library imports (plyfile, laspy, pye57) happen inside the functions (the ``scans`` extra).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from pbdata.loaders.scans.errors import ScanError

UNIT_SCALE_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "ft": 0.3048, "us-ft": 1200.0 / 3937.0}
"""Metres per unit of each unit the loader converts."""
_UNIT_ALIASES = {
    "m": "m", "metre": "m", "meter": "m", "metres": "m", "meters": "m",
    "cm": "cm", "centimetre": "cm", "centimeter": "cm", "centimetres": "cm", "centimeters": "cm",
    "mm": "mm", "millimetre": "mm", "millimeter": "mm", "millimetres": "mm", "millimeters": "mm",
    "ft": "ft", "foot": "ft", "feet": "ft", "international foot": "ft",
    "us-ft": "us-ft", "us_ft": "us-ft", "us survey foot": "us-ft", "us_survey_foot": "us-ft", "ftus": "us-ft",
}
_EPSG_UNITS = {9001: "m", 9002: "ft", 9003: "us-ft", 1025: "mm", 1033: "cm"}
_LAS_NOISE_CLASSES = (7, 18)
SUFFIXES = (".ply", ".las", ".laz", ".e57", ".xyz", ".txt", ".pts", ".csv")
_UNITS_NOTE = re.compile(r"\bunits?\b\s*[:=]?\s*\"?([A-Za-z][A-Za-z_ \-]*)", re.I)


@dataclasses.dataclass
class PointCloud:
    """Points of one scan file as stored in it."""

    xyz: np.ndarray
    """(N, 3) float64 coordinates in the file's units (see ``units``)."""
    units: tuple[str | None, str | None, str | None]
    """Units each axis declares ("m", "mm", ...), None where the file says nothing."""
    dropped_count: int = 0
    """Points the format itself marks as noise or invalid, not returned."""


def canonical_unit(name: str) -> str | None:
    """"m", "mm", ... for a unit name or alias (case-insensitive), None if it is not a length unit."""
    return _UNIT_ALIASES.get(name.strip().lower().replace('"', ""))


def read_points(path: str | Path) -> PointCloud:
    """Read one scan file (format from its suffix); raise ScanError naming the file and the problem."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ScanError(f"{path}: unknown scan format '{suffix}'; use one of {', '.join(SUFFIXES)}")
    if not path.is_file():
        raise ScanError(f"{path}: no such scan file")
    reader = {".ply": _read_ply, ".las": _read_las, ".laz": _read_las, ".e57": _read_e57}.get(suffix, _read_text)
    try:
        cloud = reader(path)
    except ScanError:
        raise
    except ImportError as e:
        raise ScanError(f"{path}: {e.name} is not installed; pip install -e '.[scans]'") from None
    except Exception as e:  # noqa: BLE001 - each library raises its own types for a damaged file
        detail = " ".join(str(e).split())[:160]
        raise ScanError(f"{path}: unreadable {suffix[1:].upper()} file ({type(e).__name__}: {detail})") from None
    if cloud.xyz.ndim != 2 or cloud.xyz.shape[1] != 3:
        raise ScanError(f"{path}: expected (N, 3) coordinates, got shape {cloud.xyz.shape}")
    return cloud


def _note_units(lines) -> str | None:
    """Unit named by the first header comment that declares one ("units mm"), else None."""
    for line in lines:
        m = _UNITS_NOTE.search(line)
        if m and (unit := canonical_unit(m.group(1).split()[0])):
            return unit
    return None


def _read_ply(path: Path) -> PointCloud:
    from plyfile import PlyData

    ply = PlyData.read(str(path))
    if "vertex" not in ply:
        raise ScanError(f"{path}: PLY file has no 'vertex' element; write points as vertex x, y, z")
    v = ply["vertex"].data
    missing = [k for k in "xyz" if k not in v.dtype.names]
    if missing:
        raise ScanError(f"{path}: PLY vertex element lacks {', '.join(missing)}; it has {', '.join(v.dtype.names)}")
    xyz = np.stack([np.asarray(v[k], np.float64) for k in "xyz"], axis=1)  # (N, 3)
    unit = _note_units(list(ply.comments) + list(ply.obj_info))
    return PointCloud(xyz, (unit,) * 3)


def _las_units(header) -> tuple[str | None, str | None]:
    """(horizontal, vertical) units of a LAS header's CRS, None where it has none."""
    from laspy.vlrs.known import GeoKeyDirectoryVlr, WktCoordinateSystemVlr

    horizontal = vertical = None
    vlrs = list(header.vlrs) + list(getattr(header, "evlrs", None) or [])
    for vlr in vlrs:
        if isinstance(vlr, WktCoordinateSystemVlr):
            names = [canonical_unit(u) for u in re.findall(r'UNIT\s*\[\s*"([^"]+)"', vlr.string)]
            linear = [u for u in names if u]
            if linear:  # the projected CS's linear unit comes after the geographic CS's angular one
                horizontal = vertical = linear[-1]
        elif isinstance(vlr, GeoKeyDirectoryVlr):
            for key in vlr.geo_keys:
                if key.id == 3076:
                    horizontal = _EPSG_UNITS.get(int(key.value_offset), horizontal)
                elif key.id == 4099:
                    vertical = _EPSG_UNITS.get(int(key.value_offset), vertical)
    return horizontal, vertical or horizontal


def _read_las(path: Path) -> PointCloud:
    import laspy

    las = laspy.read(str(path))
    xyz = np.stack([np.asarray(las.x, np.float64), np.asarray(las.y, np.float64), np.asarray(las.z, np.float64)],
                   axis=1)  # (N, 3), scale and offset applied
    dropped = 0
    if "classification" in las.point_format.dimension_names:
        noise = np.isin(np.asarray(las.classification), _LAS_NOISE_CLASSES)
        dropped = int(noise.sum())
        xyz = xyz[~noise]
    horizontal, vertical = _las_units(las.header)
    return PointCloud(xyz, (horizontal, horizontal, vertical), dropped)


def _read_e57(path: Path) -> PointCloud:
    import pye57

    e57 = pye57.E57(str(path))
    parts, total = [], 0
    for i in range(e57.scan_count):
        total += e57.get_header(i).point_count
        d = e57.read_scan(i, ignore_missing_fields=True)  # pose applied, invalid points dropped
        parts.append(np.stack([d["cartesianX"], d["cartesianY"], d["cartesianZ"]], axis=1).astype(np.float64))
    xyz = np.concatenate(parts) if parts else np.zeros((0, 3))
    return PointCloud(xyz, ("m",) * 3, total - len(xyz))


_AXIS_NAMES = {"x": 0, "e": 0, "east": 0, "easting": 0, "y": 1, "n": 1, "north": 1, "northing": 1,
               "z": 2, "h": 2, "height": 2, "elev": 2, "elevation": 2, "alt": 2, "altitude": 2}
_COLUMN = re.compile(r"^\s*([a-z]+)\s*(?:[_\-\s]\s*|\[\s*|\(\s*)?([a-z][a-z_\-]*)?\s*[\]\)]?\s*$")


def _text_layout(path: Path) -> tuple[str, int, list[int], list[str | None], str | None]:
    """(separator, lines to skip, column numbers of x/y/z, their units, units note) of a text scan."""
    comment_lines, skip, first = [], 0, None
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            s = line.strip()
            if not s or s.startswith(("#", "//")):
                comment_lines.append(s)
                skip += 1
                continue
            first = s
            break
    if first is None:
        return ",", skip, [0, 1, 2], [None] * 3, _note_units(comment_lines)
    sep = "," if ("," in first or path.suffix.lower() == ".csv") else ";" if ";" in first else r"\s+"
    tokens = [t.strip() for t in (re.split(sep, first) if sep == r"\s+" else first.split(sep))]
    note = _note_units(comment_lines)
    if path.suffix.lower() == ".pts" and len(tokens) == 1 and tokens[0].isdigit():
        return sep, skip + 1, [0, 1, 2], [None] * 3, note  # Leica PTS: a point-count line first
    try:
        [float(t) for t in tokens]
        return sep, skip, [0, 1, 2], [None] * 3, note
    except ValueError:
        pass
    cols, units = [-1, -1, -1], [None, None, None]
    for k, name in enumerate(tokens):
        m = _COLUMN.match(name.lower())
        if not m or m.group(1) not in _AXIS_NAMES:
            continue
        axis = _AXIS_NAMES[m.group(1)]
        if cols[axis] < 0:
            cols[axis] = k
            units[axis] = canonical_unit(m.group(2)) if m.group(2) else None
    if min(cols) < 0:
        missing = [a for a, c in zip("xyz", cols) if c < 0]
        raise ScanError(f"{path}: header names no {', '.join(missing)} column (found {', '.join(tokens)}); "
                        "name the columns x, y, z (optionally x_m, z_mm) or leave the header out")
    return sep, skip + 1, cols, units, note


def _read_text(path: Path) -> PointCloud:
    import pandas as pd

    sep, skip, cols, units, note = _text_layout(path)
    try:
        df = pd.read_csv(path, sep=sep, header=None, skiprows=skip, comment="#", usecols=cols, engine="c",
                         dtype=np.float64, skip_blank_lines=True)
    except pd.errors.EmptyDataError:
        return PointCloud(np.zeros((0, 3)), (note,) * 3)
    except ValueError as e:
        raise ScanError(f"{path}: non-numeric values in the x, y, z columns ({' '.join(str(e).split())[:120]}); "
                        "fix or remove those lines") from None
    xyz = df[cols].to_numpy(np.float64)  # (N, 3), columns reordered to x, y, z
    return PointCloud(xyz, tuple(u or note for u in units))


# ---------------------------------------------------------------------------------------------- writing
_LOCAL_WKT = ('LOCAL_CS["site frame",LOCAL_DATUM["site",0],UNIT["{name}",{scale}],'
              'AXIS["X",EAST],AXIS["Y",NORTH],AXIS["Z",UP]]')
_WKT_UNIT = {"m": "metre", "mm": "millimetre", "cm": "centimetre", "ft": "foot", "us-ft": "US survey foot"}


def write_points(path: str | Path, xyz: np.ndarray, units: str | None = "m", ascii: bool = False) -> Path:
    """Write (N, 3) points to ``path`` in the format of its suffix, declaring ``units`` where the format can.

    ``ascii`` selects ASCII PLY (binary little-endian otherwise). E57 always means metres, so E57
    refuses other units. Returns the path written.
    """
    path = Path(path)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    suffix = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".ply":
        from plyfile import PlyData, PlyElement

        v = np.empty(len(xyz), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
        v["x"], v["y"], v["z"] = xyz.T
        comments = [f"units {units}"] if units else []
        PlyData([PlyElement.describe(v, "vertex")], text=ascii, comments=comments).write(str(path))
    elif suffix in (".las", ".laz"):
        import laspy
        from laspy.vlrs.known import WktCoordinateSystemVlr

        header = laspy.LasHeader(point_format=6, version="1.4")
        header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
        header.scales = np.full(3, 1e-4)  # 0.1 mm (of the file's unit) quantisation
        if units:
            scale = UNIT_SCALE_M[units]
            header.vlrs.append(WktCoordinateSystemVlr(_LOCAL_WKT.format(name=_WKT_UNIT[units], scale=scale)))
            header.global_encoding.wkt = True
        las = laspy.LasData(header)
        las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        las.write(str(path))
    elif suffix == ".e57":
        if units not in (None, "m"):
            raise ScanError(f"{path}: E57 coordinates are metres by the standard; write {units} as PLY, LAS or XYZ")
        import pye57

        e57 = pye57.E57(str(path), mode="w")
        try:
            e57.write_scan_raw({"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2]},
                               name=path.stem)
        finally:
            e57.close()
    elif suffix in (".xyz", ".txt", ".pts", ".csv"):
        sep = "," if suffix == ".csv" else " "
        head = f"# units: {units}\n" if units else ""
        if suffix == ".csv":
            head += "x,y,z\n"
        with open(path, "w") as f:
            f.write(head)
            np.savetxt(f, xyz, fmt="%.5f", delimiter=sep)
    else:
        raise ScanError(f"{path}: unknown scan format '{suffix}'; use one of {', '.join(SUFFIXES)}")
    return path
