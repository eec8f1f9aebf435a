"""Identification helpers: the paper's first-order attitude model fitted to a step response.

The paper models the closed attitude loop as ``theta(s) / theta_r(s) = K_att / (T_att s + 1)``.
For a step of size ``r`` applied at t = 0 from ``theta_0`` the response is
``theta(t) = theta_0 + K r (1 - exp(-t / T))``; :func:`fit_first_order_step` finds K and T by
least squares (scipy), :func:`roll_step_response` produces the data from the in-process vehicle.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares


def fit_first_order_step(t_s: np.ndarray, y: np.ndarray, step: float,
                         y0: float = 0.0) -> tuple[float, float, float]:
    """Fit ``y = y0 + K step (1 - exp(-t/T))``; returns (K, T_s, rms residual)."""
    t_s = np.asarray(t_s, float)
    y = np.asarray(y, float)

    def resid(p):
        k, tau = p
        return y0 + k * step * (1.0 - np.exp(-t_s / tau)) - y

    sol = least_squares(resid, x0=[1.0, 0.2], bounds=([0.0, 1e-3], [5.0, 10.0]))
    k, tau = sol.x
    return float(k), float(tau), float(np.sqrt(np.mean(sol.fun ** 2)))


def roll_step_response(vehicle, roll_step_rad: float = math.radians(10.0),
                       duration_s: float = 2.0, settle_s: float = 8.0,
                       altitude_m: float = 5.0) -> tuple[np.ndarray, np.ndarray, float]:
    """Hover at altitude, then step the roll target; returns (t, roll, roll before the step).

    The thrust is the hover-thrust estimate divided by cos(roll_sp), so the height holds
    roughly during the step (as a velocity controller on top would command). Roll is the
    true roll angle of the body (rad).
    """
    v = vehicle
    v.arm()
    v.set_position_target((0.0, 0.0, -altitude_m), 0.0)
    v.run_for(settle_s)
    roll0, pitch0, yaw0 = v.euler_true_rad
    thrust = v.hover_thrust_norm / math.cos(roll_step_rad)
    v.set_attitude_target_euler(roll_step_rad, 0.0, yaw0, thrust)
    n = int(round(duration_s / v.dt_s))
    t = np.empty(n)
    y = np.empty(n)
    t0 = v.t_s
    for i in range(n):
        v.step()
        t[i] = v.t_s - t0
        y[i] = v.euler_true_rad[0]
    return t, y, roll0


def fit_roll_model(vehicle, roll_step_rad: float = math.radians(10.0),
                   duration_s: float = 2.0) -> dict:
    """K_att, T_att of the vehicle's closed roll loop (step from level hover)."""
    t, y, roll0 = roll_step_response(vehicle, roll_step_rad, duration_s)
    k, tau, rms = fit_first_order_step(t, y, roll_step_rad, y0=roll0)
    return {"k_att": k, "t_att_s": tau, "rms_rad": rms, "mass_kg": vehicle.mass_kg,
            "step_rad": roll_step_rad, "window_s": duration_s}
