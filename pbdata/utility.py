"""The offline decision utility of paper App. E (Eq. 9), shared by generators and protocols."""

from __future__ import annotations

import numpy as np


def utility(outcome: np.ndarray, action: np.ndarray) -> np.ndarray:
    """U = V/1 m3 - 0.22 F/100 kN - 0.18 R/1 m3 - 0.055 travel/1 m - 0.04 speed/1 (m/s).

    outcome (..., 4) = [V m3, F kN, q m3, R m3]; action (..., 8) in schema order -> (...).
    """
    return (outcome[..., 0] - 0.22 * outcome[..., 1] / 100.0 - 0.18 * outcome[..., 3]
            - 0.055 * action[..., 2] - 0.04 * action[..., 4])
