"""Wind: steady vector plus turbulence from the first-order Dryden (Gauss-Markov) form.

Gust model (documented simplification of MIL-F-8785C Dryden): with frozen turbulence convected
past the hovering vehicle at the mean wind speed ``V`` (at least 1 m/s), each axis is a
first-order Gauss-Markov process, the Dryden longitudinal spectrum
``Phi(w) = sigma^2 (2 L / (pi V)) / (1 + (L w / V)^2)``, i.e. time constant ``tau = L / V``.
Exact discretisation: ``g_k+1 = a g_k + sigma sqrt(1 - a^2) n_k`` with ``a = exp(-dt / tau)``
(stationary std exactly sigma). Horizontal axes use ``gust_sigma_mps`` and ``gust_length_m``;
the vertical axis uses half of both (low-altitude turbulence is weaker and shorter vertically).

The paper's gust test ("3-5 m/s gusts") is ``steady 4 m/s, sigma 1 m/s`` (see sitl/README.md).
"""

from __future__ import annotations

import math

from .config import Wind as WindCfg
from .sensors import NoiseSource


class WindModel:
    def __init__(self, cfg: WindCfg, noise: NoiseSource, update_hz: float = 50.0):
        self.steady = tuple(cfg.steady_ned_mps)
        self.sigma = (cfg.gust_sigma_mps, cfg.gust_sigma_mps, 0.5 * cfg.gust_sigma_mps)
        self.lengths = (cfg.gust_length_m, cfg.gust_length_m, 0.5 * cfg.gust_length_m)
        self.dt = 1.0 / update_hz
        self._set_time_constants()
        self.noise = noise
        self.gust = [0.0, 0.0, 0.0]
        self._t_next = 0.0
        self.enabled_gusts = cfg.gust_sigma_mps > 0.0
        self.wind_ned_mps = self.steady
        if self.enabled_gusts:       # start from the stationary distribution, not from calm
            self.gust = [s * noise.normal() for s in self.sigma]
            self._compose()

    def _set_time_constants(self) -> None:
        v_mean = max(math.sqrt(sum(c * c for c in self.steady)), 1.0)
        self.a = tuple(math.exp(-self.dt * v_mean / L) for L in self.lengths)
        self.b = tuple(s * math.sqrt(1.0 - a * a) for s, a in zip(self.sigma, self.a))

    def set_steady(self, steady_ned_mps: tuple) -> None:
        """Step the steady wind (a gust front); the gusts go on, with tau = L / V of the new
        mean speed."""
        self.steady = tuple(float(c) for c in steady_ned_mps)
        self._set_time_constants()
        self._compose()

    def _compose(self) -> None:
        s, g = self.steady, self.gust
        self.wind_ned_mps = (s[0] + g[0], s[1] + g[1], s[2] + g[2])

    def update(self, t_s: float) -> tuple:
        """Wind velocity (m/s, NED, the air's motion) at time t_s."""
        if self.enabled_gusts and t_s >= self._t_next:
            self._t_next = t_s + self.dt
            n = self.noise.normal
            for i in range(3):
                self.gust[i] = self.a[i] * self.gust[i] + self.b[i] * n()
            self._compose()
        return self.wind_ned_mps


def wind_from_speed_direction(speed_mps: float, from_deg: float) -> tuple[float, float, float]:
    """Steady NED wind vector for a wind blowing FROM compass direction from_deg."""
    a = math.radians(from_deg)
    return (-speed_mps * math.cos(a), -speed_mps * math.sin(a), 0.0)
