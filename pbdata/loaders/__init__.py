"""Loaders that bring outside data into the transition schema (SPEC §2: schema -> loaders -> store).

``pbdata.loaders.scans``: real pre/post pile scans (PLY, LAS/LAZ, E57, XYZ/CSV) with a bucket log,
gridded into records (``pbdata import-scans``), and a simulated scanner that writes such folders
from stored records (``pbdata render-scans``); docs/scans.md. Format libraries (plyfile, laspy,
pye57) load inside the functions that read or write them, so ``import pbdata.loaders`` needs none.
"""
