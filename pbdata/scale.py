"""``Scale``: the size of a run, one value for every generator and benchmark.

``smoke`` runs in seconds to minutes on a CPU, ``paper`` has the paper's sizes, ``large`` is
10x paper. Each generator looks its sizes up by ``Scale`` in one table (MiniSlope panel sizes
in ``pbdata.generators.minislope.panels.SIZES``, MPM presets in
``pbdata.generators.mpm.config.PRESETS``). A ``StrEnum``: ``Scale.PAPER == "paper"``, and it
formats and serialises as its value, so stored configs read ``"scale": "paper"``.
"""

from __future__ import annotations

import enum

from pbdata.config import ConfigError


class Scale(enum.StrEnum):
    """Run size: smoke | paper | large."""

    SMOKE = "smoke"
    PAPER = "paper"
    LARGE = "large"

    @classmethod
    def parse(cls, text: str | Scale) -> Scale:
        """``text`` as a Scale; ConfigError naming the bad value and the choices otherwise."""
        try:
            return cls(text)
        except ValueError:
            raise ConfigError(f"scale must be one of {' | '.join(cls.choices())}, got {text!r}") from None

    @classmethod
    def choices(cls) -> tuple[str, ...]:
        """The names, for ``--scale`` flags: ("smoke", "paper", "large")."""
        return tuple(s.value for s in cls)
