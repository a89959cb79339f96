"""pbbench: PileBelief models' shared parts, training, protocols, tables and perf."""

__version__ = "0.1.0"
