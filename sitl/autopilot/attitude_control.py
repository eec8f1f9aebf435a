"""PX4-like onboard attitude controller: attitude P loop -> body-rate PID -> torque (N m).

* attitude loop (PX4 ``AttitudeControl``): ``q_e = q^-1 q_sp`` (body frame, short way round),
  ``e = 2 sign(q_e,w) q_e,xyz`` (rad, small-angle rotation vector), ``w_sp = K_att e``,
  limited to ``rate_max``.
* rate loop (PX4 ``RateControl``): ``tau = Kp (w_sp - w) + I - Kd dw_f/dt``, with the D term on
  the low-passed measured rate, ``I += Ki (w_sp - w) dt`` clamped to ``+-int_lim`` and frozen
  while the mixer saturates (anti-windup), reset while landed.

Gains are absolute (N m per rad/s), not scaled by the inertia: with the same gains a heavier
or larger vehicle responds more slowly, as a real airframe flown on unchanged PX4 gains does.
The closed-loop roll response to an attitude step is close to a first-order lag
``K_att / (T_att s + 1)``; tests/sitl/test_attitude_fit.py measures K_att and T_att.
"""

from __future__ import annotations

import math

from ..physics import quat
from ..physics.config import AttitudeControl as AttCfg


class AttitudeController:
    def __init__(self, cfg: AttCfg, dt_s: float):
        self.cfg = cfg
        self.dt_s = dt_s
        self.kp_att = tuple(cfg.att_p_per_s)
        self.kp = tuple(cfg.rate_p_nm_s)
        self.ki = tuple(cfg.rate_i_nm)
        self.kd = tuple(cfg.rate_d_nm_s2)
        self.int_lim = tuple(cfg.rate_int_lim_nm)
        self.rate_max = tuple(cfg.rate_max_radps)
        # one-pole low-pass on the rate used by the D term
        self.d_alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.rate_d_cutoff_hz * dt_s)
        self.reset()

    def reset(self) -> None:
        """Clear integrators, filters and feed-forward (on arming, on the ground)."""
        self.integral_nm = [0.0, 0.0, 0.0]
        self.rate_filt = [0.0, 0.0, 0.0]
        self.rate_sp_radps = (0.0, 0.0, 0.0)
        self.rate_ff_radps = (0.0, 0.0, 0.0)

    def rate_setpoint(self, q: tuple, q_sp: tuple) -> tuple[float, float, float]:
        """Body-rate setpoint (rad/s) from the attitude error, ``K_att * 2 q_e,xyz``."""
        _, ex, ey, ez = qe = quat.mul(quat.conj(q), q_sp)
        k = 2.0 if qe[0] >= 0.0 else -2.0
        out = []
        for kp, e, lim in zip(self.kp_att, (ex, ey, ez), self.rate_max):
            r = kp * k * e
            out.append(lim if r > lim else (-lim if r < -lim else r))
        return out[0], out[1], out[2]

    def rate_control(self, rate_sp: tuple, rate: tuple, saturated: bool,
                     landed: bool) -> tuple[float, float, float]:
        """Torque (N m) from the rate PID; see module doc. (Three axes written out: this runs
        at the control rate and a Python loop over them costs more than the arithmetic.)"""
        inv_dt = 1.0 / self.dt_s
        a = self.d_alpha
        f = self.rate_filt
        i = self.integral_nm
        kp, ki, kd = self.kp, self.ki, self.kd
        ex, ey, ez = rate_sp[0] - rate[0], rate_sp[1] - rate[1], rate_sp[2] - rate[2]
        # one-pole low-pass of the measured rate; the D term acts on its change (not on e)
        sx, sy, sz = a * (rate[0] - f[0]), a * (rate[1] - f[1]), a * (rate[2] - f[2])
        f[0] += sx
        f[1] += sy
        f[2] += sz
        if landed:
            i[0] = i[1] = i[2] = 0.0
        elif not saturated:
            dt = self.dt_s
            lim = self.int_lim
            for k, e in ((0, ex), (1, ey), (2, ez)):
                v = i[k] + ki[k] * e * dt
                i[k] = lim[k] if v > lim[k] else (-lim[k] if v < -lim[k] else v)
        return (kp[0] * ex + i[0] - kd[0] * sx * inv_dt,
                kp[1] * ey + i[1] - kd[1] * sy * inv_dt,
                kp[2] * ez + i[2] - kd[2] * sz * inv_dt)

    def update(self, q: tuple, rate: tuple, q_sp: tuple, saturated: bool,
               landed: bool) -> tuple[float, float, float]:
        """One control step: attitude target + estimate -> torque demand (N m)."""
        r = self.rate_setpoint(q, q_sp)
        ff = self.rate_ff_radps
        self.rate_sp_radps = (r[0] + ff[0], r[1] + ff[1], r[2] + ff[2])
        return self.rate_control(self.rate_sp_radps, rate, saturated, landed)
