"""Evaluation protocols of the paper's tables; each a module (SPEC §7)."""
