"""Method B: LQR-based integral sliding mode control of ref. [28], eq. (26)-(27).

``E = X3 - X_bar`` with ``X_bar = [0, 0, r]`` (the model's equilibrium at speed r)::

    u_o     = -F E
    sigma_r = G E - G E_0 - G integral(A3 E + B3 u_o) dt        eq. (27)
    u       = sat(u_o - rho (G B3)^-1 sign(sigma_r), u_max)      eq. (26)

E_0 is the error at the first tick after a reset, so the loop starts on the manifold. A
target change needs no re-anchoring: G's velocity entry is zero, so r enters sigma_r only
through the closed loop.
"""

from __future__ import annotations

import numpy as np

from flightctl.control.base import AxisCommand, clip


class LqrIsmc:
    def __init__(self, f: np.ndarray, g: np.ndarray, a3: np.ndarray, b3: np.ndarray, rho: float,
                 u_max_rad: float, dt_s: float):
        self.f, self.g = np.asarray(f, float), np.asarray(g, float)
        self.a3, self.b3 = np.asarray(a3, float), np.asarray(b3, float)[:, 0]
        self.gb = float(self.g @ self.b3)
        self.rho, self.u_max_rad, self.dt_s = float(rho), float(u_max_rad), float(dt_s)
        self.reset()

    @classmethod
    def from_design(cls, design) -> "LqrIsmc":
        return cls(design.lqr.f, design.lqr.g, design.model.a3, design.model.b3, design.lqr.rho,
                   design.gains.ismc.u_max_rad, design.dt_s)

    def reset(self) -> None:
        self._ge0: float | None = None
        self._g_integral = 0.0

    def step(self, estimate: np.ndarray, target_mps: float, v_meas_mps: float | None = None) -> AxisCommand:
        x3 = np.asarray(estimate[:3], dtype=float)
        x_bar = np.array([0.0, 0.0, target_mps])
        e = x3 - x_bar
        if self._ge0 is None:
            self._ge0 = float(self.g @ e)
        u_o = -float(self.f @ e)
        sigma = float(self.g @ e) - self._ge0 - self._g_integral
        u = u_o - self.rho / self.gb * float(np.sign(sigma))
        u_lim = clip(u, self.u_max_rad)
        # the manifold integrates the nominal closed loop with the command actually applied
        self._g_integral += self.dt_s * float(self.g @ (self.a3 @ e + self.b3 * (u_lim - (u - u_o))))
        return AxisCommand(u_lim, u, target_mps, x_bar, sigma, u_o)
