"""The reference model of eq. (10), discretised: ``X_m[k+1] = Phi_m X_m[k] + Gamma_m r[k]``."""

from __future__ import annotations

import numpy as np


class ReferenceModelState:
    """Plans the transition to a target velocity: X_m = [theta_m, a_m, v_m].

    A harsh target step becomes a smooth reference the sliding controller can follow
    without a large attitude command (section 3.3).
    """

    def __init__(self, phi_m: np.ndarray, gamma_m: np.ndarray):
        self.phi_m = phi_m
        self.gamma_m = gamma_m[:, 0]
        self.x = np.zeros(3)

    def reset(self, x0: np.ndarray | None = None) -> None:
        self.x = np.zeros(3) if x0 is None else np.asarray(x0, float).copy()

    def advance(self, r_mps: float) -> np.ndarray:
        """Move one period with the target held at ``r_mps``; returns the new state."""
        self.x = self.phi_m @ self.x + self.gamma_m * r_mps
        return self.x
