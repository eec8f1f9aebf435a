"""RM-ISMC: reference-model integral sliding mode control, eq. (15)-(23) (corrected).

With ``e = X3 - X_m`` (the paper prints X_m - X3; with that sign the loop diverges, see
docs/paper-corrections.md) and ``e_i`` the integral of ``v - v_m``::

    sigma = S e_s,            e_s = [e_theta, e_a, e_v, e_i]                  eq. (18)
    u_eq  = -(S B_s)^-1 S A_s e_s + K2 X3 + K1 r                              eq. (20)
    u_sw  = -c (S B_s)^-1 sigma / (|sigma| + delta)                           eq. (21)-(22)
    u     = sat(u_eq + u_sw, u_max)                                           eq. (23)

The integral is frozen while the output is saturated and integrating would deepen it.
With ``integrate_innovation`` the integrand gains the filter's velocity innovation
``v_meas - v_d_hat``: in steady state that integrates the measured error, so a biased
estimate (model mismatch) cannot leave a steady velocity error.
"""

from __future__ import annotations

import numpy as np

from flightctl.control.base import AxisCommand, clip, integrate_unless_winding
from flightctl.control.reference_model import ReferenceModelState


def integral_for_output(u_rad: float, x3, x_m, r_mps: float, s, s_as, sb: float, k1: float, k2, c: float,
                        delta: float) -> float:
    """The error integral e_i that makes eq. (23) output ``u_rad`` now (bumpless transfer).

    Taking over a vehicle that already holds an attitude (e.g. against wind), the integral
    starts where the law reproduces that attitude instead of at zero: from
    ``u = u_eq - (c / S B_s) f(sigma)`` solve ``f``, invert ``f = sigma / (|sigma| + delta)``
    (limited to |f| <= 0.95), then ``e_i = (sigma - S_{1:3} e) / s_3``.
    """
    x3, x_m, s, s_as, k2 = (np.asarray(v, dtype=float) for v in (x3, x_m, s, s_as, k2))
    e = x3 - x_m
    u_eq = -float(s_as[:3] @ e) / sb + float(k2 @ x3) + k1 * r_mps
    f = min(max((u_eq - u_rad) * sb / c, -0.95), 0.95)
    sigma = delta * f / (1.0 - abs(f))
    return (sigma - float(s[:3] @ e)) / float(s[3])


class RmIsmc:
    """One horizontal axis of RM-ISMC; state is the reference model and the error integral."""

    def __init__(
        self,
        phi_m: np.ndarray,
        gamma_m: np.ndarray,
        k1: float,
        k2: np.ndarray,
        s: np.ndarray,
        s_as: np.ndarray,
        sb: float,
        c: float,
        delta: float,
        u_max_rad: float,
        dt_s: float,
        integrate_innovation: bool = False,
    ):
        self.reference = ReferenceModelState(phi_m, gamma_m)
        self.k1, self.k2 = float(k1), np.asarray(k2, float)
        self.s, self.s_as, self.sb = np.asarray(s, float), np.asarray(s_as, float), float(sb)
        self.c, self.delta, self.u_max_rad, self.dt_s = float(c), float(delta), float(u_max_rad), float(dt_s)
        self.integrate_innovation = integrate_innovation
        self.e_i = 0.0

    @classmethod
    def from_design(cls, design) -> "RmIsmc":
        ref, srf, g = design.reference, design.surface, design.gains
        return cls(ref.phi_m, ref.gamma_m, ref.k1, ref.k2, srf.s, srf.s_as, srf.sb, srf.c, srf.delta,
                   g.ismc.u_max_rad, design.dt_s, g.ismc.integrate_innovation)

    def reset(self, x_m0: np.ndarray | None = None) -> None:
        self.reference.reset(x_m0)
        self.e_i = 0.0

    def hold_output(self, u_rad: float, estimate: np.ndarray) -> None:
        """Preload the integral so that the next command continues ``u_rad`` (bumpless)."""
        self.e_i = integral_for_output(u_rad, estimate[:3], self.reference.x, float(self.reference.x[2]), self.s,
                                       self.s_as, self.sb, self.k1, self.k2, self.c, self.delta)

    def step(self, estimate: np.ndarray, target_mps: float, v_meas_mps: float | None = None) -> AxisCommand:
        """``estimate`` = [theta, a, v, v_d]; ``v_meas_mps`` the measured (delayed) velocity
        this tick, used only with ``integrate_innovation`` (None: no new sample)."""
        x3 = np.asarray(estimate[:3], dtype=float)
        if not (np.all(np.isfinite(x3)) and np.isfinite(target_mps)):
            raise ValueError("non-finite estimate or target")
        x_m = self.reference.x.copy()
        e_s = np.empty(4)
        e_s[:3] = x3 - x_m
        e_s[3] = self.e_i
        sigma = float(self.s @ e_s)
        u_eq = -float(self.s_as @ e_s) / self.sb + float(self.k2 @ x3) + self.k1 * target_mps
        u_sw = -self.c / self.sb * sigma / (abs(sigma) + self.delta)
        u = u_eq + u_sw
        u_lim = clip(u, self.u_max_rad)
        # du/de_i = -c/(S B_s) f'(sigma) s3 with f' > 0: only its sign matters here
        du_de_i = -self.s[3] / self.sb
        integrand = e_s[2]
        if self.integrate_innovation and v_meas_mps is not None:
            integrand += v_meas_mps - float(estimate[3])
        self.e_i = integrate_unless_winding(self.e_i, self.dt_s * integrand, du_de_i, u, u_lim)
        self.reference.advance(target_mps)
        return AxisCommand(u_lim, u, float(x_m[2]), x_m, sigma)
