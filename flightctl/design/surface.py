"""Eq. (15)-(23): the extended error system ``A_s, B_s``, the sliding surface ``S`` and the law it
tracks (the paper's, or the feed-forward law beyond it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flightctl.design.reference import ReferenceModel
from flightctl.gains import ModelParams
from flightctl.model import LinearModel, input_invariant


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


def delayed_correction_bound(dead_ticks: float) -> float:
    """The largest per-tick gain ``g`` for which ``sigma_{k+1} = sigma_k - g sigma_{k-n}`` is stable,
    ``2 sin(pi / (2 (2 n + 1)))`` for ``n = dead_ticks`` (2 with no dead time; ~pi / (2 n) for large n).

    That is the switching law inside its boundary layer: ``u_sw = -(c / S B_s) sigma / delta`` removes
    ``g = dt c / delta`` of sigma per tick, and what it corrects (the mismatch the model cannot
    predict: a disturbance, a wrong drag) shows up in sigma only after the loop's dead time, which
    no predictor of the model's own motion shortens.
    """
    n = max(float(dead_ticks), 0.0)
    return 2.0 * float(np.sin(np.pi / (2.0 * (2.0 * n + 1.0))))


def boundary_layer_for_delay(delta: float, dt_s: float, design_delay_s: float, extra_delay_s: float) -> float:
    """The boundary layer ``delta`` widened for ``extra_delay_s`` of dead time beyond the design's
    ``design_delay_s`` (s; a slower link): by the ratio of :func:`delayed_correction_bound` at the
    two dead times, so the switching keeps the same fraction of its stability bound,

        delta' = delta * bound(t_design / dt) / bound((t_design + t_extra) / dt)

    (e.g. x5.8 for 0.08 s at 50 Hz and no design dead time, x1.3 for 0.04 s on a design with 0.116 s).
    """
    if extra_delay_s <= 0.0:
        return float(delta)
    n0 = max(design_delay_s, 0.0) / dt_s
    return float(delta) * delayed_correction_bound(n0) / delayed_correction_bound(n0 + extra_delay_s / dt_s)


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
