"""The 50 Hz hot path in scalar Python: Kalman update, RM-ISMC, Kalman predict for one axis.

Numerically the same as :class:`~flightctl.control.kalman.SteadyStateKalman` followed by
:class:`~flightctl.control.ismc.RmIsmc` (tests hold them to 1e-12), but with every matrix
unrolled into float constants captured once: at 4x4 sizes numpy's per-call overhead
(~1 us per operation) dominates the arithmetic, and the hot path allocates nothing but floats.
"""

from __future__ import annotations

from math import isfinite


class RmIsmcAxisTick:
    """One horizontal axis: ``tick(theta_meas_rad, v_meas_mps, target_mps) -> u_rad``.

    Per call: measurement update ``x += M (z - H x)`` (eq. 9), RM-ISMC on the posterior
    (eq. 18-23), reference-model advance, then ``x = Phi x + Gamma u`` (eq. 8) with the
    limited command. When the vehicle limits the command further (tilt, tilt rate), call
    ``tick(..., predict=False)`` and then :meth:`predict` with what was actually sent, so the
    filter models the real input. ``v_valid=False`` (no new velocity sample this tick)
    updates on the attitude alone: the filter predicts across the missing sample. Diagnostics of the last tick are kept in attributes
    (``x_post`` the posterior estimate, ``x`` the prior for the next tick, ``x_m``, ``sigma``, ``u_unlimited_rad``, ``e_i``) for the flight record.
    """

    __slots__ = ("_k", "_design", "x", "x_post", "x_m", "e_i", "sigma", "u_unlimited_rad", "v_ref_mps")

    def __init__(self, design):
        self._design = design
        d, ref, srf, m = design.discrete, design.reference, design.surface, design.kalman_m
        phi, gam = d.phi.tolist(), d.gamma[:, 0].tolist()
        phm, gmm = ref.phi_m.tolist(), ref.gamma_m[:, 0].tolist()
        s, s_as = srf.s.tolist(), srf.s_as.tolist()
        self._k = (
            *(v for row in phi for v in row), *gam,
            *(v for row in m.tolist() for v in row),
            *(v for row in phm for v in row), *gmm,
            *s, *s_as[:3],
            ref.k1, *ref.k2.tolist(),
            1.0 / srf.sb, srf.c / srf.sb, srf.delta, design.gains.ismc.u_max_rad, design.dt_s,
            -s[3] / srf.sb, 1.0 if design.gains.ismc.integrate_innovation else 0.0,
        )
        self.reset()

    def reset(self) -> None:
        self.x = [0.0, 0.0, 0.0, 0.0]
        self.x_post = [0.0, 0.0, 0.0, 0.0]
        self.x_m = [0.0, 0.0, 0.0]
        self.e_i = 0.0
        self.sigma = 0.0
        self.u_unlimited_rad = 0.0
        self.v_ref_mps = 0.0

    def hold_output(self, u_rad: float) -> None:
        """Preload the integral so that the next command continues ``u_rad`` (bumpless)."""
        from flightctl.control.ismc import integral_for_output

        ref, srf = self._design.reference, self._design.surface
        self.e_i = integral_for_output(u_rad, self.x[:3], self.x_m, self.x_m[2], srf.s, srf.s_as, srf.sb, ref.k1,
                                       ref.k2, srf.c, srf.delta)

    def tick(self, theta_meas_rad: float, v_meas_mps: float, target_mps: float,
             v_valid: bool = True, predict: bool = True) -> float:
        (f00, f01, f02, f03, f10, f11, f12, f13, f20, f21, f22, f23, f30, f31, f32, f33,
         g0, g1, g2, g3,
         m00, m01, m10, m11, m20, m21, m30, m31,
         p00, p01, p02, p10, p11, p12, p20, p21, p22,
         h0, h1, h2,
         s0, s1, s2, s3, sa0, sa1, sa2,
         k1, k20, k21, k22,
         inv_sb, c_sb, delta, u_max, dt,
         du_de_i, innovation_weight) = self._k
        if not (isfinite(theta_meas_rad) and isfinite(v_meas_mps) and isfinite(target_mps)):
            # refuse before touching the state: one bad sample must not poison the filter
            raise ValueError("non-finite measurement or target")
        x0, x1, x2, x3 = self.x
        # eq. (9): measurement update with the fixed gain
        y0 = theta_meas_rad - x0
        y1 = v_meas_mps - x3 if v_valid else 0.0
        x0 = x0 + (m00 * y0 + m01 * y1)
        x1 = x1 + (m10 * y0 + m11 * y1)
        x2 = x2 + (m20 * y0 + m21 * y1)
        x3 = x3 + (m30 * y0 + m31 * y1)
        # eq. (18)-(23) on e = X3 - X_m
        xm0, xm1, xm2 = self.x_m
        e0, e1, e2 = x0 - xm0, x1 - xm1, x2 - xm2
        e_i = self.e_i
        sigma = s0 * e0 + s1 * e1 + s2 * e2 + s3 * e_i
        u_eq = -(sa0 * e0 + sa1 * e1 + sa2 * e2) * inv_sb + (k20 * x0 + k21 * x1 + k22 * x2) + k1 * target_mps
        u = u_eq + -c_sb * sigma / (abs(sigma) + delta)
        u_lim = -u_max if u < -u_max else (u_max if u > u_max else u)
        residual = v_meas_mps - x3 if v_valid else 0.0  # measured minus estimated delayed velocity
        inc = dt * (e2 + innovation_weight * residual)
        if not (u != u_lim and (u - u_lim) * du_de_i * inc > 0.0):  # anti-windup
            self.e_i = e_i + inc
        # reference model advance with the target held
        self.x_m = [p00 * xm0 + p01 * xm1 + p02 * xm2 + h0 * target_mps,
                    p10 * xm0 + p11 * xm1 + p12 * xm2 + h1 * target_mps,
                    p20 * xm0 + p21 * xm1 + p22 * xm2 + h2 * target_mps]
        self.x_post = [x0, x1, x2, x3]
        self.sigma = sigma
        self.u_unlimited_rad = u
        self.v_ref_mps = xm2
        if predict:
            self.predict(u_lim)
        return u_lim

    def predict(self, u_sent_rad: float) -> None:
        """Eq. (8): ``x = Phi x + Gamma u`` from the posterior, with the command actually sent."""
        k = self._k
        x0, x1, x2, x3 = self.x_post
        self.x = [k[0] * x0 + k[1] * x1 + k[2] * x2 + k[3] * x3 + k[16] * u_sent_rad,
                  k[4] * x0 + k[5] * x1 + k[6] * x2 + k[7] * x3 + k[17] * u_sent_rad,
                  k[8] * x0 + k[9] * x1 + k[10] * x2 + k[11] * x3 + k[18] * u_sent_rad,
                  k[12] * x0 + k[13] * x1 + k[14] * x2 + k[15] * x3 + k[19] * u_sent_rad]
