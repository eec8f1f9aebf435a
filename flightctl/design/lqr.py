"""Method B (ref. [28], eq. 26-27): the LQR gain ``F`` on a well-posed reduced model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flightctl.gains import ModelParams

# Table 2's printed F for Method B, kept to show next to ours (it cannot be reproduced from
# the printed weights: see lqr_ismc_gain).
PAPER_LQR_F = (-0.0233, 0.0398, 0.0913)


@dataclass(frozen=True)
class LqrIsmcDesign:
    """Method B: ``u = -F E - rho (G B)^-1 sign(sigma_r)``, E = X3 - [0, 0, r]."""

    f: np.ndarray  # 1x3 on [theta, a, v]
    f_reduced: np.ndarray  # 1x2 on [theta, v], the well-posed design
    g: np.ndarray  # 1x3, (B^T B)^-1 B^T
    rho: float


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
