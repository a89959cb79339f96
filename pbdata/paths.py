"""Where the code runs from: a source checkout, or a wheel installed in site-packages.

A source checkout (an editable install, or the tree on PYTHONPATH) has pilebelief's
``pyproject.toml`` beside the packages; there every output and cache stays in the tree as it
always has. Installed from a wheel the packages sit in site-packages, which a run never writes
to: pbbench puts its outputs under ``$PBBENCH_HOME`` or the working directory
(``pbbench.leaderboard``), and compiled-kernel caches go under the user's cache folder.
"""

from __future__ import annotations

import functools
import os
import tomllib
from collections.abc import Callable
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]


@functools.cache
def source_tree() -> Path | None:
    """The checkout holding these packages (the folder of pilebelief's pyproject.toml), or None
    when they are installed from a wheel."""
    try:
        project = tomllib.loads((_ROOT / "pyproject.toml").read_text()).get("project", {})
    except (OSError, tomllib.TOMLDecodeError):
        return None
    return _ROOT if project.get("name") == "pilebelief" else None


def user_cache_dir() -> Path:
    """``~/.cache/pilebelief``: an installed package's caches (warp's kernels go to its ``warp/``,
    ``pbdata.generators.mpm.sim.default_cache_dir``)."""
    return Path.home() / ".cache" / "pilebelief"


def numba_cache_dir() -> str | None:
    """The folder numba caches the kernels in, or None for numba's own choice.

    ``$NUMBA_CACHE_DIR`` when set, and numba's default (``__pycache__`` beside the sources) in a
    source checkout; installed, ``user_cache_dir()/numba``: numba's default would write beside
    the sources, into site-packages.
    """
    if os.environ.get("NUMBA_CACHE_DIR") or source_tree() is not None:
        return None
    return str(user_cache_dir() / "numba")


def njit_cached(**options) -> Callable:
    """``numba.njit(cache=True, **options)`` caching in ``numba_cache_dir()``.

    Numba fixes a function's cache folder when it is decorated (from ``numba.config.CACHE_DIR``),
    so the folder is set for this decoration only and the caller's other numba functions keep theirs.
    """
    def decorate(fn: Callable) -> Callable:
        from numba import njit
        from numba.core import config

        folder, before = numba_cache_dir(), config.CACHE_DIR
        if folder is not None:
            config.CACHE_DIR = folder
        try:
            return njit(cache=True, **options)(fn)
        finally:
            config.CACHE_DIR = before

    return decorate
