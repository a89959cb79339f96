"""Viewers of stored episodes.

``rerun_view.record_episode`` writes a rerun recording of one episode (``viz`` extra,
``pip install -e '.[viz]'``); see docs/viewing.md. Importing this package loads numpy
only: rerun is imported inside the functions that log.
"""

from pbdata.views.rerun_view import (
    Predictor,
    ViewError,
    WorldMap,
    record_episode,
    rrd_version,
    sdk_version,
    viewer_hint,
    viewers,
)

__all__ = ["Predictor", "ViewError", "WorldMap", "record_episode", "rrd_version", "sdk_version", "viewer_hint", "viewers"]
