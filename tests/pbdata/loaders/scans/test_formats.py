"""Scan files: every format round-trips, declared units are read, damaged files fail in one line."""

from __future__ import annotations

import numpy as np
import pytest
from scan_helpers import cone, sample

from pbdata.loaders.scans import ScanError, read_points, write_points

FORMATS = ("ply-ascii", "ply", "las", "laz", "e57", "xyz", "csv", "txt")


def _write(path_stem, fmt, xyz, units="m"):
    suffix = "ply" if fmt.startswith("ply") else fmt
    return write_points(f"{path_stem}.{suffix}", xyz, units=units, ascii=fmt == "ply-ascii")


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_keeps_points(tmp_path, fmt):
    """Points written in each format read back within the format's quantisation (LAS 0.1 mm, text 0.01 mm)."""
    xyz = sample(cone, np.random.default_rng(0), 2000)
    cloud = read_points(_write(tmp_path / "scan", fmt, xyz))
    assert cloud.xyz.shape == xyz.shape and cloud.xyz.dtype == np.float64
    assert np.abs(cloud.xyz - xyz).max() < 1e-4
    assert cloud.units == ("m",) * 3


@pytest.mark.parametrize("fmt", ["ply", "las", "xyz", "csv"])
def test_declared_units_are_read(tmp_path, fmt):
    """A PLY comment, a LAS WKT unit or a text '# units:' line declares millimetres."""
    cloud = read_points(_write(tmp_path / "mm", fmt, np.ones((5, 3)) * 1000, units="mm"))
    assert cloud.units == ("mm",) * 3


def test_text_header_names_columns_and_units(tmp_path):
    """Text columns are found by name in any order, with a unit suffix per column (z_mm)."""
    p = tmp_path / "s.csv"
    p.write_text("intensity,Z_mm,x_m,y_m\n7,1500,1.0,2.0\n8,2500,3.0,4.0\n")
    cloud = read_points(p)
    assert np.array_equal(cloud.xyz, [[1.0, 2.0, 1500.0], [3.0, 4.0, 2500.0]])
    assert cloud.units == ("m", "m", "mm")


def test_pts_count_line_is_skipped(tmp_path):
    """A Leica .pts file starts with its point count."""
    p = tmp_path / "s.pts"
    p.write_text("2\n1 2 3 10 0 0 0\n4 5 6 11 0 0 0\n")
    assert np.array_equal(read_points(p).xyz, [[1, 2, 3], [4, 5, 6]])


def test_las_noise_classes_are_dropped(tmp_path):
    """LAS points classified low (7) or high (18) noise are not returned."""
    import laspy

    path = write_points(tmp_path / "n.las", np.arange(12.0).reshape(4, 3))
    las = laspy.read(str(path))
    las.classification = np.array([2, 7, 18, 2], np.uint8)
    las.write(str(path))
    cloud = read_points(path)
    assert len(cloud.xyz) == 2 and cloud.dropped_count == 2


@pytest.mark.parametrize("fmt", ["ply", "las", "laz", "e57", "xyz"])
def test_corrupt_file_fails_in_one_line(tmp_path, fmt):
    """A truncated or garbled file raises one ScanError line naming it."""
    path = _write(tmp_path / "bad", fmt, sample(cone, np.random.default_rng(1), 500))
    data = path.read_bytes()
    path.write_bytes(b"garbage " * 4 + data[len(data) // 3: len(data) // 2] if fmt != "xyz" else b"1 2 x\n3 4 y\n")
    with pytest.raises(ScanError) as e:
        read_points(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_unknown_suffix_and_missing_file(tmp_path):
    """Unknown formats and absent files name the path and what to do."""
    with pytest.raises(ScanError, match="unknown scan format '.obj'"):
        read_points(tmp_path / "s.obj")
    with pytest.raises(ScanError, match="no such scan file"):
        read_points(tmp_path / "s.ply")
