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

Both plants take the attitude loop's dead time ``t_delay_s`` of their model (0 in the paper):
the attitude loop sees the command that late. RM-ISMC acts on the state predicted over the
design's dead time (:meth:`SteadyStateKalman.control_estimate`); the baselines on the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightctl.control import SteadyStateKalman, make_controller
from flightctl.design import Design
from flightctl.gains import ModelParams
from flightctl.model import delayed_input, discretise, velocity_model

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
    """Eq. (5) stepped exactly with ZOH at the loop period (and its dead time, exactly)."""

    def __init__(self, p: ModelParams, dt_s: float):
        model = velocity_model(p)
        dm = discretise(model, dt_s)
        self.phi, self.gamma = dm.phi, dm.gamma[:, 0]
        self.x = np.zeros(4)
        self.delay = delayed_input(model, dt_s, p.t_delay_s) if p.t_delay_s > 0 else None
        self.sent = [0.0] * ((self.delay.ticks + 2) if self.delay else 1)  # u[k], u[k-1], ...

    def state(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.x)

    def step(self, u: float) -> None:
        if self.delay is None:
            self.x = self.phi @ self.x + self.gamma * u
            return
        self.sent = [u] + self.sent[:-1]
        n = self.delay.ticks
        self.x = self.phi @ self.x + self.delay.gamma0 * self.sent[n] + self.delay.gamma1 * self.sent[n + 1]


class _QuadraticDragPlant:
    """Eq. (1) + (3): theta' = (K u - theta)/T, v' = g theta - (C_v v|v| + D v)/m, v_d' = (v - v_d)/t_d."""

    SUBSTEPS = 10

    def __init__(self, p: ModelParams, dt_s: float, linear_drag_per_s: float = 0.0, tan_tilt: bool = False,
                 attitude_rate_max_rad_s: float = 0.0):
        self.p, self.h = p, dt_s / self.SUBSTEPS
        self.lin = linear_drag_per_s
        self.tan_tilt, self.rate_max = tan_tilt, attitude_rate_max_rad_s
        self.x = np.zeros(3)  # theta, v, v_d
        # dead time: the command u[k] reaches the attitude loop t_delay_s later (sub-step resolution)
        self.lag = int(round(p.t_delay_s / self.h))
        self.queue = [0.0] * self.lag

    def _f(self, x: np.ndarray, u: float) -> np.ndarray:
        p = self.p
        theta, v, v_d = x
        # thrust tilted by theta at constant altitude: g tan(theta) (eq. 5 linearises it to g theta)
        push = math.tan(theta) if self.tan_tilt else theta
        accel = p.gravity_mps2 * push - p.c_v * v * abs(v) / p.mass_kg - self.lin * v
        rate = (p.k_att * u - theta) / p.t_att_s
        if self.rate_max:  # the attitude controller's rate limit (PX4: MC_ROLLRATE_MAX)
            rate = min(max(rate, -self.rate_max), self.rate_max)
        return np.array([rate, accel, (v - v_d) / p.t_d_s])

    def state(self) -> tuple[float, float, float, float]:
        theta, v, v_d = (float(s) for s in self.x)
        a = float(self._f(self.x, 0.0)[1])
        return theta, a, v, v_d

    def step(self, u: float) -> None:
        x, h = self.x, self.h
        self.queue.extend([u] * self.SUBSTEPS)
        for _ in range(self.SUBSTEPS):
            seen = self.queue.pop(0) if self.lag else u
            k1 = self._f(x, seen)
            k2 = self._f(x + 0.5 * h * k1, seen)
            k3 = self._f(x + 0.5 * h * k2, seen)
            k4 = self._f(x + h * k3, seen)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not self.lag:
            self.queue = self.queue[-(self.SUBSTEPS):]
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
    tan_tilt: bool = False,
    attitude_rate_max_rad_s: float = 0.0,
    command_rate_max_rad_s: float = 0.0,
) -> SimResult:
    """Fly ``controller`` designed in ``design`` on ``plant`` (built from ``plant_model``).

    ``plant_model`` defaults to the design's own model; pass another (e.g. a different mass)
    to test robustness: the controller keeps its design. Closer to a real vehicle (quadratic
    plant): ``tan_tilt`` (acceleration ``g tan(theta)``), ``attitude_rate_max_rad_s`` (the
    attitude loop's rate limit) and ``command_rate_max_rad_s`` (the runtime's tilt-rate limit on
    the command; the filter and a hedged reference see what was sent).
    """
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r} (choose from {', '.join(PLANTS)})")
    if estimator not in ("kalman", "truth"):
        raise ValueError(f"unknown estimator {estimator!r} (kalman or truth)")
    dt = design.dt_s
    p = plant_model or design.gains.model
    if plant == "linear" and linear_drag_per_s:
        raise ValueError("linear_drag_per_s applies to the quadratic plant only")
    if plant == "linear" and (tan_tilt or attitude_rate_max_rad_s):
        raise ValueError("tan_tilt and attitude_rate_max_rad_s apply to the quadratic plant only")
    sim = (_LinearPlant(p, dt) if plant == "linear"
           else _QuadraticDragPlant(p, dt, linear_drag_per_s, tan_tilt, attitude_rate_max_rad_s))
    ctl = make_controller(controller, design)
    kf = SteadyStateKalman.from_design(design)
    kf.reset()
    rng = np.random.default_rng(seed)
    delay_ticks = int(round(sensor_delay_s / dt))
    u_last = 0.0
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
        if controller == "rmismc":
            cmd = ctl.step(kf.control_estimate(estimate), r, float(z[1]), defer_reference=True)
        else:
            cmd = ctl.step(estimate, r, float(z[1]))
        u_sent = cmd.u_rad
        if command_rate_max_rad_s:
            step_max = command_rate_max_rad_s * dt
            u_sent = min(max(u_sent, u_last - step_max), u_last + step_max)
        u_last = u_sent
        if controller == "rmismc":
            ctl.advance_reference(u_sent)
        kf.predict(u_sent)
        sim.step(u_sent)
        for key, val in (("t", t), ("r", r), ("vref", cmd.v_ref_mps), ("v", v), ("u", u_sent),
                         ("theta", theta), ("a", a), ("sigma", cmd.sigma), ("vest", estimate[2]),
                         ("aest", estimate[1])):
            out[key][k] = val
    meta = {"controller": controller, "plant": plant, "estimator": estimator, "mass_kg": p.mass_kg,
            "design_model": design.gains.name, "dt_s": dt, "sensor_delay_s": sensor_delay_s,
            "noise_std": list(noise_std), "seed": seed}
    return SimResult(out["t"], out["r"], out["vref"], out["v"], out["u"], out["theta"], out["a"],
                     out["sigma"], out["vest"], out["aest"], meta)


def linearised_closed_loop(design: Design, plant_model: ModelParams | None = None, eps: float = 1e-7) -> np.ndarray:
    """Eigenvalues of RM-ISMC's closed loop at 50 Hz, linearised about hover, on the linear plant
    ``plant_model`` (eq. 5 with its dead time ``t_delay_s``; default: the design's own model).

    The stacked state is the plant's ``X`` and its commands in flight, the filter's prior and its
    command buffer, the reference model and the integral; one period is one tick of the hot path
    (:class:`~flightctl.control.fast.RmIsmcAxisTick`) followed by the plant's step. The switch
    ``sigma / (|sigma| + delta)`` is linearised (slope ``1/delta``) by taking central differences
    of ``eps``; the output limit is not reached there. A spectral radius below 1 means the
    loop holds hover; a pair on or outside the unit circle at an angle ``w dt`` is a limit cycle
    at ``w / 2 pi`` Hz (the hover oscillation a design without the dead time has on PX4).
    """
    a, _, _, _ = _hover_loop(design, plant_model, eps)
    return np.linalg.eigvals(a)


def noise_sensitivity(design: Design, freqs_hz, plant_model: ModelParams | None = None) -> dict:
    """What the linearised hover loop (:func:`linearised_closed_loop`) does with an error ``n`` in the
    velocity it is given (an estimator's: PX4's EKF2 on SIH), per frequency (Hz), as complex gains:

    - ``seen``: ``(v_d + n) / n``, the output sensitivity ``S``: what a steady RMS on the estimate
      reports (1: the error passes as it is; 0: the vehicle moves to cancel it in the estimate);
    - ``true``: ``v / n``, the vehicle's true motion it causes (``S - 1`` without the sensor lag);
    - ``theta``: ``theta / n`` (rad per m/s), the attitude motion it causes.

    ``z = exp(j 2 pi f dt)``, ``G(z) = C (z I - A)^-1 B + D`` of the loop linearised at 50 Hz.
    """
    a, b, c, d = _hover_loop(design, plant_model)
    eye = np.eye(a.shape[0])
    gains = np.array([c @ np.linalg.solve(np.exp(2j * np.pi * f * design.dt_s) * eye - a, b) + d
                      for f in np.atleast_1d(np.asarray(freqs_hz, dtype=float))])
    return {"seen": gains[:, 0], "true": gains[:, 1], "theta": gains[:, 2]}


def _hover_loop(design: Design, plant_model: ModelParams | None = None, eps: float = 1e-7):
    """``(A, B, C, D)`` of RM-ISMC's hover loop at 50 Hz, linearised (:func:`linearised_closed_loop`
    for the state): input the error ``n`` added to the velocity the loop is given, outputs
    ``[v_d + n, v, theta]``."""
    from flightctl.control.fast import RmIsmcAxisTick
    from flightctl.model import input_invariant

    p = plant_model or design.gains.model
    plant = _LinearPlant(p, design.dt_s)
    fast = RmIsmcAxisTick(design)
    # eq. (5)'s invariant z = g theta - a - d v is an uncontrollable integrator of the plant (z = 0 on
    # a vehicle) and, when the filter holds it, of the filter: both are taken on their manifolds
    plant_basis = input_invariant(velocity_model(p))[1]
    filter_basis = input_invariant(design.model)[1] if design.kalman.holds_invariant else np.eye(4)
    n_plant_buf = len(plant.sent)
    n_ub = len(fast.ub)
    sizes = (plant_basis.shape[1], n_plant_buf, filter_basis.shape[1], n_ub, 3, 1)
    dim = sum(sizes)
    plant_left, filter_left = np.linalg.pinv(plant_basis), np.linalg.pinv(filter_basis)

    def step(state: np.ndarray, n: float) -> tuple[np.ndarray, np.ndarray]:
        parts = np.split(state, np.cumsum(sizes)[:-1])
        plant.x = plant_basis @ parts[0]
        plant.sent = parts[1].tolist()
        fast.x = (filter_basis @ parts[2]).tolist()
        fast.ub, fast.x_m, fast.e_i = parts[3].tolist(), parts[4].tolist(), float(parts[5][0])
        theta, _, v, v_d = plant.state()
        y = np.array([v_d + n, v, theta])
        u = fast.tick(theta, v_d + n, 0.0)
        if plant.delay is None:
            plant.sent = [u]
        plant.step(u)
        return np.concatenate([plant_left @ plant.x, plant.sent, filter_left @ np.array(fast.x), fast.ub, fast.x_m,
                               [fast.e_i]]), y

    a, c = np.zeros((dim, dim)), np.zeros((3, dim))
    for i in range(dim):
        dx = np.zeros(dim)
        dx[i] = eps
        (xp, yp), (xm, ym) = step(dx, 0.0), step(-dx, 0.0)
        a[:, i], c[:, i] = (xp - xm) / (2.0 * eps), (yp - ym) / (2.0 * eps)
    (xp, yp), (xm, ym) = step(np.zeros(dim), eps), step(np.zeros(dim), -eps)
    return a, (xp - xm) / (2.0 * eps), c, (yp - ym) / (2.0 * eps)


def hover_noise_response(design: Design, velocity_error_mps: np.ndarray, plant_model: ModelParams | None = None,
                         settle_s: float = 5.0) -> dict:
    """RM-ISMC holding hover (target 0) on the linear plant of one axis while the velocity it is given
    carries ``velocity_error_mps`` (one sample a tick): what an estimator's error does to the vehicle.

    With PX4 SIH's EKF2 error against its simulated truth (``tests/data/px4_sih_ekf_velocity_error.csv``)
    this is the hover motion ``compare --px4`` measures: the loop takes the error for motion and tilts to
    cancel it, so the vehicle moves and its attitude wanders. Returns ``osc_rad`` (the attitude's
    oscillation amplitude above 0.3 Hz, :func:`~flightctl.px4.compare_metrics.oscillation_amplitude`, as in
    ``compare --px4``), ``measured_rms_mps`` (RMS of the velocity the loop sees: what a steady RMS on the
    estimate reports) and ``true_rms_mps`` (RMS of the plant's true velocity); the first ``settle_s``
    are left out. Deterministic: no random numbers.
    """
    from flightctl.control.fast import RmIsmcAxisTick
    from flightctl.px4.compare_metrics import oscillation_amplitude

    noise = np.asarray(velocity_error_mps, dtype=float)
    plant = _LinearPlant(plant_model or design.gains.model, design.dt_s)
    fast = RmIsmcAxisTick(design)
    theta = np.empty(noise.size)
    measured = np.empty(noise.size)
    true_v = np.empty(noise.size)
    for k, n in enumerate(noise):
        th, _, v, v_d = plant.state()
        theta[k], measured[k], true_v[k] = th, v_d + n, v
        plant.step(fast.tick(th, v_d + n, 0.0))
    keep = slice(int(round(settle_s / design.dt_s)), None)
    return {"osc_rad": oscillation_amplitude(theta[keep], design.dt_s),
            "measured_rms_mps": float(np.sqrt(np.mean(measured[keep] ** 2))),
            "true_rms_mps": float(np.sqrt(np.mean(true_v[keep] ** 2)))}
