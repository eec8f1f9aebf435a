"""Beyond the paper: the reference model's time scale picked from the vehicle's attitude limit
(``[reference_model] tune``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from flightctl.design.authority import steady_attitude_target_rad
from flightctl.design.errors import DesignError
from flightctl.design.reference import build_reference_model
from flightctl.design.surface import feedforward_law
from flightctl.gains import Gains, ModelParams
from flightctl.model import velocity_model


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
