"""Transition generators: MiniSlope (reduced-order 2.5D excavation) and Newton/MPM."""
