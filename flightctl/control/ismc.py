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

Beyond the paper (:class:`flightctl.design.surface.TrackingLaw`): with ``feedforward`` the error is
taken against the reference's physically consistent state ``X_t`` and ``u_ff`` replaces
``K2 X3 + K1 r``; with ``hedge`` the reference model is driven by ``r - (u - u_sent) / K1``.
"""

from __future__ import annotations

import numpy as np

from flightctl.control.base import AxisCommand, clip, integrate_unless_winding
from flightctl.control.reference_model import ReferenceModelState


def integral_for_output(u_rad: float, x3, x_m, r_mps: float, s, s_as, sb: float, k1: float, k2, c: float,
                        delta: float, target_x=None, ff_x=None) -> float:
    """The error integral e_i that makes eq. (23) output ``u_rad`` now (bumpless transfer).

    Taking over a vehicle that already holds an attitude (e.g. against wind), the integral
    starts where the law reproduces that attitude instead of at zero: from
    ``u = u_eq - (c / S B_s) f(sigma)`` solve ``f``, invert ``f = sigma / (|sigma| + delta)``
    (limited to |f| <= 0.95), then ``e_i = (sigma - S_{1:3} e) / s_3``.
    """
    x3, x_m, s, s_as, k2 = (np.asarray(v, dtype=float) for v in (x3, x_m, s, s_as, k2))
    e = x3 - (x_m if target_x is None else np.asarray(target_x, float) @ x_m)
    u_eq = -float(s_as[:3] @ e) / sb + float(k2 @ x3) + k1 * r_mps
    if ff_x is not None:
        u_eq += float(np.asarray(ff_x, float) @ x_m)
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
        target_x: np.ndarray | None = None,
        ff_x: np.ndarray | None = None,
        hedge: bool = False,
    ):
        """``k1`` multiplies ``r`` and ``k2`` the state in ``u_eq`` (the paper's K1 and K2; for the
        feed-forward law K1 and 0), ``target_x`` maps the reference state to the tracked one and
        ``ff_x`` adds ``ff_x X_m`` (both absent: the paper)."""
        self.reference = ReferenceModelState(phi_m, gamma_m)
        self.k1, self.k2 = float(k1), np.asarray(k2, float)
        self.target_x = np.eye(3) if target_x is None else np.asarray(target_x, float)
        self.ff_x = np.zeros(3) if ff_x is None else np.asarray(ff_x, float)
        self.hedge, self.hedge_k1 = bool(hedge), float(k1)
        self.limited = False  # the last command sent was limited (hedging: the reference follows the vehicle)
        self._pending = None
        self.s, self.s_as, self.sb = np.asarray(s, float), np.asarray(s_as, float), float(sb)
        self.c, self.delta, self.u_max_rad, self.dt_s = float(c), float(delta), float(u_max_rad), float(dt_s)
        self.integrate_innovation = integrate_innovation
        self.e_i = 0.0

    @classmethod
    def from_design(cls, design) -> "RmIsmc":
        ref, srf, g, law = design.reference, design.surface, design.gains, design.law
        return cls(ref.phi_m, ref.gamma_m, law.ff_r, law.state_gain, srf.s, srf.s_as, srf.sb, srf.c, srf.delta,
                   g.ismc.u_max_rad, design.dt_s, g.ismc.integrate_innovation, law.target_x, law.ff_x, law.hedge)

    def reset(self, x_m0: np.ndarray | None = None) -> None:
        self.reference.reset(x_m0)
        self.e_i = 0.0
        self.limited = False
        self._pending = None

    def hold_output(self, u_rad: float, estimate: np.ndarray) -> None:
        """Preload the integral so that the next command continues ``u_rad`` (bumpless)."""
        self.e_i = integral_for_output(u_rad, estimate[:3], self.reference.x, float(self.reference.x[2]), self.s,
                                       self.s_as, self.sb, self.k1, self.k2, self.c, self.delta, self.target_x,
                                       self.ff_x)

    def step(self, estimate: np.ndarray, target_mps: float, v_meas_mps: float | None = None,
             defer_reference: bool = False) -> AxisCommand:
        """``estimate`` = [theta, a, v, v_d] (with a dead time, [theta, a, v] predicted over it, see
        :meth:`SteadyStateKalman.control_estimate`); ``v_meas_mps`` the measured (delayed) velocity
        this tick, used only with ``integrate_innovation`` (None: no new sample).
        ``defer_reference``: with hedging, leave the reference where it is until
        :meth:`advance_reference` says what the vehicle was actually sent (a further limit)."""
        x3 = np.asarray(estimate[:3], dtype=float)
        if not (np.all(np.isfinite(x3)) and np.isfinite(target_mps)):
            raise ValueError("non-finite estimate or target")
        if self.hedge and self.limited:
            # the vehicle was held at its limit: the reference is where the vehicle is (its velocity
            # and acceleration), so no error builds up against a reference the vehicle could not fly
            self.reference.x[1:] = x3[1:]
        x_m = self.reference.x.copy()
        e_s = np.empty(4)
        e_s[:3] = x3 - self.target_x @ x_m
        e_s[3] = self.e_i
        sigma = float(self.s @ e_s)
        u_eq = (-float(self.s_as @ e_s) / self.sb + float(self.k2 @ x3) + float(self.ff_x @ x_m)
                + self.k1 * target_mps)
        u_sw = -self.c / self.sb * sigma / (abs(sigma) + self.delta)
        u = u_eq + u_sw
        u_lim = clip(u, self.u_max_rad)
        # du/de_i = -c/(S B_s) f'(sigma) s3 with f' > 0: only its sign matters here
        du_de_i = -self.s[3] / self.sb
        integrand = e_s[2]
        if self.integrate_innovation and v_meas_mps is not None:
            integrand += v_meas_mps - float(estimate[3])
        self.e_i = integrate_unless_winding(self.e_i, self.dt_s * integrand, du_de_i, u, u_lim)
        self._pending = (target_mps, u)
        if not (self.hedge and defer_reference):
            self.advance_reference(u_lim)
        return AxisCommand(u_lim, u, float(x_m[2]), x_m, sigma, u_eq)

    def advance_reference(self, u_sent_rad: float) -> None:
        """The reference's step for this tick (once per :meth:`step`; a second call does nothing):
        on the target, or with hedging on ``r - (u - u_sent) / K1`` (the reference is denied what
        the vehicle is denied)."""
        if self._pending is None:
            return
        target_mps, u = self._pending
        self._pending = None
        self.limited = self.hedge and abs(u - u_sent_rad) > 1e-9
        self.reference.advance(target_mps - (u - u_sent_rad) / self.hedge_k1 if self.hedge else target_mps)
