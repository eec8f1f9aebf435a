"""Offline design: the paper's steps 2-4 from a gains file.

Step 2, eq. (7)-(9): steady-state Kalman gain from the discrete algebraic Riccati equation.
Step 3, eq. (10)-(14): reference model ``A_m``, ``K1``, ``B_m = B3 K1`` and ``K2`` (least squares).
Step 4, eq. (15)-(23): the extended error system ``A_s, B_s`` and the sliding surface ``S``.
Method B (ref. [28], eq. 26-27): LQR gain ``F`` and ``G = (B^T B)^-1 B^T``.

Everything here is pure numpy/scipy and runs once, offline; the 50 Hz loop only uses the
matrices collected in :class:`Design`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from flightctl.gains import Gains, ModelParams
from flightctl.model import (DelayedInput, DiscreteModel, LinearModel, delayed_input, discretise, input_invariant,
                             velocity_model, zoh)

# Table 2's printed F for Method B, kept to show next to ours (it cannot be reproduced from
# the printed weights: see lqr_ismc_gain).
PAPER_LQR_F = (-0.0233, 0.0398, 0.0913)


@dataclass(frozen=True)
class ReferenceModel:
    """Eq. (10)-(14): ``X_m' = A_m X_m + B_m r``, ``v_m = C_m X_m`` with ``X_m = [theta_m, a_m, v_m]``.

    ``phi_m, gamma_m`` are its ZOH discretisation for a target held over one period.
    ``residual`` is the Frobenius norm of ``B3 K2 - (A_m - A3)``: eq. (12) has no exact
    solution because B3 is a single column.
    """

    a_m: np.ndarray
    b_m: np.ndarray
    c_m: np.ndarray
    k1: float
    k2: np.ndarray
    residual: float
    phi_m: np.ndarray
    gamma_m: np.ndarray

    def steady_state(self, r_mps: float) -> np.ndarray:
        """``X_m`` at rest for a constant target: ``-A_m^-1 B_m r``."""
        return -np.linalg.solve(self.a_m, self.b_m[:, 0]) * r_mps


@dataclass(frozen=True)
class SlidingSurface:
    """Eq. (17)-(22): ``sigma = S e_s`` on ``e_s = [e_theta, e_a, e_v, e_i]`` (e = X3 - X_m).

    ``sb = S B_s`` (scalar), ``s_as = S A_s`` (the row that u_eq needs), ``authority_rad`` the
    largest correction the bounded switch can add beyond u_eq, ``c / |S B_s|``.
    """

    s: np.ndarray
    a_s: np.ndarray
    b_s: np.ndarray
    sb: float
    s_as: np.ndarray
    c: float
    delta: float
    poles: np.ndarray

    @property
    def authority_rad(self) -> float:
        return self.c / abs(self.sb)


@dataclass(frozen=True)
class LqrIsmcDesign:
    """Method B: ``u = -F E - rho (G B)^-1 sign(sigma_r)``, E = X3 - [0, 0, r]."""

    f: np.ndarray  # 1x3 on [theta, a, v]
    f_reduced: np.ndarray  # 1x2 on [theta, v], the well-posed design
    g: np.ndarray  # 1x3, (B^T B)^-1 B^T
    rho: float


@dataclass(frozen=True)
class AuthorityCheck:
    """Switching authority against the steady-state attitude demand over the envelope."""

    authority_rad: float
    max_speed_mps: float
    masses_kg: tuple[float, ...]
    demand_rad: tuple[float, ...]  # attitude target the vehicle needs at max speed, per mass
    miss_rad: tuple[float, ...]  # what u_eq alone misses of that demand, per mass
    suggested_c: float

    @property
    def ok(self) -> bool:
        return max(abs(m) for m in self.miss_rad) < self.authority_rad


@dataclass(frozen=True)
class Design:
    """Everything the runtime and the simulations need, derived from one gains file."""

    gains: Gains
    model: LinearModel
    discrete: DiscreteModel
    reference: ReferenceModel
    surface: SlidingSurface
    kalman: KalmanDesign
    lqr: LqrIsmcDesign
    authority: AuthorityCheck
    warnings: tuple[str, ...] = field(default=())
    law: "TrackingLaw | None" = None
    delay: DelayedInput | None = None
    tuning: "ReferenceTuning | None" = None

    def __post_init__(self):
        if self.law is None:  # a Design built by hand (tests): the paper's law
            object.__setattr__(self, "law", paper_law(self.reference))
        if self.delay is None:
            object.__setattr__(self, "delay", delayed_input(self.model, self.discrete.dt_s, 0.0))

    @property
    def dt_s(self) -> float:
        return self.discrete.dt_s

    @property
    def kalman_m(self) -> np.ndarray:
        """4x2 innovation gain M of eq. (9)."""
        return self.kalman.m

    @property
    def kalman_p(self) -> np.ndarray:
        """4x4 steady-state prior covariance."""
        return self.kalman.p


def reference_model_matrix(k_m: tuple[float, float, float, float]) -> np.ndarray:
    """Eq. (11): ``A_m = [[k0, 0, 0], [k1, k2, k3], [0, 1, 0]]`` (k negative)."""
    k0, k1, k2, k3 = k_m
    return np.array([[k0, 0.0, 0.0], [k1, k2, k3], [0.0, 1.0, 0.0]])


REFERENCE_OUTPUT = np.array([[0.0, 0.0, 1.0]])  # C_m: the reference velocity


def reference_gains(
    a3: np.ndarray, b3: np.ndarray, a_m: np.ndarray, c_m: np.ndarray
) -> tuple[float, np.ndarray, float]:
    """Eq. (12)-(14): ``K1 = -(C_m A_m^-1 B3)^-1`` and ``K2 = pinv(B3) (A_m - A3)``.

    Returns (K1, K2 as a length-3 vector, residual of eq. (12)). Table 2 swaps the labels:
    the scalar is K1 and the 1x3 vector is K2 (docs/paper-corrections.md).
    """
    k1 = -1.0 / (c_m @ np.linalg.solve(a_m, b3)).item()
    target = a_m - a3
    k2 = np.linalg.pinv(b3) @ target
    residual = float(np.linalg.norm(b3 @ k2 - target))
    return k1, k2[0], residual


def build_reference_model(model: LinearModel, k_m, dt_s: float) -> ReferenceModel:
    a_m = reference_model_matrix(k_m)
    k1, k2, residual = reference_gains(model.a3, model.b3, a_m, REFERENCE_OUTPUT)
    b_m = model.b3 * k1
    phi_m, gamma_m = zoh(a_m, b_m, dt_s)
    return ReferenceModel(a_m, b_m, REFERENCE_OUTPUT.copy(), k1, k2, residual, phi_m, gamma_m)


def sliding_system(a_m: np.ndarray, c_m: np.ndarray, b3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (17): ``A_s = [[A_m, 0], [C_m, 0]]``, ``B_s = [B3; 0]``."""
    a_s = np.zeros((4, 4))
    a_s[:3, :3] = a_m
    a_s[3, :3] = c_m[0]
    b_s = np.zeros((4, 1))
    b_s[:3] = b3
    return a_s, b_s


def sliding_poles(a_s: np.ndarray, b_s: np.ndarray, s: np.ndarray, invariant: np.ndarray | None = None) -> np.ndarray:
    """Poles of the motion on ``sigma = 0`` under the equivalent control.

    ``e_s' = (I - B_s (S B_s)^-1 S) A_s e_s``; one eigenvalue is the sigma direction itself
    (exactly 0, since sigma' = 0 under u_eq), the other three are the sliding dynamics.

    ``invariant`` (a row ``w`` with ``w A_s = 0``, ``w B_s = 0``): the error system of the
    feed-forward law is the plant's, which keeps eq. (5)'s invariant ``z = g theta - a - d v``
    (docs/design.md); no feedback moves it, so the poles are taken on ``{e_s : w e_s = 0}``
    (an invariant subspace of the sliding motion) and there are two.
    """
    sb = float(s @ b_s[:, 0])
    a_eq = a_s - b_s @ (s[None, :] @ a_s) / sb
    if invariant is not None:
        basis = scipy.linalg.null_space(invariant[None, :])
        a_eq = np.linalg.pinv(basis) @ a_eq @ basis
    poles = np.linalg.eigvals(a_eq)
    # drop the structural zero (the sigma direction)
    order = np.argsort(np.abs(poles))
    return np.sort_complex(poles[order[1:]])


def build_surface(reference: ReferenceModel, model: LinearModel, s, c: float, delta: float,
                  feedforward: bool = False) -> SlidingSurface:
    """The paper's error system uses the reference model's ``A_m``; the feed-forward law's is the
    plant's own ``A3`` (its reference is a trajectory of the plant: see :func:`feedforward_law`)."""
    s_vec = np.asarray(s, dtype=float)
    a_err = model.a3 if feedforward else reference.a_m
    a_s, b_s = sliding_system(a_err, reference.c_m, model.b3)
    sb = float(s_vec @ b_s[:, 0])
    if abs(sb) < 1e-9:
        raise ValueError("S B_s is zero: the sliding surface does not see the input")
    invariant = None
    if feedforward:
        z, _ = input_invariant(model)
        invariant = np.append(z[:3], 0.0)
    return SlidingSurface(s_vec, a_s, b_s, sb, s_vec @ a_s, c, delta, sliding_poles(a_s, b_s, s_vec, invariant))


@dataclass(frozen=True)
class TrackingLaw:
    """What the sliding law tracks and adds, as linear maps (the 50 Hz code only multiplies them out).

    Target state ``X_t = target_x X_m`` (the paper: ``X_m`` itself), error ``e = X3 - X_t``, and

        u_eq = -(S_{1:3} A_err e + s3 e_v) / (S B_s) + state_gain X3 + ff_x X_m + ff_r r

    The paper: ``state_gain = K2``, ``ff_x = 0``, ``ff_r = K1``. The feed-forward law
    (:func:`feedforward_law`): ``state_gain = 0`` and ``ff_x X_m + ff_r r = u_ff``.
    ``hedge``: the reference's input is ``r - (u - u_sent) / K1`` (pseudo-control hedging).
    """

    feedforward: bool
    target_x: np.ndarray  # 3x3
    state_gain: np.ndarray  # (3,)
    ff_x: np.ndarray  # (3,)
    ff_r: float
    hedge: bool = False


def paper_law(reference: ReferenceModel, hedge: bool = False) -> TrackingLaw:
    """Eq. (20) as printed (corrected): ``u_eq = -(S B_s)^-1 S A_s e_s + K2 X3 + K1 r``."""
    return TrackingLaw(False, np.eye(3), reference.k2.copy(), np.zeros(3), reference.k1, hedge)


def feedforward_law(reference: ReferenceModel, p: ModelParams, hedge: bool = False) -> TrackingLaw:
    """Track the reference's physically consistent state and feed forward the input that flies it.

    The reference model gives ``v_m``, ``a_m = v_m'`` and ``a_m' = A_m[1] X_m + B_m[1] r``. On eq.
    (5)'s manifold the attitude that produces ``a_m`` at ``v_m`` is ``theta_t = (a_m + d v_m) / g``
    (``d = 2 C_v / m``), and the attitude loop ``theta' = (K u - theta) / T`` flies it with

        u_ff = (T theta_t' + theta_t) / K,   theta_t' = (a_m' + d a_m) / g.

    ``X_t = [theta_t, a_m, v_m]`` is then an exact trajectory of the plant ``(A3, B3)`` under
    ``u_ff``, so the error ``e = X3 - X_t`` obeys ``e' = A3 e + B3 (u - u_ff)``: no mismatch term
    (eq. 12 need not be solved) and nothing to wait for: the vehicle follows the shaped target
    from the first tick. ``ff_r`` comes out as K1, as in the paper.
    """
    g, k, t = p.gravity_mps2, p.k_att, p.t_att_s
    d = 2.0 * p.c_v / p.mass_kg
    target_x = np.array([[0.0, 1.0 / g, d / g], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    row = reference.a_m[1] + np.array([0.0, d, 0.0])  # a_m' + d a_m, without the r part
    ff_x = t / (g * k) * row + np.array([0.0, 1.0, d]) / (g * k)
    ff_r = t / (g * k) * float(reference.b_m[1, 0])
    return TrackingLaw(True, target_x, np.zeros(3), ff_x, ff_r, hedge)


def law_output(law: TrackingLaw, surface: SlidingSurface, x3, x_m, r_mps: float, e_i: float) -> tuple[float, float, float]:
    """``(u, u_eq, sigma)`` of the law (eq. 18-23 in the general form above), before the limit."""
    x3, x_m = np.asarray(x3, float), np.asarray(x_m, float)
    e = x3 - law.target_x @ x_m
    sigma = float(surface.s[:3] @ e) + float(surface.s[3]) * e_i
    u_eq = (-float(surface.s_as[:3] @ e) / surface.sb + float(law.state_gain @ x3) + float(law.ff_x @ x_m)
            + law.ff_r * r_mps)
    u = u_eq - surface.c / surface.sb * sigma / (abs(sigma) + surface.delta)
    return u, u_eq, sigma


@dataclass(frozen=True)
class ReferenceTuning:
    """``[reference_model] tune``: the time scale picked for the shape ``k_m`` and what it needs."""

    scale: float
    k_m: tuple[float, float, float, float]
    step_mps: float
    mass_kg: float
    limit_rad: float  # (1 - margin) u_max: what the shaped step may ask
    peak_u_rad: float  # what it asks (the feed-forward attitude target over the step)
    t90_s: float  # the reference's own time to 90 % of the step
    steady_u_rad: float  # what holding the step's speed needs (drag)


def scaled_k_m(k_m, scale: float) -> tuple[float, float, float, float]:
    """The shape ``k_m`` run ``scale`` times faster: ``v_m(t) -> v_m(scale t)``. Poles and the
    zero of ``v_m / r`` scale with it: ``[l k0, l k1, l k2, l^2 k3]``."""
    k0, k1, k2, k3 = k_m
    return (scale * k0, scale * k1, scale * k2, scale * scale * k3)


def _step_response(phi: np.ndarray, gamma: np.ndarray, n: int, block: int = 256) -> np.ndarray:
    """States ``x[0..n-1]`` of ``x[k+1] = phi x[k] + gamma`` from ``x[0] = 0``, a block of periods at a
    time: ``x[k0 + j] = phi^j x[k0] + (sum_{i<j} phi^i) gamma`` (numpy, not a Python loop per period)."""
    m = len(gamma)
    powers = np.empty((block, m, m))
    sums = np.zeros((block, m))
    powers[0] = np.eye(m)
    for j in range(1, block):
        powers[j] = phi @ powers[j - 1]
        sums[j] = sums[j - 1] + powers[j - 1] @ gamma
    out = np.empty((n, m))
    x0 = np.zeros(m)
    for k0 in range(0, n, block):
        chunk = np.einsum("jab,b->ja", powers, x0) + sums
        take = min(block, n - k0)
        out[k0:k0 + take] = chunk[:take]
        x0 = phi @ chunk[-1] + gamma
    return out


def reference_demand(p: ModelParams, k_m, dt_s: float, step_mps: float) -> tuple[float, float]:
    """(peak |u_ff| over the reference's response to a ``step_mps`` step, its t90): what a vehicle
    with the model ``p`` (K, T, drag at its mass) needs of attitude target to fly that reference."""
    model = velocity_model(p)
    ref = build_reference_model(model, k_m, dt_s)
    law = feedforward_law(ref, p)
    slowest = float(np.min(np.abs(np.linalg.eigvals(ref.a_m).real)))
    n = int(min(100_000, np.ceil(12.0 / max(slowest, 1e-9) / dt_s))) + 2
    xs = _step_response(ref.phi_m, ref.gamma_m[:, 0] * step_mps, n)
    if not np.all(np.isfinite(xs)):
        return np.inf, np.inf
    u = xs @ law.ff_x + law.ff_r * step_mps
    reached = np.flatnonzero(xs[:, 2] >= 0.9 * step_mps)
    return float(np.max(np.abs(u))), (float(reached[0] * dt_s) if reached.size else np.inf)


def tune_reference(gains: Gains) -> ReferenceTuning:
    """The fastest time scale of the shape ``k_m`` whose largest step fits the attitude limit.

    The demand is the feed-forward attitude target along the reference (:func:`feedforward_law`):
    what the attitude loop (K_att, T_att) needs to fly the shaped step against the drag at
    ``tune_mass_kg`` (default: the lightest mass of the envelope, the most drag per kg). Doubling
    (or halving) the scale from 1 brackets the first one over ``(1 - tune_margin) u_max``;
    bisection then pins the boundary (to 1e-12 relative, so the result does not depend on rounding).
    """
    rm, env = gains.reference_model, gains.envelope
    step = rm.tune_step_mps or env.max_speed_mps
    mass = rm.tune_mass_kg or min(env.mass_range_kg)
    p = gains.model if mass == gains.model.mass_kg else dataclasses.replace(gains.model, mass_kg=mass)
    limit = (1.0 - rm.tune_margin) * gains.ismc.u_max_rad
    steady = steady_attitude_target_rad(p, step, mass)
    if not steady < limit:
        raise DesignError(f"{gains.name}: [reference_model] tune: holding {step:g} m/s at {mass:g} kg needs "
                          f"{steady:.3f} rad of attitude target, not below the {limit:.3f} rad the margin leaves")

    def demand(scale):
        return reference_demand(p, scaled_k_m(rm.k_m, scale), gains.dt_s, step)[0]

    # bracket the boundary by doubling from the shape as written, then bisect it
    lo, hi = 1.0, 1.0
    if demand(1.0) <= limit:
        while demand(hi * 2.0) <= limit:
            hi *= 2.0
            if hi > 1e4:
                raise DesignError(f"{gains.name}: [reference_model] tune: the attitude limit never binds "
                                  f"(k_m scaled 10^4 times still fits)")
        lo, hi = hi, hi * 2.0
    else:
        while demand(lo) > limit:
            lo /= 2.0
            if lo < 1e-3:
                raise DesignError(f"{gains.name}: [reference_model] tune: even a 1000x slower reference needs "
                                  f"more than {limit:.3f} rad for a {step:g} m/s step")
        hi = lo * 2.0
    while hi / lo > 1.0 + 1e-12:  # to rounding: a 1e-12 nudge of the inputs moves the scale as little
        mid = np.sqrt(lo * hi)
        if not lo < mid < hi:
            break
        if demand(mid) <= limit:
            lo = mid
        else:
            hi = mid
    k_m = scaled_k_m(rm.k_m, lo)
    peak, t90 = reference_demand(p, k_m, gains.dt_s, step)
    return ReferenceTuning(float(lo), tuple(float(k) for k in k_m), step, mass, limit, peak, t90, steady)


@dataclass(frozen=True)
class KalmanDesign:
    """Eq. (7)-(9): the steady-state innovation gain ``M`` (4x2) and prior covariance ``P`` (4x4).

    ``radius`` is the spectral radius of the error dynamics ``(I - M H) Phi`` on the states the
    filter estimates; ``holds_invariant`` says the filter was designed on the three states the
    noise excites and keeps ``z = g theta - a - d v`` where it starts (0), see :func:`kalman_gain`.
    """

    m: np.ndarray
    p: np.ndarray
    radius: float
    holds_invariant: bool


def solve_dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``X = A^T X A - A^T X B (R + B^T X B)^-1 B^T X A + Q``: scipy's pencil method, else doubling.

    Only called on well-posed (stabilisable, detectable) problems, where both agree; doubling
    covers the rare model whose closed-loop eigenvalues sit close enough to the unit circle
    for scipy's symmetry check to refuse.
    """
    try:
        return scipy.linalg.solve_discrete_are(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError):
        return dare_doubling(a, b, q, r)


def kalman_gain(dm: DiscreteModel, q: float, r: tuple[float, ...], disturbance_q: float = 0.0,
                basis: np.ndarray | None = None) -> KalmanDesign:
    """Eq. (7)-(9): steady-state innovation gain ``M = P H^T (H P H^T + R)^-1``.

    ``P`` solves the DARE for ``X[k+1] = Phi X + Gamma u + Gamma w + e_a d`` with
    ``E[w^2] = q``, ``E[d^2] = disturbance_q`` (an acceleration disturbance; not in the paper)
    and measurement noise ``R = diag(r)`` on [theta, v_d] (section 4.2: R = [0.1, 10]).

    With ``basis`` (n x k), the filter is designed on the coordinates ``xi`` of ``X = basis xi``
    only: ``Phi_r = basis^+ Phi basis`` and so on, then ``M = basis M_r``, ``P = basis P_r basis^T``.
    That is how the paper's input-only noise is handled (docs/design.md, "The Kalman filter's
    invariant mode"): the noise never excites ``z = g theta - a - d v`` (an integrator, on the unit
    circle), so the full DARE has no stabilising solution and whether a solver converges on it
    depends on rounding. On the three states the noise does excite the problem is well posed.
    """
    rr = np.diag(r)
    qq = dm.gamma @ dm.gamma.T * q
    if disturbance_q:
        qq[1, 1] += disturbance_q
    phi, h = dm.phi, dm.h
    if basis is not None:
        left = np.linalg.pinv(basis)
        phi, h, qq = left @ phi @ basis, h @ basis, left @ qq @ left.T
        qq = 0.5 * (qq + qq.T)
    p = solve_dare(phi.T, h.T, qq, rr)
    m = p @ h.T @ np.linalg.inv(h @ p @ h.T + rr)
    radius = float(np.max(np.abs(np.linalg.eigvals((np.eye(len(phi)) - m @ h) @ phi))))
    if basis is not None:
        m, p = basis @ m, basis @ p @ basis.T
    return KalmanDesign(m, p, radius, basis is not None)


def dare_doubling(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray,
                  tol: float = 1e-13, max_iter: int = 200) -> np.ndarray:
    """``X = A^T X A - A^T X B (R + B^T X B)^-1 B^T X A + Q`` by structure-preserving doubling.

    Iterates ``W = I + G_k H_k``, ``A_{k+1} = A_k W^-1 A_k``, ``G_{k+1} = G_k + A_k W^-1 G_k A_k^T``,
    ``H_{k+1} = H_k + A_k^T H_k W^-1 A_k`` from ``A_0 = A, G_0 = B R^-1 B^T, H_0 = Q``;
    ``H_k`` converges to X (quadratically for stable closed loops).
    """
    n = a.shape[0]
    ak, gk, hk = a.copy(), b @ np.linalg.solve(r, b.T), q.copy()
    eye = np.eye(n)
    for _ in range(max_iter):
        w = eye + gk @ hk
        w_inv_a = np.linalg.solve(w, ak)
        w_inv_g = np.linalg.solve(w, gk)
        h_next = hk + ak.T @ hk @ w_inv_a
        gk = gk + ak @ w_inv_g @ ak.T
        ak = ak @ w_inv_a
        done = np.linalg.norm(h_next - hk) <= tol * max(1.0, np.linalg.norm(h_next))
        hk = h_next
        if done:
            return 0.5 * (hk + hk.T)
    raise np.linalg.LinAlgError("Riccati doubling did not converge")


def lqr_ismc_gain(p: ModelParams, q_l, r_l: float) -> tuple[np.ndarray, np.ndarray]:
    """Method B's LQR gain, designed on a well-posed reduced model.

    On [theta, a, v] the pair (A3, B3) is numerically uncontrollable: ``g theta - a`` only
    moves through the tiny drag term 2 C_v/m, so the continuous ARE has no solution and the
    discrete one leaves a pole at 1 (docs/design.md, "Method B's LQR"). Physically the acceleration is not an
    independent state: ``a = g theta - (2 C_v/m) v``. We therefore design on ``z = [theta, v]``,
    ``theta' = (K u - theta)/T``, ``v' = g theta - d v``, with the paper's cost on [theta, a, v]
    mapped through ``x = T z``, ``T = [[1, 0], [g, -d], [0, 1]]`` (``Q_z = T^T Q_l T``).
    The gain acts on [theta, a, v] as ``F = [f_theta, 0, f_v]``. Its action on the physical
    manifold a = g theta equals the paper's printed F (f_theta + g f_a and f_v agree to 1 %).
    """
    g, k, t = p.gravity_mps2, p.k_att, p.t_att_s
    d = 2.0 * p.c_v / p.mass_kg
    a2 = np.array([[-1.0 / t, 0.0], [g, -d]])
    b2 = np.array([[k / t], [0.0]])
    tmap = np.array([[1.0, 0.0], [g, -d], [0.0, 1.0]])
    qz = tmap.T @ np.diag(q_l) @ tmap
    rr = np.array([[r_l]])
    pz = scipy.linalg.solve_continuous_are(a2, b2, qz, rr)
    f_reduced = np.linalg.solve(rr, b2.T @ pz)[0]
    f = np.array([f_reduced[0], 0.0, f_reduced[1]])
    return f, f_reduced


def steady_attitude_target_rad(p: ModelParams, speed_mps: float, mass_kg: float) -> float:
    """Attitude target that holds ``speed_mps`` against drag, at ``mass_kg``.

    Eq. (5) is a linearisation of ``m v' = m g theta - 2 C_v v`` (a = v'), so at constant
    speed ``theta = 2 C_v v / (m g)`` and the attitude loop needs ``theta_r = theta / K_att``.
    The drag coefficient 2 C_v (N per m/s) is the airframe's; the mass is the payload's.
    """
    theta = 2.0 * p.c_v * speed_mps / (mass_kg * p.gravity_mps2)
    return theta / p.k_att


def equivalent_control_at_rest(reference: ReferenceModel, surface: SlidingSurface, x3: np.ndarray, r_mps: float,
                               law: TrackingLaw | None = None) -> float:
    """u_eq of eq. (20) (corrected) with the reference model settled at ``r`` and e_v = 0."""
    law = law or paper_law(reference)
    return law_output(law, surface, x3, reference.steady_state(r_mps), r_mps, 0.0)[1]


def authority_check(gains: Gains, reference: ReferenceModel, surface: SlidingSurface,
                    law: TrackingLaw | None = None) -> AuthorityCheck:
    """Is ``c / |S B_s|`` large enough to hold the top speed over the payload range?

    At a steady speed v = v_m = r the plant needs theta_r = theta_ss / K (drag), the sliding
    law supplies u_eq + u_sw with |u_sw| < c/|S B_s|. If the miss ``theta_r - u_eq`` exceeds
    that authority, a steady velocity error remains (docs/paper-corrections.md, section 7).
    """
    p = gains.model
    v = gains.envelope.max_speed_mps
    lo, hi = gains.envelope.mass_range_kg
    masses = tuple(sorted({lo, p.mass_kg, hi}))
    demands, misses = [], []
    for mass in masses:
        u_req = steady_attitude_target_rad(p, v, mass)
        theta_ss = u_req * p.k_att
        x3 = np.array([theta_ss, 0.0, v])
        demands.append(u_req)
        misses.append(u_req - equivalent_control_at_rest(reference, surface, x3, v, law))
    worst = max(abs(m) for m in misses)
    # 25 % margin keeps the smooth switch off its flat top, where the gain from sigma vanishes
    suggested_c = 1.25 * worst * abs(surface.sb)
    return AuthorityCheck(surface.authority_rad, v, masses, tuple(demands), tuple(misses), suggested_c)


class DesignError(ValueError):
    """The gains describe no usable controller (one line: what is unstable or unsolvable)."""


def design(gains: Gains) -> Design:
    """Run the paper's design steps 2-4 (and Method B's) for ``gains``.

    Refuses (:class:`DesignError`) a surface whose sliding dynamics are unstable, a Kalman
    filter whose error dynamics are unstable or unsolvable, and an LQR with no solution.
    Beyond the paper (each off unless the gains file asks): the reference tuned from the limits
    (``[reference_model] tune``), the feed-forward law and hedging, the attitude dead time
    (``[model] t_delay_s``: the filter predicts with the delayed input, the law acts on the
    state predicted over the delay).
    """
    try:
        return _design(gains)
    except (np.linalg.LinAlgError, ValueError, ZeroDivisionError, OverflowError, FloatingPointError) as exc:
        if isinstance(exc, DesignError):
            raise
        text = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        raise DesignError(f"{gains.name}: no design ({text})") from None


def _design(gains: Gains) -> Design:
    model = velocity_model(gains.model)
    dm = discretise(model, gains.dt_s)
    rm = gains.reference_model
    tuning = tune_reference(gains) if rm.tune else None
    k_m = tuning.k_m if tuning else rm.k_m
    reference = build_reference_model(model, k_m, gains.dt_s)
    if not (np.isfinite(reference.k1) and np.all(np.isfinite(reference.phi_m))):
        raise DesignError(f"{gains.name}: [reference_model] k_m gives no usable reference model (K1 {reference.k1:g})")
    try:
        surface = build_surface(reference, model, gains.ismc.s, gains.ismc.c, gains.ismc.delta, rm.feedforward)
    except ValueError as exc:
        raise DesignError(f"{gains.name}: {exc}") from None
    if not np.max(surface.poles.real) < 0.0:
        poles = ", ".join(f"{z.real:.3g}{z.imag:+.3g}j" for z in surface.poles)
        raise DesignError(f"{gains.name}: [ismc] s gives unstable sliding dynamics (poles {poles})")
    law = feedforward_law(reference, gains.model, rm.hedge) if rm.feedforward else paper_law(reference, rm.hedge)
    # the paper's input-only noise cannot excite z = g theta - a - d v: design on the rest
    basis = None if gains.kalman.disturbance_q > 0 else input_invariant(model)[1]
    try:
        kalman = kalman_gain(dm, gains.kalman.q, gains.kalman.r, gains.kalman.disturbance_q, basis)
    except np.linalg.LinAlgError as exc:
        raise DesignError(f"{gains.name}: no steady-state Kalman gain ({exc})") from None
    if not kalman.radius < 1.0:
        raise DesignError(f"{gains.name}: the steady-state Kalman filter does not converge "
                          f"(error dynamics |lambda| = {kalman.radius:.6f})")
    # known past commands are a buffer, not states: the delay-free gain is the augmented filter's
    delay = delayed_input(model, gains.dt_s, gains.model.t_delay_s)
    try:
        f, f_reduced = lqr_ismc_gain(gains.model, gains.lqr_ismc.q_l, gains.lqr_ismc.r_l)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"{gains.name}: no LQR gain for Method B ({exc})") from None
    g = np.linalg.pinv(model.b3)[0]
    lqr = LqrIsmcDesign(f, f_reduced, g, gains.lqr_ismc.rho)
    check = authority_check(gains, reference, surface, law)

    warnings = []
    if not check.ok:
        worst = max(check.miss_rad, key=abs)
        warnings.append(
            f"switching authority c/|S B_s| = {check.authority_rad:.3f} rad is below the "
            f"{abs(worst):.3f} rad that u_eq misses at {check.max_speed_mps:g} m/s over "
            f"{min(check.masses_kg):g}-{max(check.masses_kg):g} kg: a steady velocity error "
            f"will remain; raise c to about {check.suggested_c:.2f}"
        )
    peak = max(abs(d) for d in check.demand_rad)
    if peak > gains.ismc.u_max_rad:
        warnings.append(
            f"holding {check.max_speed_mps:g} m/s needs {peak:.3f} rad of attitude target, "
            f"beyond the {gains.ismc.u_max_rad:g} rad limit"
        )
    return Design(gains, model, dm, reference, surface, kalman, lqr, check, tuple(warnings), law, delay, tuning)


def _poles(p: np.ndarray) -> list[list[float]]:
    return [[float(z.real), float(z.imag)] for z in np.sort_complex(np.asarray(p, dtype=complex))]


def design_summary(d: Design) -> dict:
    """The derived matrices and gains as plain JSON-able values (``flightctl design --json``)."""
    ref, srf, chk = d.reference, d.surface, d.authority
    return {
        "gains": d.gains.name,
        "loop_rate_hz": d.gains.loop_rate_hz,
        "K1": ref.k1,
        "K2": ref.k2.tolist(),
        "G": d.lqr.g.tolist(),
        "M": d.kalman_m.tolist(),
        "model": {"A": d.model.a.tolist(), "B": d.model.b.tolist(), "C": d.model.c.tolist(),
                  "Phi": d.discrete.phi.tolist(), "Gamma": d.discrete.gamma.tolist()},
        "reference_model": {"A_m": ref.a_m.tolist(), "B_m": ref.b_m.tolist(), "C_m": ref.c_m.tolist(),
                            "poles": _poles(np.linalg.eigvals(ref.a_m)), "eq12_residual": ref.residual},
        "kalman": {"M": d.kalman_m.tolist(), "P": d.kalman_p.tolist(),
                   "q": d.gains.kalman.q, "r": list(d.gains.kalman.r), "disturbance_q": d.gains.kalman.disturbance_q,
                   "error_dynamics_radius": d.kalman.radius,
                   "designed_on": ("theta, v, v_d (a = g theta - d v held: input noise cannot excite the rest)"
                                   if d.kalman.holds_invariant else "theta, a, v, v_d")},
        "ismc": {"S": srf.s.tolist(), "S_B_s": srf.sb, "c": srf.c, "delta": srf.delta,
                 "sliding_poles": _poles(srf.poles), "switching_authority_rad": srf.authority_rad},
        "lqr_ismc": {"F": d.lqr.f.tolist(), "F_reduced_theta_v": d.lqr.f_reduced.tolist(),
                     "F_paper": list(PAPER_LQR_F),
                     "F_paper_on_theta_v": [PAPER_LQR_F[0] + d.gains.model.gravity_mps2 * PAPER_LQR_F[1],
                                            PAPER_LQR_F[2]],
                     "G": d.lqr.g.tolist(), "rho": d.lqr.rho},
        "authority_check": {"authority_rad": chk.authority_rad, "max_speed_mps": chk.max_speed_mps,
                            "masses_kg": list(chk.masses_kg), "demand_rad": list(chk.demand_rad),
                            "u_eq_miss_rad": list(chk.miss_rad), "ok": chk.ok,
                            "suggested_c": chk.suggested_c},
        "law": {"feedforward": d.law.feedforward, "hedge": d.law.hedge, "target_x": d.law.target_x.tolist(),
                "state_gain": d.law.state_gain.tolist(), "ff_x": d.law.ff_x.tolist(), "ff_r": d.law.ff_r},
        "delay": {"t_delay_s": d.delay.delay_s, "periods": d.delay.ticks, "fraction": d.delay.fraction,
                  "Gamma_0": d.delay.gamma0.tolist(), "Gamma_1": d.delay.gamma1.tolist()},
        "reference_tuning": None if d.tuning is None else {
            "scale": d.tuning.scale, "k_m": list(d.tuning.k_m), "step_mps": d.tuning.step_mps,
            "mass_kg": d.tuning.mass_kg, "limit_rad": d.tuning.limit_rad, "peak_u_rad": d.tuning.peak_u_rad,
            "t90_s": d.tuning.t90_s, "steady_u_rad": d.tuning.steady_u_rad},
        "warnings": list(d.warnings),
    }
