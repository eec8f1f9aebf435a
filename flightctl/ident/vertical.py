"""The vertical axis's model from a flight (``flightctl identify --axis z``). Pure numpy/scipy.

The collective as eq. (5)'s input (:mod:`flightctl.design.vertical`): ``u = T cos(roll) cos(pitch)
/ T_hover - 1`` from the thrust sent, the measured attitude and the hover thrust the record holds,
the climb rate ``v_up = -vd`` its output. Output-error fit, over every airborne stretch of the
flight, of ``k_thrust``, ``t_thrust_s`` (the collective's lag), the vertical drag ``2 C_v / m``, a
dead time and ``u0``, a constant the hover thrust missed (so ``k_thrust (u + u0)`` is what
accelerates the vehicle): eq. (5) simulated from rest at each stretch's first climb rate, with
the climb rate's lag ``t_d_s`` fixed to the horizontal model's (the same sensor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from flightctl.ident.fit import ci95_half_widths, delay_signal, fit_quality, FitQuality
from flightctl.model import eq5_matrices

MIN_STRETCH_S = 3.0  # shorter airborne stretches hold too little of the collective's response
MIN_EXCITATION = 0.01  # std of u: a collective that never moved identifies nothing
MIN_R2 = 0.6
# name, initial guess, bounds
_PARAMS = (("k_thrust", 1.0, (0.2, 5.0)), ("t_thrust_s", 0.08, (0.005, 1.0)), ("drag_per_s", 0.1, (0.0, 5.0)),
           ("delay_s", 0.02, (0.0, 0.3)), ("u0", 0.0, (-0.5, 0.5)))


class VerticalIdentError(ValueError):
    """No vertical model from this flight (one line)."""


@dataclass(frozen=True)
class VerticalFit:
    k_thrust: float
    t_thrust_s: float
    drag_per_s: float
    delay_s: float
    u0: float
    ci95: dict[str, float]
    quality: FitQuality
    t_d_s: float
    stretches: int
    windows: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...] = ()  # (t_s, v_up measured, simulated)

    def c_v(self, mass_kg: float) -> float:
        """Eq. (5)'s ``C_v`` (kg/s) for the ``[vertical] c_v`` field: ``drag_per_s m / 2``."""
        return self.drag_per_s * mass_kg / 2.0


def collective(thrust_norm: np.ndarray, roll_rad: np.ndarray, pitch_rad: np.ndarray,
               hover_thrust: np.ndarray) -> np.ndarray:
    """``u = T cos(roll) cos(pitch) / T_hover - 1``: the vertical share of the thrust, relative to hover."""
    return thrust_norm * np.cos(roll_rad) * np.cos(pitch_rad) / hover_thrust - 1.0


def _stretches(ok: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    return [(a, b) for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_len]


def simulate_climb(u: np.ndarray, v0_mps: float, p: np.ndarray, t_d_s: float, dt_s: float,
                   gravity_mps2: float) -> np.ndarray:
    """The measured climb rate eq. (5) predicts for the collective ``u`` (parameters ``p`` as
    :data:`_PARAMS`), from a steady climb at ``v0_mps``."""
    k, t, drag, delay, u0 = p
    a, b = eq5_matrices(k, t, drag, t_d_s, gravity_mps2)
    m = np.zeros((5, 5))
    m[:4, :4], m[:4, 4:] = a, b
    e = scipy.linalg.expm(m * dt_s)
    ad, bd = e[:4, :4], e[:4, 4]
    w = delay_signal(u, delay, dt_s) + u0
    theta0 = k * w[0]
    x = np.array([theta0, gravity_mps2 * theta0 - drag * v0_mps, v0_mps, v0_mps])
    out = np.empty(u.size)
    for n in range(u.size):
        out[n] = x[3]
        x = ad @ x + bd * w[n]
    return out


def fit_vertical(t_s: np.ndarray, u: np.ndarray, v_up_mps: np.ndarray, airborne: np.ndarray, t_d_s: float,
                 dt_s: float, gravity_mps2: float = 9.81) -> VerticalFit:
    """Fit the vertical model on every airborne stretch where ``u`` and ``v_up_mps`` are finite."""
    ok = airborne & np.isfinite(u) & np.isfinite(v_up_mps)
    spans = _stretches(ok, int(round(MIN_STRETCH_S / dt_s)))
    if not spans:
        raise VerticalIdentError(f"no airborne stretch of {MIN_STRETCH_S:g} s with the thrust, the attitude "
                                 "and the climb rate")
    us = [u[a:b] for a, b in spans]
    vs = [v_up_mps[a:b] for a, b in spans]
    excitation = float(np.std(np.concatenate(us)))
    if excitation < MIN_EXCITATION:
        raise VerticalIdentError(f"the collective hardly moved (std {excitation:.4f} of the hover thrust, needs "
                                 f"{MIN_EXCITATION:g}): fly a climb or a descent")

    def residuals(p: np.ndarray) -> np.ndarray:
        return np.concatenate([simulate_climb(ui, vi[0], p, t_d_s, dt_s, gravity_mps2) - vi for ui, vi in zip(us, vs)])

    x0 = np.array([p[1] for p in _PARAMS])
    lo, hi = np.array([p[2][0] for p in _PARAMS]), np.array([p[2][1] for p in _PARAMS])
    r = scipy.optimize.least_squares(residuals, x0, bounds=(lo, hi), x_scale=np.array([0.5, 0.05, 0.1, 0.02, 0.05]))
    ends = list(np.cumsum([len(v) for v in vs]))
    ci = ci95_half_widths(r.fun, r.jac, ends)
    sims = [simulate_climb(ui, vi[0], r.x, t_d_s, dt_s, gravity_mps2) for ui, vi in zip(us, vs)]
    quality = fit_quality(vs, sims)
    fit = VerticalFit(*(float(v) for v in r.x), ci95={p[0]: float(c) for p, c in zip(_PARAMS, ci)}, quality=quality,
                      t_d_s=t_d_s, stretches=len(spans),
                      windows=tuple((t_s[a:b], v, s) for (a, b), v, s in zip(spans, vs, sims)))
    if not quality.r2 >= MIN_R2:
        raise VerticalIdentError(f"the vertical model explains too little of the climb rate (R2 {quality.r2:.2f}, "
                                 f"needs {MIN_R2:g}): fly a climb or a descent")
    if not math.isfinite(fit.t_thrust_s):
        raise VerticalIdentError("no finite collective lag")
    return fit
