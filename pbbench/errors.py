"""pbbench's errors: each says in one line what is wrong and how to fix it; the CLI prints it and exits 2."""

from __future__ import annotations


class PbbenchError(Exception):
    """Base of every error pbbench raises on bad input (flags, stores, configs, predictions)."""


class RunError(PbbenchError):
    """A run's flags cannot be honoured here (a device this machine lacks, a store a table cannot use)."""


class ConfigError(PbbenchError, ValueError):
    """A config field out of range or an unknown config key."""


class DataError(PbbenchError, ValueError):
    """Inputs a protocol cannot score: wrong shapes, no valid cell, unpaired values."""


class MissingFileError(PbbenchError, FileNotFoundError):
    """A checkpoint, leaderboard or prediction file that is not there (or not what it claims to be)."""
