"""The software and CPU a result was made with, for store meta and leaderboard provenance."""

from __future__ import annotations

import importlib.metadata
import platform
import sys
from pathlib import Path

PACKAGES = ("numpy", "numba", "zarr", "torch", "scipy")


def cpu_model() -> str:
    """The CPU's model name ("model name" of /proc/cpuinfo; platform.processor() elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def versions() -> dict[str, str]:
    """python and each of ``PACKAGES`` ("absent" if not installed), read without importing them."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def describe() -> dict:
    """{"versions": ..., "cpu": ..., "platform": ...}: what provenance records of the machine."""
    return {"versions": versions(), "cpu": cpu_model(), "platform": f"{sys.platform}-{platform.machine()}"}
