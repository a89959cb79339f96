"""What a ``pbdata.scale.Scale`` means for the benchmark: seeds, training budget, output folders.

Data sizes per scale live with each generator (pbdata); everything a `pbbench run` decides from its
scale is in ``RUN_SCALES``, one row per scale, so no module compares scale names.
"""

from __future__ import annotations

import dataclasses

from pbdata.scale import Scale


@dataclasses.dataclass(frozen=True)
class RunScale:
    """The benchmark's settings of one scale."""

    seeds: int
    """Training seeds when `--seeds` is not given; paper: 5, since the t interval over n seeds needs
    n - 1 >= 4 to be usable."""
    epoch_scale: float
    """Multiplier of every training stage's epochs (smoke 0.06: each stage keeps >= 1 epoch)."""
    decision_epochs: int | None
    """Decision-head epochs; None: the head's default budget."""
    scan_segments: int
    """Segments of table5's simulated-scanner set (paper: 60, split 32 / 8 / 20 as in App. D)."""
    leaderboards: bool
    """Whether a run on the reference panels writes to leaderboards/ (only paper scale does)."""
    mpm_in_repo: bool
    """Whether the default MPM store is the committed collection data/mpm.zarr (paper scale, made on
    a GPU) rather than runs/data/<scale>/mpm-seed0.zarr."""


RUN_SCALES: dict[Scale, RunScale] = {
    Scale.SMOKE: RunScale(seeds=1, epoch_scale=0.06, decision_epochs=3, scan_segments=6, leaderboards=False,
                          mpm_in_repo=False),
    Scale.PAPER: RunScale(seeds=5, epoch_scale=1.0, decision_epochs=None, scan_segments=60, leaderboards=True,
                          mpm_in_repo=True),
    Scale.LARGE: RunScale(seeds=5, epoch_scale=1.0, decision_epochs=None, scan_segments=600, leaderboards=False,
                          mpm_in_repo=False),
}


def run_scale(scale: str | Scale) -> RunScale:
    """The settings of ``scale`` (a ConfigError naming the choices for an unknown one)."""
    return RUN_SCALES[Scale.parse(scale)]
