"""The per-axis controller interface shared by RM-ISMC and the two baselines."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from flightctl.design import Design


@dataclass(frozen=True)
class AxisCommand:
    """One tick's output of an axis controller.

    ``u_rad`` is the limited attitude target; ``u_unlimited_rad`` what the law asked for;
    ``v_ref_mps`` the velocity the controller tracks this tick (reference-model velocity for
    RM-ISMC, the raw target for the baselines); ``x_ref`` the reference state [theta, a, v];
    ``sigma`` the sliding variable (0 for PID); ``u_eq_rad`` the sliding-mode laws' equivalent
    control (the part of ``u`` without the switching term; NaN for PID).
    """

    u_rad: float
    u_unlimited_rad: float
    v_ref_mps: float
    x_ref: np.ndarray
    sigma: float
    u_eq_rad: float = math.nan

    @property
    def saturated(self) -> bool:
        return self.u_rad != self.u_unlimited_rad


class AxisController(Protocol):
    def step(self, estimate: np.ndarray, target_mps: float, v_meas_mps: float | None = None) -> AxisCommand:
        """``v_meas_mps``: this tick's measured velocity, if any (only RM-ISMC with
        ``integrate_innovation`` uses it)."""
        ...

    def reset(self) -> None: ...


def clip(u: float, limit: float) -> float:
    """Symmetric saturation ``min(max(u, -limit), limit)``."""
    return -limit if u < -limit else (limit if u > limit else u)


def integrate_unless_winding(integral: float, increment: float, du_dintegral: float, u: float, u_lim: float) -> float:
    """Conditional integration (anti-windup): skip an increment that deepens saturation.

    ``du_dintegral`` is the sign/gain with which the integral moves the command; when the
    command is limited (u != u_lim) and the increment pushes it further out, freeze.
    """
    if u != u_lim and (u - u_lim) * du_dintegral * increment > 0.0:
        return integral
    return integral + increment


CONTROLLERS = ("rmismc", "pid", "lqr-ismc")


def make_controller(kind: str, design: "Design") -> AxisController:
    """A fresh per-axis controller of ``kind`` (one of :data:`CONTROLLERS`) for ``design``."""
    from flightctl.control.ismc import RmIsmc
    from flightctl.control.lqr_ismc import LqrIsmc
    from flightctl.control.pid import VelocityPid

    if kind == "rmismc":
        return RmIsmc.from_design(design)
    if kind == "pid":
        return VelocityPid.from_design(design)
    if kind == "lqr-ismc":
        return LqrIsmc.from_design(design)
    raise ValueError(f"unknown controller {kind!r} (choose from {', '.join(CONTROLLERS)})")
