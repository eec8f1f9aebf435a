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

from . import quat
from .config import AttitudeControl as AttCfg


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
        """Torque (N m) from the rate PID; see module doc."""
        dt = self.dt_s
        a = self.d_alpha
        freeze = saturated or landed
        filt, integ = self.rate_filt, self.integral_nm
        tau = []
        for i, (sp, w, kp, ki, kd, lim) in enumerate(zip(rate_sp, rate, self.kp, self.ki,
                                                          self.kd, self.int_lim)):
            e = sp - w
            # one-pole low-pass of the measured rate; D acts on its change (not on e)
            step = a * (w - filt[i])
            filt[i] += step
            if landed:
                integ[i] = 0.0
            elif not freeze:
                v = integ[i] + ki * e * dt
                integ[i] = lim if v > lim else (-lim if v < -lim else v)
            tau.append(kp * e + integ[i] - kd * step / dt)
        return tau[0], tau[1], tau[2]

    def update(self, q: tuple, rate: tuple, q_sp: tuple, saturated: bool,
               landed: bool) -> tuple[float, float, float]:
        """One control step: attitude target + estimate -> torque demand (N m)."""
        r = self.rate_setpoint(q, q_sp)
        ff = self.rate_ff_radps
        self.rate_sp_radps = (r[0] + ff[0], r[1] + ff[1], r[2] + ff[2])
        return self.rate_control(self.rate_sp_radps, rate, saturated, landed)
