"""What holding a speed needs of attitude target, and whether the switch can supply what u_eq misses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightctl.design.reference import ReferenceModel
from flightctl.design.surface import SlidingSurface, TrackingLaw, law_output, paper_law
from flightctl.gains import Gains, ModelParams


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
