"""pbdata: transition schema, zarr store, generators, loaders and views for PileBelief.

Importing pbdata loads numpy, zarr and pandas only; torch, newton, warp and rerun are
imported inside the functions that need them.
"""

__version__ = "0.1.0"
