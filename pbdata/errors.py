"""Errors raised on bad input. Each message is one line naming the thing and the fix."""


class PbdataError(Exception):
    """Base class; the CLI prints these as one line and exits 1."""


class SchemaError(PbdataError, ValueError):
    """A value does not match its field declaration (name, expected, got)."""


class StoreError(PbdataError):
    """A store is missing, foreign, of another schema version, corrupt or locked."""
