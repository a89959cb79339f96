"""Real pile scans into the transition schema, and a simulated scanner that makes such folders.

A scan folder holds ``manifest.csv`` (one row per scoop: segment, scoop index, pre and post scan
paths, logged bucket volume, acquisition date, entry and heading) and the scans it names, as PLY,
LAS/LAZ, E57 or XYZ/CSV (docs/scans.md). Modules, in data-flow order:

- ``formats``: read and write point files (units the files declare);
- ``manifest``: parse and check ``manifest.csv``;
- ``grid``: points to the world map (support, outliers, cell statistic) and the action-frame crop;
- ``icp``: optional post-to-pre refinement outside the dig footprint;
- ``importer``: rows to records, a resumable plan, the seeded segment split, metadata;
- ``render``: a simulated scanner from stored records to a scan folder;
- ``perf``: ``pbbench perf scans``.
"""

from pbdata.loaders.scans.errors import ScanError
from pbdata.loaders.scans.formats import PointCloud, read_points, write_points
from pbdata.loaders.scans.grid import GridConfig, WorldGrid, crop, grid_points, net_volume_m3
from pbdata.loaders.scans.icp import IcpConfig, IcpResult, align
from pbdata.loaders.scans.importer import ImportConfig, import_scans, plan, scan_metadata, summary
from pbdata.loaders.scans.manifest import REQUIRED_COLUMNS, Manifest, read_manifest
from pbdata.loaders.scans.render import ScannerConfig, render_store

__all__ = [
    "REQUIRED_COLUMNS",
    "GridConfig",
    "IcpConfig",
    "IcpResult",
    "ImportConfig",
    "Manifest",
    "PointCloud",
    "ScanError",
    "ScannerConfig",
    "WorldGrid",
    "align",
    "crop",
    "grid_points",
    "import_scans",
    "net_volume_m3",
    "plan",
    "read_manifest",
    "read_points",
    "render_store",
    "scan_metadata",
    "summary",
    "write_points",
]
