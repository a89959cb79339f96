"""The base of pbbench's config dataclasses: ``pbdata.config.Config`` raising pbbench's ConfigError."""

from __future__ import annotations

from typing import ClassVar

from pbbench.errors import ConfigError
from pbdata import config as pbdata_config


class Config(pbdata_config.Config):
    """``to_dict`` / ``from_dict`` with the unknown-key check; bad dicts raise ``pbbench.errors.ConfigError``."""

    config_error: ClassVar[type[Exception]] = ConfigError
