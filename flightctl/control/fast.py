"""The 50 Hz hot path in scalar Python: Kalman update, RM-ISMC, Kalman predict for one axis.

Numerically the same as :class:`~flightctl.control.kalman.SteadyStateKalman` followed by
:class:`~flightctl.control.ismc.RmIsmc` (tests hold them to 1e-12), but with every matrix
unrolled into float constants captured once: at 4x4 sizes numpy's per-call overhead
(~1 us per operation) dominates the arithmetic, and the hot path allocates nothing but floats.

The options beyond the paper cost only where a gains file asks for them: the predictor over
the attitude dead time (``[model] t_delay_s``), the feed-forward law's target map and
``u_ff`` (``[reference_model] feedforward``, otherwise ``X_t = X_m`` and ``u_ff = K1 r``) and
hedging (``[reference_model] hedge``: the reference advances in :meth:`predict`, once the
command actually sent is known, and while the vehicle is held at a limit the reference's
velocity and acceleration are the vehicle's).
"""

from __future__ import annotations

from math import isfinite


class RmIsmcAxisTick:
    """One horizontal axis: ``tick(theta_meas_rad, v_meas_mps, target_mps) -> u_rad``.

    Per call: measurement update ``x += M (z - H x)`` (eq. 9), RM-ISMC on the posterior
    (eq. 18-23; with a dead time on the posterior predicted over it), reference-model advance,
    then ``x = Phi x + Gamma u`` (eq. 8) with the limited command. When the vehicle limits the
    command further (tilt, tilt rate), call ``tick(..., predict=False)`` and then :meth:`predict`
    with what was actually sent, so the filter models the real input (and, with hedging, the
    reference is denied what the vehicle was). ``v_valid=False`` (no new velocity sample this
    tick) updates on the attitude alone: the filter predicts across the missing sample.
    Diagnostics of the last tick are kept in attributes (``x_post`` the posterior estimate,
    ``x`` the prior for the next tick, ``x_m``, ``sigma``, ``u_eq_rad``, ``u_unlimited_rad``, ``e_i``, ``ub``
    the commands in flight, newest first) for the flight record.
    """

    __slots__ = ("_k", "_t", "_p", "_design", "_delay", "_ff", "_hedge", "_n", "x", "x_post", "x_m", "e_i", "sigma",
                 "u_eq_rad", "u_unlimited_rad", "v_ref_mps", "ub", "_pending_r", "limited", "_bias_gain", "u_bias_rad")

    def __init__(self, design):
        self._design = design
        d, ref, srf, m, law = design.discrete, design.reference, design.surface, design.kalman_m, design.law
        dl = design.delay
        phi = d.phi.tolist()
        phm, gmm = ref.phi_m.tolist(), ref.gamma_m[:, 0].tolist()
        s, s_as = srf.s.tolist(), srf.s_as.tolist()
        self._delay = dl.delay_s > 0.0
        self._n = dl.ticks if self._delay else 0
        self._ff = bool(law.feedforward)
        self._hedge = bool(law.hedge)
        gam0 = (dl.gamma0 if self._delay else d.gamma[:, 0]).tolist()
        gam1 = dl.gamma1.tolist() if self._delay else [0.0, 0.0, 0.0, 0.0]
        self._k = (
            *(v for row in phi for v in row), *gam0,
            *(v for row in m.tolist() for v in row),
            *(v for row in phm for v in row), *gmm,
            *s, *s_as[:3],
            law.ff_r, *law.state_gain.tolist(),
            1.0 / srf.sb, srf.c / srf.sb, srf.delta, design.gains.ismc.u_max_rad, design.dt_s,
            -s[3] / srf.sb, 1.0 if design.gains.ismc.integrate_innovation else 0.0,
            *gam1,
        )
        # feed-forward law: theta_t = t01 a_m + t02 v_m (X_t = [theta_t, a_m, v_m]), u_ff = ff . X_m + K1 r
        tx = law.target_x
        self._t = (float(tx[0, 1]), float(tx[0, 2]), *law.ff_x.tolist())
        # predictor over the dead time: rows theta, a, v of pred_x (3x4) and pred_u (3 x (n+1))
        self._p = (tuple(tuple(r) for r in dl.pred_x[:3].tolist()), tuple(tuple(r) for r in dl.pred_u[:3].tolist()))
        # the attitude loop's tilt bias: learnt from the attitude innovation, fed forward (KalmanParams)
        tau = design.gains.kalman.tilt_bias_tau_s
        self._bias_gain = design.dt_s / tau / design.gains.model.k_att if tau > 0.0 else 0.0
        self.reset()

    def reset(self) -> None:
        self.x = [0.0, 0.0, 0.0, 0.0]
        self.x_post = [0.0, 0.0, 0.0, 0.0]
        self.x_m = [0.0, 0.0, 0.0]
        self.e_i = 0.0
        self.sigma = 0.0
        self.u_eq_rad = 0.0
        self.u_unlimited_rad = 0.0
        self.v_ref_mps = 0.0
        self.ub = [0.0] * (self._n + 1)
        self._pending_r = 0.0
        self.limited = False  # the last command sent was limited (hedging: the reference follows the vehicle)
        self.u_bias_rad = 0.0  # the command the attitude loop loses (its tilt bias), fed forward

    def start(self, x0, v_mps: float, u_now: float) -> None:
        """Take over bumplessly: the estimate ``x0`` (prior), every command in flight ``u_now``, the
        reference at rest at ``v_mps`` (the paper's law: ``[0, 0, v]`` as before; the feed-forward
        law: its steady state, so ``u_ff`` starts at the attitude that holds ``v``), and the integral
        so that the next command continues ``u_now``."""
        self.reset()
        self.x = [float(v) for v in x0]
        self.ub = [float(u_now)] * (self._n + 1)
        if self._ff:
            self.x_m = [float(v) for v in self._design.reference.steady_state(v_mps)]
        else:
            self.x_m = [0.0, 0.0, float(v_mps)]
        self.hold_output(u_now)

    def carry_from(self, other: "RmIsmcAxisTick") -> None:
        """Continue ``other``'s flight on this design (the same law with another dead time): the estimate,
        the reference, the integral and the commands in flight carried over (a longer buffer holds the
        oldest command further back, a shorter one drops the oldest)."""
        self.x, self.x_post, self.x_m = list(other.x), list(other.x_post), list(other.x_m)
        self.e_i, self.sigma, self.u_eq_rad, self.u_unlimited_rad = other.e_i, other.sigma, other.u_eq_rad, other.u_unlimited_rad
        self.v_ref_mps, self._pending_r, self.limited = other.v_ref_mps, other._pending_r, other.limited
        self.u_bias_rad = other.u_bias_rad
        ub, n = list(other.ub), self._n + 1
        self.ub = (ub + [ub[-1]] * n)[:n]

    def _predicted(self, x) -> list[float]:
        """[theta, a, v] when the next command acts: the estimate ``x`` pushed over the dead time."""
        if not self._delay:
            return [x[0], x[1], x[2]]
        px, pu = self._p
        ub = self.ub
        return [sum(a * b for a, b in zip(px[i], x)) + sum(a * b for a, b in zip(pu[i], ub)) for i in range(3)]

    def hold_output(self, u_rad: float) -> None:
        """Preload the integral so that the next command continues ``u_rad`` (bumpless)."""
        from flightctl.control.ismc import integral_for_output

        ref, srf, law = self._design.reference, self._design.surface, self._design.law
        self.e_i = integral_for_output(u_rad, self._predicted(self.x), self.x_m, self.x_m[2], srf.s, srf.s_as, srf.sb,
                                       law.ff_r, law.state_gain, srf.c, srf.delta, law.target_x, law.ff_x)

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
         du_de_i, innovation_weight, *_) = self._k
        if not (isfinite(theta_meas_rad) and isfinite(v_meas_mps) and isfinite(target_mps)):
            # refuse before touching the state: one bad sample must not poison the filter
            raise ValueError("non-finite measurement or target")
        x0, x1, x2, x3 = self.x
        # eq. (9): measurement update with the fixed gain
        y0 = theta_meas_rad - x0
        if self._bias_gain:  # the vehicle tilts more than the model said: it loses less of the command
            # bounded to half the tilt limit: more is not a loop's bias but a failing vehicle (a stuck attitude)
            bound = 0.5 * u_max
            self.u_bias_rad = min(max(self.u_bias_rad + self._bias_gain * y0, -bound), bound)
        y1 = v_meas_mps - x3 if v_valid else 0.0
        x0 = x0 + (m00 * y0 + m01 * y1)
        x1 = x1 + (m10 * y0 + m11 * y1)
        x2 = x2 + (m20 * y0 + m21 * y1)
        x3 = x3 + (m30 * y0 + m31 * y1)
        # the state the command will meet (the posterior itself without a dead time)
        if self._delay:
            c0, c1, c2 = self._predicted((x0, x1, x2, x3))
        else:
            c0, c1, c2 = x0, x1, x2
        # eq. (18)-(23) on e = X3 - X_t
        if self.limited:  # hedging, held at the limit: the reference is where the vehicle is
            self.x_m = [self.x_m[0], c1, c2]
        xm0, xm1, xm2 = self.x_m
        if self._ff:
            t01, t02, ff0, ff1, ff2 = self._t
            e0, e1, e2 = c0 - (t01 * xm1 + t02 * xm2), c1 - xm1, c2 - xm2
            u_ff = (ff0 * xm0 + ff1 * xm1 + ff2 * xm2) + k1 * target_mps
        else:
            e0, e1, e2 = c0 - xm0, c1 - xm1, c2 - xm2
            u_ff = k1 * target_mps
        e_i = self.e_i
        sigma = s0 * e0 + s1 * e1 + s2 * e2 + s3 * e_i
        u_eq = -(sa0 * e0 + sa1 * e1 + sa2 * e2) * inv_sb + (k20 * c0 + k21 * c1 + k22 * c2) + u_ff
        u = u_eq + -c_sb * sigma / (abs(sigma) + delta)
        u_lim = -u_max if u < -u_max else (u_max if u > u_max else u)
        residual = v_meas_mps - x3 if v_valid else 0.0  # measured minus estimated delayed velocity
        inc = dt * (e2 + innovation_weight * residual)
        if not (u != u_lim and (u - u_lim) * du_de_i * inc > 0.0):  # anti-windup
            self.e_i = e_i + inc
        if self._hedge:
            self._pending_r = target_mps  # the reference advances in predict(), with the command sent
        else:  # reference model advance with the target held
            self.x_m = [p00 * xm0 + p01 * xm1 + p02 * xm2 + h0 * target_mps,
                        p10 * xm0 + p11 * xm1 + p12 * xm2 + h1 * target_mps,
                        p20 * xm0 + p21 * xm1 + p22 * xm2 + h2 * target_mps]
        self.x_post = [x0, x1, x2, x3]
        self.sigma = sigma
        self.u_eq_rad = u_eq
        self.u_unlimited_rad = u
        self.v_ref_mps = xm2
        if self._bias_gain:  # send what the vehicle needs to fly u_lim; the filter is told u_lim
            u_cmd = u_lim - self.u_bias_rad
            u_cmd = -u_max if u_cmd < -u_max else (u_max if u_cmd > u_max else u_cmd)
        else:
            u_cmd = u_lim
        if predict:
            self.predict(u_cmd)
        return u_cmd

    def predict(self, u_sent_rad: float) -> None:
        """Eq. (8): ``x = Phi x + Gamma u`` from the posterior, with the command actually sent (with a
        dead time, ``Gamma_0 u[k-n] + Gamma_1 u[k-n-1]`` from the commands in flight); with hedging,
        the reference advances on ``r - (u - u_sent) / K1``. With a tilt bias learnt, the model's input
        is what the vehicle flies of the command: ``u_sent + u_bias``."""
        k = self._k
        u_sent_rad = u_sent_rad + self.u_bias_rad
        if self._hedge:
            xm0, xm1, xm2 = self.x_m
            self.limited = abs(self.u_unlimited_rad - u_sent_rad) > 1e-9
            r = self._pending_r - (self.u_unlimited_rad - u_sent_rad) / k[47]
            self.x_m = [k[28] * xm0 + k[29] * xm1 + k[30] * xm2 + k[37] * r,
                        k[31] * xm0 + k[32] * xm1 + k[33] * xm2 + k[38] * r,
                        k[34] * xm0 + k[35] * xm1 + k[36] * xm2 + k[39] * r]
        x0, x1, x2, x3 = self.x_post
        if self._delay:
            ub = self.ub
            oldest = ub[-1]
            ub = [u_sent_rad] + ub[:-1]
            self.ub = ub
            u0 = ub[self._n]
            self.x = [k[0] * x0 + k[1] * x1 + k[2] * x2 + k[3] * x3 + (k[16] * u0 + k[58] * oldest),
                      k[4] * x0 + k[5] * x1 + k[6] * x2 + k[7] * x3 + (k[17] * u0 + k[59] * oldest),
                      k[8] * x0 + k[9] * x1 + k[10] * x2 + k[11] * x3 + (k[18] * u0 + k[60] * oldest),
                      k[12] * x0 + k[13] * x1 + k[14] * x2 + k[15] * x3 + (k[19] * u0 + k[61] * oldest)]
            return
        self.ub = [u_sent_rad]
        self.x = [k[0] * x0 + k[1] * x1 + k[2] * x2 + k[3] * x3 + k[16] * u_sent_rad,
                  k[4] * x0 + k[5] * x1 + k[6] * x2 + k[7] * x3 + k[17] * u_sent_rad,
                  k[8] * x0 + k[9] * x1 + k[10] * x2 + k[11] * x3 + k[18] * u_sent_rad,
                  k[12] * x0 + k[13] * x1 + k[14] * x2 + k[15] * x3 + k[19] * u_sent_rad]
