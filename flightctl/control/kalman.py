"""Steady-state Kalman filter of eq. (7)-(9), with the fixed DARE gain M (filterpy)."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter


class SteadyStateKalman:
    """State estimate ``[theta, a, v, v_d]`` from measurements ``[theta, v_d]``.

    Per tick: :meth:`update` with the measurement (eq. 9, fixed gain M), use the posterior
    for control, then :meth:`predict` with the input actually sent (eq. 8). The delayed
    velocity state v_d models the RTK latency, so the filter looks through it.

    With an attitude dead time (``[model] t_delay_s``, :class:`flightctl.model.DelayedInput`) the
    commands sent in the last ``n + 1`` periods are kept in ``ub`` (newest first), the prediction
    uses the ones that act on the plant now (``Gamma_0 u[k-n] + Gamma_1 u[k-n-1]``), and
    :meth:`control_estimate` gives the law the state the next command will meet: ``[theta, a, v]``
    predicted over the delay, with the posterior ``v_d`` (the innovation is the measurement's).
    Without a delay that is the posterior itself.
    """

    def __init__(self, phi: np.ndarray, gamma: np.ndarray, h: np.ndarray, m: np.ndarray, delay=None):
        kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=2)
        kf.F = phi.copy()
        if delay is None:
            kf.B = np.column_stack([gamma[:, 0], np.zeros(4)])
            n, self._pred_x, self._pred_u = 0, None, None
        else:
            kf.B = np.column_stack([delay.gamma0, delay.gamma1])
            n, self._pred_x, self._pred_u = delay.ticks, delay.pred_x, delay.pred_u
        kf.H = h.copy()
        kf.K = m.copy()
        self._kf = kf
        self._n = n
        self.ub = np.zeros(n + 1)  # u[k-1], ..., u[k-n-1]

    @classmethod
    def from_design(cls, design) -> "SteadyStateKalman":
        d = design.discrete
        return cls(d.phi, d.gamma, d.h, design.kalman_m, design.delay if design.delay.delay_s > 0 else None)

    @property
    def x(self) -> np.ndarray:
        """Current estimate (length-4 copy)."""
        return self._kf.x[:, 0].copy()

    def reset(self, x0: np.ndarray | None = None, u0: float = 0.0) -> None:
        """Estimate ``x0`` (zero), and every buffered command ``u0`` (the attitude the autopilot holds)."""
        self._kf.x = np.zeros((4, 1)) if x0 is None else np.asarray(x0, float).reshape(4, 1).copy()
        self.ub = np.full(self._n + 1, float(u0))

    def set_estimate(self, x: np.ndarray) -> None:
        """Replace the estimate, keeping the commands in flight (a partial update done outside)."""
        self._kf.x = np.asarray(x, float).reshape(4, 1).copy()

    def update(self, z: np.ndarray) -> np.ndarray:
        """Measurement update ``x += M (z - H x)``; returns the posterior."""
        self._kf.update_steadystate(np.asarray(z, dtype=float).reshape(2, 1))
        return self.x

    def control_estimate(self, x: np.ndarray | None = None) -> np.ndarray:
        """``[theta, a, v]`` at the time the next command acts (predicted over the dead time from
        the posterior, or from ``x``), and ``v_d`` as it is."""
        x = self.x if x is None else np.asarray(x, float)
        if self._pred_x is None:
            return x
        pred = self._pred_x @ x + self._pred_u @ self.ub
        return np.array([pred[0], pred[1], pred[2], x[3]])

    def predict(self, u_rad: float) -> np.ndarray:
        """Time update ``x = Phi x + Gamma_0 u[k-n] + Gamma_1 u[k-n-1]`` (``u[k]`` = ``u_rad``, the
        command sent); returns the prior for the next tick."""
        oldest = self.ub[-1]
        self.ub = np.concatenate(([float(u_rad)], self.ub[:-1]))
        self._kf.predict_steadystate(np.array([[self.ub[-1]], [oldest]]))
        return self.x
