"""Method A: PID on the velocity error ``e = v - r`` (Table 2: Kp -0.12, Ki -0.001, Kd -0.1).

``u = Kp e + Ki sum(e) dt + Kd de/dt``. With ``derivative_on_measurement`` the D term uses
the estimated acceleration (dv/dt from the Kalman filter) instead of differentiating the
error, so a target step gives no derivative kick. Conditional integration stops windup.
"""

from __future__ import annotations

import numpy as np

from flightctl.control.base import AxisCommand, clip, integrate_unless_winding


class VelocityPid:
    def __init__(self, kp: float, ki: float, kd: float, u_max_rad: float, dt_s: float,
                 derivative_on_measurement: bool = True):
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.u_max_rad, self.dt_s = float(u_max_rad), float(dt_s)
        self.derivative_on_measurement = derivative_on_measurement
        self.integral = 0.0
        self._last_error: float | None = None

    @classmethod
    def from_design(cls, design) -> "VelocityPid":
        p = design.gains.pid
        return cls(p.kp, p.ki, p.kd, design.gains.ismc.u_max_rad, design.dt_s, p.derivative_on_measurement)

    def reset(self) -> None:
        self.integral = 0.0
        self._last_error = None

    def hold_output(self, u_rad: float, estimate: np.ndarray) -> None:
        """Preload the integral so that, at zero error, the command continues ``u_rad``."""
        if self.ki:
            self.integral = (u_rad - self.kd * float(estimate[1]) * self.derivative_on_measurement) / self.ki

    def step(self, estimate: np.ndarray, target_mps: float, v_meas_mps: float | None = None) -> AxisCommand:
        v, a = float(estimate[2]), float(estimate[1])
        error = v - target_mps
        if self.derivative_on_measurement:
            d_error = a  # d(v - r)/dt without the target's steps
        else:
            d_error = 0.0 if self._last_error is None else (error - self._last_error) / self.dt_s
        self._last_error = error
        u = self.kp * error + self.ki * self.integral + self.kd * d_error
        u_lim = clip(u, self.u_max_rad)
        self.integral = integrate_unless_winding(self.integral, error * self.dt_s, self.ki, u, u_lim)
        return AxisCommand(u_lim, u, target_mps, np.array([0.0, 0.0, target_mps]), 0.0)
