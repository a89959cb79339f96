"""pbbench: PileBelief models' shared parts, training, protocols, tables and perf."""

__version__ = "0.1.0"

CUBLAS_WORKSPACE_CONFIG = ":4096:8"
"""Deterministic cuBLAS workspace; read at the first cuBLAS call (``train.configure_torch``, CLI)."""
