"""Eq. (10)-(14): the reference model ``A_m``, ``K1``, ``B_m = B3 K1`` and ``K2`` (least squares)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightctl.model import LinearModel, zoh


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
