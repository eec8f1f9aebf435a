"""Eq. (7)-(9): the steady-state Kalman gain, from the discrete algebraic Riccati equation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flightctl.model import DiscreteModel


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
