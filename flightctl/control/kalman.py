"""Steady-state Kalman filter of eq. (7)-(9), with the fixed DARE gain M (filterpy)."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter


class SteadyStateKalman:
    """State estimate ``[theta, a, v, v_d]`` from measurements ``[theta, v_d]``.

    Per tick: :meth:`update` with the measurement (eq. 9, fixed gain M), use the posterior
    for control, then :meth:`predict` with the input actually sent (eq. 8). The delayed
    velocity state v_d models the RTK latency, so the filter looks through it.
    """

    def __init__(self, phi: np.ndarray, gamma: np.ndarray, h: np.ndarray, m: np.ndarray):
        kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=1)
        kf.F = phi.copy()
        kf.B = gamma.copy()
        kf.H = h.copy()
        kf.K = m.copy()
        self._kf = kf

    @classmethod
    def from_design(cls, design) -> "SteadyStateKalman":
        d = design.discrete
        return cls(d.phi, d.gamma, d.h, design.kalman_m)

    @property
    def x(self) -> np.ndarray:
        """Current estimate (length-4 copy)."""
        return self._kf.x[:, 0].copy()

    def reset(self, x0: np.ndarray | None = None) -> None:
        self._kf.x = np.zeros((4, 1)) if x0 is None else np.asarray(x0, float).reshape(4, 1).copy()

    def update(self, z: np.ndarray) -> np.ndarray:
        """Measurement update ``x += M (z - H x)``; returns the posterior."""
        self._kf.update_steadystate(np.asarray(z, dtype=float).reshape(2, 1))
        return self.x

    def predict(self, u_rad: float) -> np.ndarray:
        """Time update ``x = Phi x + Gamma u``; returns the prior for the next tick."""
        self._kf.predict_steadystate(np.array([[u_rad]]))
        return self.x
