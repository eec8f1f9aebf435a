"""Pure fitting of the velocity model of eq. (5)-(6) (numpy in, numpy out).

Per heading-frame axis the model is (docs/paper-corrections.md, corrected signs)::

    theta'  = (K_att theta_r(t - tau) - theta) / T_att        attitude closed loop (rad)
    v'      = g (theta - b) - D v                              D = 2 C_v / m (1/s)
    v_d'    = (v - v_d) / t_d                                  measurement latency (s)

Eq. (5) writes the acceleration as a state, ``a' = -g/T theta - D a + g K/T theta_r``, which
is ``a' = g theta' - D a``; with ``v' = a`` this is exactly ``v' = g theta - D v`` above (for
``a(0) = g theta(0) - D v(0)``). ``tau`` (pure attitude delay) is not in eq. (5); it is fitted
as a diagnostic only. ``b`` is a per-window attitude offset (trim, wind, sensor alignment),
a nuisance parameter that is not written to the gains file.

Both stages are output-error fits (``scipy.optimize.least_squares`` on the simulated output,
each model discretised exactly: zero-order hold for the attitude setpoint, which the controller
holds between ticks, first-order hold for the measured attitude driving the velocity):

1. attitude: ``theta_sp -> theta`` gives ``K_att, T_att`` (and ``tau`` in the delay variant);
2. velocity: the *measured* attitude drives ``v, v_d``; the simulated ``v_d`` is compared with
   the measured velocity and gives ``D`` (hence ``C_v = D m / 2``) and ``t_d``.

Confidence intervals are 95 % half-widths from the Jacobian at the optimum, inflated for the
lag-1 autocorrelation of the residuals (output-error residuals are far from white, and the
plain Jacobian interval would be several times too optimistic).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal

from flightctl.model import eq5_matrices

# search ranges: wider than any multirotor, inside the ranges load_gains accepts
K_ATT_BOUNDS = (0.1, 5.0)
T_ATT_BOUNDS_S = (0.005, 3.0)
DELAY_BOUNDS_S = (0.0, 0.5)
DRAG_BOUNDS_PER_S = (0.0, 5.0)
T_D_BOUNDS_S = (0.002, 1.5)
BIAS_BOUNDS_RAD = (-0.3, 0.3)
DV0_BOUND_MPS = 0.5  # free correction of a window's initial true velocity
Z95 = 1.959964


# ---------------------------------------------------------------------------------------------
# models


def first_order_zoh(k: float, t_s: float, dt_s: float) -> tuple[float, float]:
    """Exact ZOH discretisation of ``y' = (k u - y) / T``: ``y[n+1] = a y[n] + b u[n]``,
    ``a = exp(-dt/T)``, ``b = k (1 - a)``."""
    a = float(np.exp(-dt_s / t_s))
    return a, k * (1.0 - a)


def delay_signal(u: np.ndarray, delay_s: float, dt_s: float) -> np.ndarray:
    """``u(t - delay)`` on the same grid, linear interpolation for a fractional delay;
    before the first sample the first value is held."""
    u = np.asarray(u, dtype=float)
    if delay_s <= 0.0:
        return u
    idx = np.arange(u.size, dtype=float)
    return np.interp(idx - delay_s / dt_s, idx, u)


def simulate_first_order(u: np.ndarray, y0: float, a: float, b: float) -> np.ndarray:
    """``y[0] = y0``, ``y[n+1] = a y[n] + b u[n]`` (scipy lfilter, no Python loop)."""
    u = np.asarray(u, dtype=float)
    y = np.empty(u.size)
    y[0] = y0
    if u.size > 1:
        # direct form II transposed: first output = b u[0] + zi = a y0 + b u[0]
        y[1:], _ = scipy.signal.lfilter([b], [1.0, -a], u[:-1], zi=[a * y0])
    return y


def simulate_attitude_rad(
    theta_sp_rad: np.ndarray, theta0_rad: float, dt_s: float, k_att: float, t_att_s: float, delay_s: float = 0.0
) -> np.ndarray:
    """Attitude closed loop ``theta = K e^(-tau s) / (T s + 1) theta_sp`` from ``theta0`` (rad)."""
    a, b = first_order_zoh(k_att, t_att_s, dt_s)
    return simulate_first_order(delay_signal(theta_sp_rad, delay_s, dt_s), theta0_rad, a, b)


def velocity_foh(drag_per_s: float, t_d_s: float, dt_s: float, gravity_mps2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact first-order-hold discretisation of ``[v, v_d]' = A [v, v_d] + B theta``.

    ``A = [[-D, 0], [1/t_d, -1/t_d]]``, ``B = [g, 0]``. The measured attitude is a continuous
    physical signal, so it is interpolated linearly between samples (FOH) rather than held
    (ZOH, which would bias ``t_d`` by about half a sample)::

        x[n+1] = Phi x[n] + G0 u[n] + G1 (u[n+1] - u[n])

    with ``Phi = e^(A dt)``, ``G0 = int_0^dt e^(A s) ds B`` and ``G1`` the ramp response; all
    from one matrix exponential of ``[[A, B, 0], [0, 0, 1/dt], [0, 0, 0]] dt``. Returns
    ``(Phi, G0, G1)``; ``Phi`` is lower triangular.
    """
    m = np.zeros((4, 4))
    m[:2, :2] = [[-drag_per_s, 0.0], [1.0 / t_d_s, -1.0 / t_d_s]]
    m[0, 2] = gravity_mps2
    m[2, 3] = 1.0 / dt_s
    e = scipy.linalg.expm(m * dt_s)
    return e[:2, :2], e[:2, 2], e[:2, 3]


def simulate_velocity_mps(
    theta_rad: np.ndarray,
    v0_mps: float,
    v_d0_mps: float,
    dt_s: float,
    drag_per_s: float,
    t_d_s: float,
    gravity_mps2: float,
    bias_rad: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity ``v`` and delayed velocity ``v_d`` (m/s) driven by the attitude ``theta - b``
    (FOH, see :func:`velocity_foh`).

    ``Phi`` is lower triangular, so the 2-state recurrence is two cascaded first-order filters
    (lfilter, no Python loop): ``v[n+1] = p11 v[n] + w1[n]`` and
    ``v_d[n+1] = p22 v_d[n] + p21 v[n] + w2[n]``, ``w[n] = (G0 - G1) u[n] + G1 u[n+1]``.
    """
    foh = velocity_foh(drag_per_s, t_d_s, dt_s, gravity_mps2)
    return _simulate_velocity_foh(np.asarray(theta_rad, dtype=float) - bias_rad, v0_mps, v_d0_mps, *foh)


def _simulate_velocity_foh(
    u: np.ndarray, v0_mps: float, v_d0_mps: float, phi: np.ndarray, g0: np.ndarray, g1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`simulate_velocity_mps` with the discretisation already computed (fits reuse it
    across windows: the matrix exponential costs more than the filtering)."""
    u_next = np.r_[u[1:], u[-1:]]  # the last input only feeds a sample past the end
    w = np.outer(u, g0 - g1) + np.outer(u_next, g1)
    v = simulate_first_order(w[:, 0], v0_mps, phi[0, 0], 1.0)
    v_d = simulate_first_order(phi[1, 0] * v + w[:, 1], v_d0_mps, phi[1, 1], 1.0)
    return v, v_d


def simulate_eq5(
    theta_sp_rad: np.ndarray,
    dt_s: float,
    k_att: float,
    t_att_s: float,
    drag_per_s: float,
    t_d_s: float,
    gravity_mps2: float,
    x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
) -> np.ndarray:
    """States ``[theta, a, v, v_d]`` (N x 4) of eq. (5) for a ZOH input, exact discretisation.

    Independent of the cascaded-filter simulators above (4-state matrix exponential), so tests
    can use it as the ground truth.
    """
    a, b = eq5_matrices(k_att, t_att_s, drag_per_s, t_d_s, gravity_mps2)
    m = np.zeros((5, 5))
    m[:4, :4], m[:4, 4:] = a, b
    e = scipy.linalg.expm(m * dt_s)
    ad, bd = e[:4, :4], e[:4, 4]
    u = np.asarray(theta_sp_rad, dtype=float)
    x = np.empty((u.size, 4))
    x[0] = x0
    for n in range(u.size - 1):
        x[n + 1] = ad @ x[n] + bd * u[n]
    return x


# ---------------------------------------------------------------------------------------------
# fit quality


@dataclass(frozen=True)
class FitQuality:
    """How well the simulated output matches the measurement.

    ``rmse`` in the output's unit, ``nrmse = rmse / std(measured)``, ``r2 = 1 - SS_res / SS_tot``
    (SS_tot about each window's mean, so a constant offset between windows is not "explained").
    """

    rmse: float
    nrmse: float
    r2: float
    n_samples: int


def fit_quality(measured: Sequence[np.ndarray], simulated: Sequence[np.ndarray]) -> FitQuality:
    """:class:`FitQuality` over several windows."""
    res = np.concatenate([s - m for m, s in zip(measured, simulated)])
    ss_res = float(np.sum(res**2))
    ss_tot = float(sum(np.sum((m - np.mean(m)) ** 2) for m in measured))
    n = res.size
    rmse = float(np.sqrt(ss_res / n))
    std = float(np.sqrt(ss_tot / n))
    return FitQuality(
        rmse=rmse,
        nrmse=rmse / std if std > 0 else float("inf"),
        r2=1.0 - ss_res / ss_tot if ss_tot > 0 else float("-inf"),
        n_samples=n,
    )


def ci95_half_widths(residuals: np.ndarray, jacobian: np.ndarray, window_ends: Sequence[int] = ()) -> np.ndarray:
    """95 % confidence half-widths of the parameters from the Jacobian at the optimum.

    ``cov = s^2 (J^T J)^-1 (1 + rho) / (1 - rho)`` with ``s^2 = SS_res / (N - p)`` and ``rho``
    the lag-1 autocorrelation of the residuals (within windows): the AR(1) effective-sample-size
    correction, because output-error residuals are strongly correlated. A parameter the data
    does not determine gets ``inf``.
    """
    res = np.asarray(residuals, dtype=float)
    jac = np.asarray(jacobian, dtype=float)
    n, p = jac.shape
    if n <= p:
        return np.full(p, np.inf)
    s2 = float(res @ res) / (n - p)
    # lag-1 products inside windows only
    same = np.ones(n - 1, dtype=bool)
    for end in window_ends:
        if 0 < end < n:
            same[end - 1] = False
    den = float(res @ res)
    rho = float(np.sum((res[:-1] * res[1:])[same]) / den) if den > 0 else 0.0
    rho = min(max(rho, 0.0), 0.99)
    jtj = jac.T @ jac
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.sqrt(np.diag(jtj))
        scale[scale == 0] = 1.0
        jtj_n = jtj / np.outer(scale, scale)
        if np.linalg.cond(jtj_n) > 1e12:
            cov_n = np.linalg.pinv(jtj_n, rcond=1e-12)
            var = np.diag(cov_n) / scale**2
            var[np.diag(jtj) == 0] = np.inf
        else:
            var = np.diag(np.linalg.inv(jtj_n)) / scale**2
    return Z95 * np.sqrt(np.abs(var) * s2 * (1.0 + rho) / (1.0 - rho))


# ---------------------------------------------------------------------------------------------
# attitude fit


@dataclass(frozen=True)
class AttitudeFit:
    """First-order attitude loop ``K e^(-tau s) / (T s + 1)`` of one axis.

    ``*_ci95`` are 95 % half-widths (same units). ``delay_s`` is 0 and its interval 0 when the
    delay was not fitted.
    """

    k_att: float
    t_att_s: float
    delay_s: float
    k_att_ci95: float
    t_att_ci95_s: float
    delay_ci95_s: float
    with_delay: bool
    quality: FitQuality
    n_windows: int
    excitation_rad: float  # std of the attitude setpoint over the fitted windows


def _stack_ends(windows: Sequence[np.ndarray]) -> list[int]:
    return np.cumsum([w.size for w in windows]).tolist()


def fit_attitude(
    theta_sp_windows: Sequence[np.ndarray],
    theta_windows: Sequence[np.ndarray],
    dt_s: float,
    with_delay: bool = False,
) -> AttitudeFit:
    """Fit ``K_att, T_att`` (and the pure delay ``tau``) of ``theta = K e^(-tau s)/(T s + 1) theta_sp``.

    Output error: each window is simulated from its measured first sample and the stacked
    residual ``theta_sim - theta`` (rad) is minimised. Two starting points for ``T`` guard
    against a local minimum.
    """
    sp = [np.asarray(w, dtype=float) for w in theta_sp_windows]
    meas = [np.asarray(w, dtype=float) for w in theta_windows]
    if not sp or any(w.size < 3 for w in sp):
        raise ValueError("attitude fit needs at least one window of 3 samples")

    def simulate(p: np.ndarray) -> list[np.ndarray]:
        delay = p[2] if with_delay else 0.0
        return [simulate_attitude_rad(u, y[0], dt_s, p[0], p[1], delay) for u, y in zip(sp, meas)]

    def residual(p: np.ndarray) -> np.ndarray:
        return np.concatenate([s - y for s, y in zip(simulate(p), meas)])

    lo = [K_ATT_BOUNDS[0], T_ATT_BOUNDS_S[0]] + ([DELAY_BOUNDS_S[0]] if with_delay else [])
    hi = [K_ATT_BOUNDS[1], T_ATT_BOUNDS_S[1]] + ([DELAY_BOUNDS_S[1]] if with_delay else [])
    best = None
    for t0 in (0.15, 0.6):
        x0 = [1.0, t0] + ([0.02] if with_delay else [])
        sol = scipy.optimize.least_squares(
            residual, x0, bounds=(lo, hi), x_scale=[1.0, 0.1] + ([0.05] if with_delay else []), method="trf"
        )
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    ci = ci95_half_widths(best.fun, best.jac, _stack_ends(meas))
    p = best.x
    return AttitudeFit(
        k_att=float(p[0]),
        t_att_s=float(p[1]),
        delay_s=float(p[2]) if with_delay else 0.0,
        k_att_ci95=float(ci[0]),
        t_att_ci95_s=float(ci[1]),
        delay_ci95_s=float(ci[2]) if with_delay else 0.0,
        with_delay=with_delay,
        quality=fit_quality(meas, simulate(p)),
        n_windows=len(sp),
        excitation_rad=float(np.std(np.concatenate(sp))),
    )


def attitude_model_windows(fit: AttitudeFit, theta_sp_windows: Sequence[np.ndarray], theta_windows: Sequence[np.ndarray], dt_s: float) -> list[np.ndarray]:
    """The fitted model's attitude per window (for plots)."""
    return [simulate_attitude_rad(u, y[0], dt_s, fit.k_att, fit.t_att_s, fit.delay_s) for u, y in zip(theta_sp_windows, theta_windows)]


# ---------------------------------------------------------------------------------------------
# velocity fit


@dataclass(frozen=True)
class VelocityFit:
    """Drag and measurement latency of one axis.

    ``drag_per_s = 2 C_v / m`` (1/s); ``c_v = drag m / 2`` (kg/s) for the given mass.
    ``bias_rad`` are the per-window attitude offsets (nuisance, not written to gains).
    """

    drag_per_s: float
    t_d_s: float
    c_v: float
    mass_kg: float
    drag_ci95_per_s: float
    t_d_ci95_s: float
    c_v_ci95: float
    bias_rad: tuple[float, ...]
    v0_mps: tuple[float, ...]  # initial velocity of each window (from the measurement)
    v_d0_mps: tuple[float, ...]  # initial delayed velocity of each window
    quality: FitQuality
    n_windows: int
    excitation_mps: float  # std of the measured velocity over the fitted windows


def _equation_error_start(theta: list[np.ndarray], v: list[np.ndarray], dt_s: float, g: float) -> tuple[float, np.ndarray]:
    """Starting values for ``D`` and the biases from ``v' = g (theta - b) - D v`` by linear
    least squares on the numerically differentiated velocity (ignores the latency)."""
    w = len(theta)
    rows, rhs = [], []
    for i, (th, vv) in enumerate(zip(theta, v)):
        dv = np.gradient(vv, dt_s)
        a = np.zeros((vv.size, 1 + w))
        a[:, 0] = -vv
        a[:, 1 + i] = -g
        rows.append(a)
        rhs.append(dv - g * th)
    sol, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    drag = float(np.clip(sol[0], 0.05, DRAG_BOUNDS_PER_S[1] * 0.9))
    bias = np.clip(sol[1:], BIAS_BOUNDS_RAD[0] * 0.9, BIAS_BOUNDS_RAD[1] * 0.9)
    return drag, bias


def _window_start(v_mps: np.ndarray, dt_s: float, span_s: float = 0.2) -> tuple[float, float]:
    """``(v_d(0), v_d'(0))`` of a window: a least-squares line through its first ``span_s``."""
    n = int(min(max(round(span_s / dt_s), 2), v_mps.size))
    slope, intercept = np.polyfit(np.arange(n) * dt_s, v_mps[:n], 1)
    return float(intercept), float(slope)


def fit_velocity(
    theta_windows: Sequence[np.ndarray],
    v_windows: Sequence[np.ndarray],
    dt_s: float,
    gravity_mps2: float,
    mass_kg: float,
    fit_bias: bool = True,
    fit_initial: bool = True,
    t_d_starts_s: Sequence[float] = (0.05, 0.3),
) -> VelocityFit:
    """Fit ``D = 2 C_v / m`` and ``t_d`` with the measured attitude driving the model.

    Parameters: ``D, t_d`` shared, and per window an attitude offset ``b_i`` (if ``fit_bias``)
    and a correction ``dv0_i`` of the initial true velocity (if ``fit_initial``).
    Each window starts from its measurement: a line through the first 0.2 s gives ``v_d(0)``
    and ``v_d'(0)`` (a line, so one noisy sample does not echo for ``1/D`` seconds), and the lag
    equation ``v_d' = (v - v_d)/t_d`` gives ``v(0) = v_d(0) + t_d v_d'(0) + dv0``. Without
    ``dv0`` the slope's curvature bias cost up to 4 % on ``t_d`` in noiseless tests (at
    ``t_d = 0.5 s``); with it, under 0.3 %. ``dv0`` is bounded (``DV0_BOUND_MPS``) because with a
    model mismatch at a window start the optimiser uses it to jump the model there.
    Residual: ``v_d,sim - v_meas`` (m/s).
    """
    th = [np.asarray(w, dtype=float) for w in theta_windows]
    vm = [np.asarray(w, dtype=float) for w in v_windows]
    if not th or any(w.size < 3 for w in th):
        raise ValueError("velocity fit needs at least one window of 3 samples")
    w = len(th)
    nb = w if fit_bias else 0
    ni = w if fit_initial else 0
    g = gravity_mps2

    starts = [_window_start(y, dt_s) for y in vm]

    def unpack(p: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
        bias = p[2 : 2 + nb] if fit_bias else np.zeros(w)
        dv0 = p[2 + nb : 2 + nb + ni] if fit_initial else np.zeros(w)
        return p[0], p[1], bias, dv0

    def simulate(p: np.ndarray) -> list[np.ndarray]:
        drag, t_d, bias, dv0 = unpack(p)
        foh = velocity_foh(drag, t_d, dt_s, g)
        return [
            _simulate_velocity_foh(t - bias[i], vd0 + t_d * slope + dv0[i], vd0, *foh)[1]
            for i, (t, (vd0, slope)) in enumerate(zip(th, starts))
        ]

    def residual(p: np.ndarray) -> np.ndarray:
        return np.concatenate([s - y for s, y in zip(simulate(p), vm)])

    drag0, bias0 = _equation_error_start(th, vm, dt_s, g) if fit_bias else (0.3, np.zeros(0))
    lo = [DRAG_BOUNDS_PER_S[0], T_D_BOUNDS_S[0]] + [BIAS_BOUNDS_RAD[0]] * nb + [-DV0_BOUND_MPS] * ni
    hi = [DRAG_BOUNDS_PER_S[1], T_D_BOUNDS_S[1]] + [BIAS_BOUNDS_RAD[1]] * nb + [DV0_BOUND_MPS] * ni
    # window parameters touch only their own window's residuals
    sizes = [y.size for y in vm]
    sparsity = np.zeros((sum(sizes), 2 + nb + ni), dtype=bool)
    sparsity[:, :2] = True
    row = 0
    for i, n in enumerate(sizes):
        if fit_bias:
            sparsity[row : row + n, 2 + i] = True
        if fit_initial:
            sparsity[row : row + n, 2 + nb + i] = True
        row += n
    best = None
    for t_d0 in t_d_starts_s:  # a short and a long latency guard against a local minimum
        x0 = np.r_[drag0, t_d0, bias0, np.zeros(ni)]
        sol = scipy.optimize.least_squares(
            residual,
            x0,
            bounds=(lo, hi),
            x_scale=np.r_[0.1, 0.05, [0.01] * nb, [0.05] * ni],
            jac_sparsity=sparsity,
            method="trf",
        )
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    jac = best.jac.toarray() if hasattr(best.jac, "toarray") else np.asarray(best.jac)
    ci = ci95_half_widths(best.fun, jac, _stack_ends(vm))
    drag, t_d, bias, dv0 = unpack(best.x)
    return VelocityFit(
        drag_per_s=float(drag),
        t_d_s=float(t_d),
        c_v=float(drag * mass_kg / 2.0),
        mass_kg=float(mass_kg),
        drag_ci95_per_s=float(ci[0]),
        t_d_ci95_s=float(ci[1]),
        c_v_ci95=float(ci[0] * mass_kg / 2.0),
        bias_rad=tuple(float(b) for b in bias),
        v0_mps=tuple(float(vd0 + t_d * slope + d) for (vd0, slope), d in zip(starts, dv0)),
        v_d0_mps=tuple(float(vd0) for vd0, _ in starts),
        quality=fit_quality(vm, simulate(best.x)),
        n_windows=w,
        excitation_mps=float(np.std(np.concatenate(vm))),
    )


def velocity_model_windows(fit: VelocityFit, theta_windows: Sequence[np.ndarray], v_windows: Sequence[np.ndarray], dt_s: float, gravity_mps2: float) -> list[np.ndarray]:
    """The fitted model's delayed velocity per window (for plots)."""
    return [
        simulate_velocity_mps(t, fit.v0_mps[i], fit.v_d0_mps[i], dt_s, fit.drag_per_s, fit.t_d_s, gravity_mps2, fit.bias_rad[i])[1]
        for i, t in enumerate(theta_windows)
    ]
