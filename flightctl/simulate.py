"""Closed-loop simulation of one horizontal axis on the paper's model, at the loop rate.

Plants:

* ``linear``: eq. (5) exactly, stepped with its ZOH discretisation (the paper's simulation).
* ``quadratic``: eq. (1) as physics, ``m v' = m g theta - C_v v|v| - D v`` with the attitude
  loop of eq. (3), integrated with RK4 sub-steps; ``D`` (``linear_drag_per_s * m``) is an
  optional linear drag for airframes like PX4's SIH.

The controller sees the vehicle only through measurements [theta, v_measured] and the
steady-state Kalman filter (or, with ``estimator="truth"``, the true state, as the paper
assumes in its design). ``v_measured`` is the lagged ``v_d`` of eq. (5), or ``v`` delayed by
``sensor_delay_s`` when that is set, plus optional white noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightctl.control import SteadyStateKalman, make_controller
from flightctl.design import Design
from flightctl.gains import ModelParams
from flightctl.model import discretise, velocity_model

PLANTS = ("linear", "quadratic")


@dataclass(frozen=True)
class Target:
    """A velocity target profile ``r(t)`` (m/s)."""

    kind: str
    amplitude_mps: float
    period_s: float = 0.0
    start_s: float = 0.0

    def __call__(self, t_s: float) -> float:
        if t_s < self.start_s:
            return 0.0
        if self.kind == "step":
            return self.amplitude_mps
        if self.kind == "sine":
            return self.amplitude_mps * math.sin(2.0 * math.pi * (t_s - self.start_s) / self.period_s)
        if self.kind == "square":
            half = int((t_s - self.start_s) / (self.period_s / 2.0))
            return self.amplitude_mps if half % 2 == 0 else -self.amplitude_mps
        raise ValueError(f"unknown target kind {self.kind!r}")


def parse_target(spec: str) -> Target:
    """``step:5``, ``step:5@1`` (start at 1 s), ``sine:2:10`` (2 m/s, 10 s period), ``square:3:8``."""
    try:
        head, _, at = spec.partition("@")
        kind, *args = head.split(":")
        start = float(at) if at else 0.0
        if kind == "step" and len(args) == 1:
            target = Target("step", float(args[0]), 0.0, start)
        elif kind in ("sine", "square") and len(args) == 2 and float(args[1]) > 0:
            target = Target(kind, float(args[0]), float(args[1]), start)
        else:
            raise ValueError
        if not all(math.isfinite(x) for x in (target.amplitude_mps, target.period_s, target.start_s)):
            raise ValueError
        return target
    except ValueError:
        raise ValueError(
            f"bad target {spec!r}: use step:AMP[@T0], sine:AMP:PERIOD[@T0] or square:AMP:PERIOD[@T0]"
        ) from None


@dataclass
class SimResult:
    """Time series of a simulated flight, one sample per controller tick."""

    t_s: np.ndarray
    target_mps: np.ndarray
    v_ref_mps: np.ndarray
    v_mps: np.ndarray
    u_rad: np.ndarray
    theta_rad: np.ndarray
    a_mps2: np.ndarray
    sigma: np.ndarray
    v_est_mps: np.ndarray
    a_est_mps2: np.ndarray
    meta: dict = field(default_factory=dict)

    def series(self) -> dict[str, list[float]]:
        """The time series as plain lists (the ``--json`` output)."""
        return {
            "t_s": self.t_s.tolist(),
            "target_mps": self.target_mps.tolist(),
            "v_ref_mps": self.v_ref_mps.tolist(),
            "v_mps": self.v_mps.tolist(),
            "u_rad": self.u_rad.tolist(),
        }


class _LinearPlant:
    """Eq. (5) stepped exactly with ZOH at the loop period."""

    def __init__(self, p: ModelParams, dt_s: float):
        dm = discretise(velocity_model(p), dt_s)
        self.phi, self.gamma = dm.phi, dm.gamma[:, 0]
        self.x = np.zeros(4)

    def state(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.x)

    def step(self, u: float) -> None:
        self.x = self.phi @ self.x + self.gamma * u


class _QuadraticDragPlant:
    """Eq. (1) + (3): theta' = (K u - theta)/T, v' = g theta - (C_v v|v| + D v)/m, v_d' = (v - v_d)/t_d."""

    SUBSTEPS = 10

    def __init__(self, p: ModelParams, dt_s: float, linear_drag_per_s: float = 0.0):
        self.p, self.h = p, dt_s / self.SUBSTEPS
        self.lin = linear_drag_per_s
        self.x = np.zeros(3)  # theta, v, v_d

    def _f(self, x: np.ndarray, u: float) -> np.ndarray:
        p = self.p
        theta, v, v_d = x
        accel = p.gravity_mps2 * theta - p.c_v * v * abs(v) / p.mass_kg - self.lin * v
        return np.array([(p.k_att * u - theta) / p.t_att_s, accel, (v - v_d) / p.t_d_s])

    def state(self) -> tuple[float, float, float, float]:
        theta, v, v_d = (float(s) for s in self.x)
        a = float(self._f(self.x, 0.0)[1])
        return theta, a, v, v_d

    def step(self, u: float) -> None:
        x, h = self.x, self.h
        for _ in range(self.SUBSTEPS):
            k1 = self._f(x, u)
            k2 = self._f(x + 0.5 * h * k1, u)
            k3 = self._f(x + 0.5 * h * k2, u)
            k4 = self._f(x + h * k3, u)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.x = x


def simulate(
    design: Design,
    controller: str,
    target: Target,
    duration_s: float = 15.0,
    plant: str = "linear",
    plant_model: ModelParams | None = None,
    estimator: str = "kalman",
    sensor_delay_s: float = 0.0,
    noise_std: tuple[float, float] = (0.0, 0.0),
    linear_drag_per_s: float = 0.0,
    seed: int = 0,
) -> SimResult:
    """Fly ``controller`` designed in ``design`` on ``plant`` (built from ``plant_model``).

    ``plant_model`` defaults to the design's own model; pass another (e.g. a different mass)
    to test robustness: the controller keeps its design.
    """
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r} (choose from {', '.join(PLANTS)})")
    if estimator not in ("kalman", "truth"):
        raise ValueError(f"unknown estimator {estimator!r} (kalman or truth)")
    dt = design.dt_s
    p = plant_model or design.gains.model
    if plant == "linear" and linear_drag_per_s:
        raise ValueError("linear_drag_per_s applies to the quadratic plant only")
    sim = _LinearPlant(p, dt) if plant == "linear" else _QuadraticDragPlant(p, dt, linear_drag_per_s)
    ctl = make_controller(controller, design)
    kf = SteadyStateKalman.from_design(design)
    kf.reset()
    rng = np.random.default_rng(seed)
    delay_ticks = int(round(sensor_delay_s / dt))
    v_history = [0.0] * (delay_ticks + 1)

    n = int(round(duration_s / dt)) + 1
    out = {k: np.zeros(n) for k in ("t", "r", "vref", "v", "u", "theta", "a", "sigma", "vest", "aest")}
    for k in range(n):
        t = k * dt
        r = target(t)
        theta, a, v, v_d = sim.state()
        v_history.append(v)
        v_history.pop(0)
        v_meas = v_history[0] if delay_ticks else v_d
        z = np.array([theta + noise_std[0] * rng.standard_normal(), v_meas + noise_std[1] * rng.standard_normal()])
        if estimator == "kalman":
            estimate = kf.update(z)
        else:
            estimate = np.array([theta, a, v, v_d])
        cmd = ctl.step(estimate, r, float(z[1]))
        kf.predict(cmd.u_rad)
        sim.step(cmd.u_rad)
        for key, val in (("t", t), ("r", r), ("vref", cmd.v_ref_mps), ("v", v), ("u", cmd.u_rad),
                         ("theta", theta), ("a", a), ("sigma", cmd.sigma), ("vest", estimate[2]),
                         ("aest", estimate[1])):
            out[key][k] = val
    meta = {"controller": controller, "plant": plant, "estimator": estimator, "mass_kg": p.mass_kg,
            "design_model": design.gains.name, "dt_s": dt, "sensor_delay_s": sensor_delay_s,
            "noise_std": list(noise_std), "seed": seed}
    return SimResult(out["t"], out["r"], out["vref"], out["v"], out["u"], out["theta"], out["a"],
                     out["sigma"], out["vest"], out["aest"], meta)
