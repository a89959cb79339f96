"""The one error type of the scan loader; every message is one line naming the thing and the fix."""

from pbdata.errors import PbdataError


class ScanError(PbdataError):
    """A scan folder, manifest or scan file that cannot be used as it is."""
