"""The paper's horizontal velocity model, eq. (5)-(6), continuous and discretised.

States ``X = [theta, a, v, v_d]``: attitude of the moving axis (rad), dynamic acceleration
(m/s^2), velocity (m/s) and RTK-delayed velocity (m/s). Input ``u = theta_r``, the attitude
target (rad). Outputs ``Y = [theta, v_d]``::

    theta' = (K_att theta_r - theta) / T_att                      eq. (3)
    a'     = -g/T_att theta - 2 C_v/m a + g K_att/T_att theta_r   eq. (4)
    v'     = a
    v_d'   = (v - v_d) / t_d       # measurement lag (docs/paper-corrections.md: the OCR prints +1/t_d)

Every ``8`` in the OCR'd eq. (6) is ``g`` (docs/paper-corrections.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flightctl.gains import ModelParams

STATE_NAMES = ("theta_rad", "a_mps2", "v_mps", "v_d_mps")
OUTPUT_NAMES = ("theta_rad", "v_d_mps")


@dataclass(frozen=True)
class LinearModel:
    """Continuous state space ``X' = A X + B u, Y = C X`` (A 4x4, B 4x1, C 2x4)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray

    @property
    def a3(self) -> np.ndarray:
        """``A_{3x3}``: the [theta, a, v] block the reference model mirrors."""
        return self.a[:3, :3]

    @property
    def b3(self) -> np.ndarray:
        """``B_{3x1}``: the first three rows of B."""
        return self.b[:3, :]


@dataclass(frozen=True)
class DiscreteModel:
    """Zero-order-hold discretisation ``X[k+1] = Phi X[k] + Gamma u[k]``, ``Y = H X``."""

    phi: np.ndarray
    gamma: np.ndarray
    h: np.ndarray
    dt_s: float


def eq5_matrices(k_att: float, t_att_s: float, drag_per_s: float, t_d_s: float,
                 gravity_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """``A`` (4x4) and ``B`` (4x1) of eq. (6) from plain numbers; ``drag_per_s`` = 2 C_v / m."""
    g, k, t, td = gravity_mps2, k_att, t_att_s, t_d_s
    a = np.array(
        [
            [-1.0 / t, 0.0, 0.0, 0.0],
            [-g / t, -drag_per_s, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0 / td, -1.0 / td],
        ]
    )
    b = np.array([[k / t], [g * k / t], [0.0], [0.0]])
    return a, b


OUTPUT_MATRIX = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])  # Y = [theta, v_d]


def velocity_model(p: ModelParams) -> LinearModel:
    """Eq. (6) from the fitted parameters (m, g, K_att, T_att, C_v, t_d)."""
    a, b = eq5_matrices(p.k_att, p.t_att_s, 2.0 * p.c_v / p.mass_kg, p.t_d_s, p.gravity_mps2)
    return LinearModel(a, b, OUTPUT_MATRIX.copy())


def input_invariant(model: LinearModel) -> tuple[np.ndarray, np.ndarray]:
    """The one direction of eq. (5) that neither the input nor input noise can move.

    With ``d = 2 C_v / m``, eq. (5) gives ``a' = g theta' - d a`` and ``v' = a``, so
    ``z = g theta - a - d v`` has ``z' = 0`` whatever ``theta_r`` does (``z A = 0``, ``z B = 0``):
    an uncontrollable integrator. On the vehicle ``z = 0`` (``a`` is the acceleration that
    attitude and drag produce), so the states the input reaches are exactly ``{X : z X = 0}``.

    Returns ``(z, basis)``: the row ``z`` (4,) and a 4x3 basis of ``z X = 0`` whose coordinates
    are ``[theta, v, v_d]`` (``X = basis @ [theta, v, v_d]``, i.e. ``a = g theta - d v``).
    """
    g = model.a[1, 0] / model.a[0, 0]  # A[1,0] / A[0,0] = (-g/T) / (-1/T)
    d = -model.a[1, 1]
    z = np.array([g, -1.0, -d, 0.0])
    basis = np.array([[1.0, 0.0, 0.0], [g, -d, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return z, basis


def zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the matrix exponential.

    ``expm([[A, B], [0, 0]] dt) = [[Phi, Gamma], [0, I]]``.
    """
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a
    block[:n, n:] = b
    e = scipy.linalg.expm(block * dt_s)
    return e[:n, :n], e[:n, n:]


def discretise(model: LinearModel, dt_s: float) -> DiscreteModel:
    """Eq. (7)'s ``Phi, Gamma, H`` at the controller period ``dt_s`` (ZOH on the input)."""
    phi, gamma = zoh(model.a, model.b, dt_s)
    return DiscreteModel(phi, gamma, model.c.copy(), dt_s)


@dataclass(frozen=True)
class DelayedInput:
    """The attitude loop's dead time on the input of eq. (5), discretised exactly (not in the paper).

    With ``tau = (n + f) dt`` (integer ``n``, ``0 <= f < 1``) the input the plant sees over period
    ``k`` is ``u[k-n-1]`` for its first ``f dt`` and ``u[k-n]`` for the rest, so

        X[k+1] = Phi X[k] + Gamma_0 u[k-n] + Gamma_1 u[k-n-1],
        Gamma_0 = Gamma((1 - f) dt),  Gamma_1 = Phi((1 - f) dt) Gamma(f dt)    (Gamma_0 + Gamma_1 = Gamma).

    The past commands are known, so they are a buffer, not states to estimate: the Kalman gain of
    the delay-free model is the gain of the augmented one (its covariance has no input part).

    Predictor: the state at ``t + tau``, when the command computed now starts to act, depends only on
    the estimate now and the commands already sent, ``X(t + tau) = pred_x X[k] + pred_u ub`` with
    ``ub = [u[k-1], ..., u[k-n-1]]`` (``n + 1`` entries, newest first). The control law acts on it,
    so its loop does not contain the dead time (docs/design.md, "Attitude dead time").
    """

    delay_s: float
    ticks: int  # n
    fraction: float  # f
    phi: np.ndarray  # 4x4, the delay-free Phi
    gamma0: np.ndarray  # (4,)
    gamma1: np.ndarray  # (4,)
    pred_x: np.ndarray  # 4x4
    pred_u: np.ndarray  # 4 x (n + 1)

    @property
    def buffer_len(self) -> int:
        return self.ticks + 1


def split_delay(delay_s: float, dt_s: float) -> tuple[int, float]:
    """``delay = (n + f) dt``; ``f`` within 1e-9 of an integer is snapped to it, so that a delay of
    exactly n periods does not depend on how ``delay / dt`` rounds."""
    ratio = delay_s / dt_s
    n = int(np.floor(ratio + 1e-9))
    f = ratio - n
    if f < 1e-9:
        f = 0.0
    return n, f


def delayed_input(model: LinearModel, dt_s: float, delay_s: float) -> DelayedInput:
    """Exact ZOH discretisation of eq. (5) with an input dead time, and the predictor over it."""
    a, b = model.a, model.b
    n, f = split_delay(delay_s, dt_s)
    phi, gamma = zoh(a, b, dt_s)
    gamma = gamma[:, 0]
    if f > 0.0:
        phi_rest, gamma_rest = zoh(a, b, (1.0 - f) * dt_s)
        phi_f, gamma_f = zoh(a, b, f * dt_s)
        gamma0, gamma1 = gamma_rest[:, 0], phi_rest @ gamma_f[:, 0]
    else:
        phi_f, gamma_f = np.eye(len(a)), np.zeros((len(a), 1))
        gamma0, gamma1 = gamma, np.zeros(len(a))
    # X((k + n + f) dt) from X[k] and ub[i] = u[k-1-i]: n whole periods, then the fraction f
    cx = np.eye(len(a))
    cu = np.zeros((len(a), n + 1))
    for m in range(n):  # period k + m sees u[k+m-n] (index n-1-m) and u[k+m-n-1] (index n-m)
        cx, cu = phi @ cx, phi @ cu
        cu[:, n - 1 - m] += gamma0
        cu[:, n - m] += gamma1
    cx, cu = phi_f @ cx, phi_f @ cu
    cu[:, 0] += gamma_f[:, 0]  # the first f dt of period k + n still sees u[k-1]
    return DelayedInput(float(delay_s), n, f, phi, gamma0, gamma1, cx, cu)
