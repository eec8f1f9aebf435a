"""Offline design: the paper's steps 2-4 from a gains file, one module per step.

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

from flightctl.design.authority import (AuthorityCheck, authority_check, equivalent_control_at_rest,
                                        steady_attitude_target_rad)
from flightctl.design.errors import DesignError
from flightctl.design.kalman import KalmanDesign, dare_doubling, kalman_gain, solve_dare
from flightctl.design.lqr import PAPER_LQR_F, LqrIsmcDesign, lqr_ismc_gain
from flightctl.design.reference import (REFERENCE_OUTPUT, ReferenceModel, build_reference_model, reference_gains,
                                        reference_model_matrix)
from flightctl.design.surface import (SlidingSurface, TrackingLaw, boundary_layer_for_delay, build_surface,
                                      feedforward_law, law_output,
                                      paper_law, sliding_poles, sliding_system)
from flightctl.design.tuning import ReferenceTuning, reference_demand, scaled_k_m, tune_reference
from flightctl.design.vertical import flies_vertical_rmismc, vertical_axis_gains
from flightctl.gains import Gains
from flightctl.model import DelayedInput, DiscreteModel, LinearModel, delayed_input, discretise, input_invariant, velocity_model

__all__ = [
    "AuthorityCheck",
    "Design",
    "DesignError",
    "KalmanDesign",
    "LqrIsmcDesign",
    "PAPER_LQR_F",
    "REFERENCE_OUTPUT",
    "ReferenceModel",
    "ReferenceTuning",
    "SlidingSurface",
    "TrackingLaw",
    "authority_check",
    "build_reference_model",
    "build_surface",
    "dare_doubling",
    "design",
    "design_summary",
    "with_link_delay",
    "LINK_DELAY_TOLERATED_S",
    "equivalent_control_at_rest",
    "feedforward_law",
    "hover_variant",
    "kalman_gain",
    "law_output",
    "lqr_ismc_gain",
    "paper_law",
    "reference_demand",
    "reference_gains",
    "reference_model_matrix",
    "scaled_k_m",
    "sliding_poles",
    "sliding_system",
    "solve_dare",
    "steady_attitude_target_rad",
    "tune_reference",
]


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
    law: TrackingLaw | None = None
    delay: DelayedInput | None = None
    tuning: ReferenceTuning | None = None
    vertical: "Design | None" = None  # the vertical RM-ISMC's design ([vertical] controller = "rmismc")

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


def design(gains: Gains) -> Design:
    """Run the paper's design steps 2-4 (and Method B's) for ``gains``.

    Refuses (:class:`DesignError`) a surface whose sliding dynamics are unstable, a Kalman
    filter whose error dynamics are unstable or unsolvable, and an LQR with no solution.
    Beyond the paper (each off unless the gains file asks): the reference tuned from the limits
    (``[reference_model] tune``), the feed-forward law and hedging, the attitude dead time
    (``[model] t_delay_s``: the filter predicts with the delayed input, the law acts on the
    state predicted over the delay); the vertical axis as RM-ISMC (``[vertical] controller =
    "rmismc"``, :mod:`flightctl.design.vertical`), designed alongside as ``Design.vertical``.
    """
    try:
        d = _design(gains)
        if flies_vertical_rmismc(gains):
            try:
                vertical = _design(vertical_axis_gains(gains))
            except DesignError as exc:  # "<name> [vertical]: why"
                raise DesignError(str(exc)) from None
            d = dataclasses.replace(d, vertical=vertical)
        return d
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


def hover_variant(d: Design) -> Design | None:
    """``d`` with the hover filter (``[kalman] hover_r_v`` as the velocity's measurement variance),
    None when the gains file has none. Only the filter's gain changes: the reference, the surface and
    the law do not depend on ``r``, so the runtime can swap it in and out with every state carried."""
    k = d.gains.kalman
    if k.hover_r_v <= 0.0:
        return None
    return design(dataclasses.replace(d.gains, kalman=dataclasses.replace(k, r=(k.r[0], k.hover_r_v))))


# The link's excess dead time RM-ISMC flies through on its widened boundary layer alone; only the
# excess over it goes into the predictor. Measured with `faults run` (sitl_hexa960_feedforward, seed
# 1): through 50 +- 20 ms each way the predictor cost tracking (mean |r - v| +11.6 % over the
# no-fault flight with it, +5.7 % without; PID +5.7 %), through 150 +- 50 ms it held the loop
# together (+0.5 % with it, +2.5 % without; PID +1.2 %); docs/design.md has the rest. On the
# linearised hover loop the widened layer alone keeps its damping beyond 0.3 s (tests/unit/test_link_delay.py).
LINK_DELAY_TOLERATED_S = 0.16


def with_link_delay(d: Design, extra_s: float) -> Design:
    """``d`` flown through ``extra_s`` of dead time beyond what the identification saw (the link's,
    as :class:`~flightctl.mavlink.round_trip.RoundTrip` measures it), both axes' designs and the
    vertical one: the switching law's boundary layer widened for the whole of it
    (:func:`~flightctl.design.surface.boundary_layer_for_delay`: what the switching corrects, it
    sees only after the whole dead time), and the filter's prediction and the law's predictor
    carrying what exceeds :data:`LINK_DELAY_TOLERATED_S`. The predictor makes the loop the
    design's own, a dead time late: past a few ticks that late start costs the tracking more than
    the damping it buys. The reference, the surface vector and the gains stay as designed, so it
    costs no new design: fit for a flight in progress."""
    predicted_s = max(0.0, extra_s - LINK_DELAY_TOLERATED_S)

    def delayed(x: Design) -> Design:
        m = x.gains.model
        gains = dataclasses.replace(x.gains, model=dataclasses.replace(m, t_delay_s=m.t_delay_s + predicted_s))
        surface = dataclasses.replace(
            x.surface, delta=boundary_layer_for_delay(x.surface.delta, x.dt_s, m.t_delay_s, extra_s))
        return dataclasses.replace(x, gains=gains, surface=surface,
                                   delay=delayed_input(x.model, x.dt_s, m.t_delay_s + predicted_s))

    out = delayed(d)
    return dataclasses.replace(out, vertical=delayed(d.vertical)) if d.vertical is not None else out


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
                   "hover_r_v": d.gains.kalman.hover_r_v,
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
        "vertical": None if d.vertical is None else design_summary(d.vertical),  # [vertical] controller = "rmismc"
    }
