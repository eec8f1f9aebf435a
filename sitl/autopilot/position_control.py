"""PX4-like position/velocity controller and hover-thrust estimator (used inside the SITL).

PositionControl (PX4 ``mc_pos_control/PositionControl``):

* position P: ``v_sp = v_ff + K_p (p_sp - p)``, limited to the xy / up / down speed limits
* velocity PID: ``a_sp = K_vp (v_sp - v) + I - K_vd dv/dt`` (D on the measured velocity)
* acceleration -> thrust (PX4 ``_accelerationControl``):
  ``z_b = normalize(-a_sp,x, -a_sp,y, g)`` (body z axis, tilt limited),
  ``T_norm = (h - a_sp,z h / g) / z_b,z`` where h is the hover thrust (normalized), so a payload
  only changes h, which the hover-thrust estimator tracks;
  the attitude target is the rotation with body z along ``z_b`` and the commanded heading.

HoverThrustEstimator (PX4 ``mc_hover_thrust_estimator``, zero-order EKF, one state h):

* predict ``P += Q dt``; measurement: upward acceleration
  ``a_up = g T_up / h - g`` with ``T_up`` the vertical part of the normalized thrust;
  ``H = -g T_up / h^2``, ``K = P H / (H P H + R)``, ``h += K (a_up,meas - a_up,pred)``.
"""

from __future__ import annotations

import math

from ..physics import quat
from ..physics.config import HoverThrustEstimator as HteCfg
from ..physics.config import PositionControl as PosCfg


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


def limit_tilt_vector(bx: float, by: float, bz: float, tilt_max_rad: float) -> tuple:
    """Unit body-z vector with its angle to world z limited to tilt_max (rad)."""
    n = math.sqrt(bx * bx + by * by + bz * bz)
    bx, by, bz = bx / n, by / n, bz / n
    if bz >= math.cos(tilt_max_rad):
        return bx, by, bz
    h = math.hypot(bx, by)
    if h < 1e-9:
        return 0.0, 0.0, 1.0
    s = math.sin(tilt_max_rad) / h
    return bx * s, by * s, math.cos(tilt_max_rad)


class HoverThrustEstimator:
    """One-state Kalman filter on the normalized hover thrust; see module doc."""

    def __init__(self, cfg: HteCfg, hover_thrust_init_norm: float):
        self.cfg = cfg
        self.q_var_per_s = cfg.process_noise_per_s ** 2
        self.r_var = cfg.accel_noise_mps2 ** 2
        self.h_lo, self.h_hi = cfg.thrust_range_norm
        self.reset(hover_thrust_init_norm)

    def reset(self, hover_thrust_norm: float) -> None:
        self.hover_thrust_norm = _clamp(hover_thrust_norm, self.h_lo, self.h_hi)
        self.var = 0.1 ** 2      # initial uncertainty, as PX4 (HTE_HT_ERR_INIT 0.1)

    def update(self, thrust_up_norm: float, accel_up_mps2: float, dt_s: float,
               g: float = 9.81) -> float:
        """Fuse one (vertical thrust, measured upward acceleration) pair; returns h."""
        self.var += self.q_var_per_s * dt_s
        h = self.hover_thrust_norm
        pred = g * thrust_up_norm / h - g
        jac = -g * thrust_up_norm / (h * h)
        s = jac * self.var * jac + self.r_var
        k = self.var * jac / s
        innov = accel_up_mps2 - pred
        # gate outliers like PX4 (HTE_ACC_GATE 3 sigma)
        if innov * innov > 9.0 * s:
            return h
        self.hover_thrust_norm = _clamp(h + k * innov, self.h_lo, self.h_hi)
        self.var = max((1.0 - k * jac) * self.var, 1e-8)
        return self.hover_thrust_norm


class PositionController:
    """Position/velocity setpoints -> attitude target + normalized thrust (see module doc)."""

    def __init__(self, cfg: PosCfg, g: float = 9.81):
        self.cfg = cfg
        self.g = g
        self.reset()

    def reset(self) -> None:
        self.vel_int = [0.0, 0.0, 0.0]          # velocity-error integral (m/s^2 contribution)
        self.vel_prev = None
        self.vel_dot_f = [0.0, 0.0, 0.0]
        self.vel_sp_mps = (0.0, 0.0, 0.0)
        self.acc_sp_mps2 = (0.0, 0.0, 0.0)
        self.saturated = False

    def velocity_setpoint(self, pos_sp: tuple | None, vel_ff: tuple, pos: tuple) -> tuple:
        """``v_sp = v_ff + K_p (p_sp - p)``, axis by axis (NaN/None position: velocity only)."""
        c = self.cfg
        vs = list(vel_ff)
        if pos_sp is not None:
            for i, kp in ((0, c.xy_p_per_s), (1, c.xy_p_per_s), (2, c.z_p_per_s)):
                if math.isfinite(pos_sp[i]):
                    vs[i] += kp * (pos_sp[i] - pos[i])
        # xy speed limit keeps the direction; z limits differ up (negative) and down
        h = math.hypot(vs[0], vs[1])
        if h > c.xy_vel_max_mps:
            k = c.xy_vel_max_mps / h
            vs[0] *= k
            vs[1] *= k
        vs[2] = _clamp(vs[2], -c.z_vel_max_up_mps, c.z_vel_max_down_mps)
        return vs[0], vs[1], vs[2]

    def update(self, pos_sp: tuple | None, vel_ff: tuple, yaw_sp_rad: float, pos: tuple,
               vel: tuple, hover_thrust_norm: float, dt_s: float) -> tuple[tuple, float]:
        """One control step; returns (attitude target quaternion, normalized thrust)."""
        c = self.cfg
        g = self.g
        vs = self.velocity_setpoint(pos_sp, vel_ff, pos)
        self.vel_sp_mps = vs
        # D on measured velocity, low-passed (vel comes from a noisy RTK)
        if self.vel_prev is None:
            self.vel_prev = tuple(vel)
        a_lp = 1.0 - math.exp(-dt_s / 0.1)
        for i in range(3):
            d = (vel[i] - self.vel_prev[i]) / dt_s
            self.vel_dot_f[i] += a_lp * (d - self.vel_dot_f[i])
        self.vel_prev = tuple(vel)
        gains = ((c.xy_vel_p_acc, c.xy_vel_i_acc, c.xy_vel_d_acc),) * 2 + (
            (c.z_vel_p_acc, c.z_vel_i_acc, c.z_vel_d_acc),)
        acc = [0.0, 0.0, 0.0]
        err = [vs[i] - vel[i] for i in range(3)]
        for i in range(3):
            kp, ki, kd = gains[i]
            acc[i] = kp * err[i] + self.vel_int[i] - kd * self.vel_dot_f[i]
        # thrust vector (PX4 _accelerationControl)
        bx, by, bz = limit_tilt_vector(-acc[0], -acc[1], g, c.tilt_max_rad)
        thrust = (hover_thrust_norm - acc[2] * hover_thrust_norm / g) / bz
        thr_sat = thrust > c.thrust_max_norm or thrust < c.thrust_min_norm
        thrust = _clamp(thrust, c.thrust_min_norm, c.thrust_max_norm)
        # integrate with anti-windup: z stops while thrust saturates in the error's direction;
        # xy integrals are bounded to what the tilt limit can use
        for i in range(3):
            ki = gains[i][1]
            if ki <= 0.0:
                continue
            if i == 2 and thr_sat and ((err[2] < 0.0) == (thrust >= c.thrust_max_norm)):
                continue
            lim = g * math.tan(c.tilt_max_rad) if i < 2 else g
            self.vel_int[i] = _clamp(self.vel_int[i] + ki * err[i] * dt_s, -lim, lim)
        self.acc_sp_mps2 = (acc[0], acc[1], acc[2])
        self.saturated = thr_sat
        return quat.from_tilt_vector_and_yaw((bx, by, bz), yaw_sp_rad), thrust
