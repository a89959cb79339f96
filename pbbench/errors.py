"""pbbench's errors: each says in one line what is wrong and how to fix it; the CLI prints it and exits 2."""

from __future__ import annotations

from pbdata import config as pbdata_config


class PbbenchError(Exception):
    """Base of every error pbbench raises on bad input (flags, stores, configs, predictions)."""


class RunError(PbbenchError):
    """A run's flags cannot be honoured here (a device this machine lacks, a store a table cannot use)."""


class ConfigError(PbbenchError, pbdata_config.ConfigError):
    """A config field out of range, an unknown config key or model name (the family of pbdata's
    config errors, which the configs built on ``pbdata.config.Config`` raise)."""


class DataError(PbbenchError, ValueError):
    """Inputs a protocol cannot score: wrong shapes, no valid cell, unpaired values."""


class MissingFileError(PbbenchError, FileNotFoundError):
    """A checkpoint, leaderboard or prediction file that is not there (or not what it claims to be)."""
