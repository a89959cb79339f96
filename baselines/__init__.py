"""History baselines (ConvGRU, History Transformer) with PileBelief's interface."""
