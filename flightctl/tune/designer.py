"""The tune's step 3: from the identified model to a design, and what it predicts.

Pure (numbers in, gains and simulations out). On the base file's tunables (``flightctl gains
new``, or a file of the user's):

- the identified model with its attitude dead time (the design then predicts over it);
- the reference tuned from the tilt limit, the feed-forward law and hedging
  (``[reference_model] tune, feedforward, hedge``);
- the force state in the Kalman filter: the largest ``disturbance_q`` of :data:`FORCE_STATE_Q`
  whose design holds a step without a limit cycle when the velocity lag is a pure delay (an RTK
  solution's latency is one; eq. 5 models it as a first-order lag) and the attitude loop has
  :data:`STRESS_EXTRA_DELAY_S` more dead time than identified (:func:`stress_step`). A fast force
  state follows what the design mass misses over the payload range; behind a long lag it and the
  switching law chase each other (measured on the SITL's hexa1100_heavy, 0.25 s RTK latency:
  0.36-0.42 m/s steady RMS at 3 m/s with 0.01, 0.08 with 0.002; the stress step gives 0.32 and 0.03);
- ``c`` raised, in steps of 0.1, to the switching authority the envelope needs (the design's
  authority check at its top speed over its mass range);
- the predicted response of the verification profile, per axis, from the identified model
  (the same linear plant, Kalman filter, tilt and tilt-rate limits the runtime flies with).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from flightctl.design import Design, DesignError, design
from flightctl.gains import Gains, GainsError, gains_from_dict, gains_to_dict
from flightctl.mission import Mission
from flightctl.simulate import Target, simulate

FORCE_STATE_Q = (0.01, 0.005, 0.002, 0.001, 0.0005)  # (m/s^2)^2 per tick, fastest first
STRESS_EXTRA_DELAY_S = 0.04  # two ticks of dead time the identification may have missed (the link's)
STRESS_STEADY_RMS = 0.02  # a limit cycle: steady RMS above this fraction of the step
STRESS_DURATION_S = 10.0
MAX_C = 40.0  # beyond this the switching term is the controller: the model is wrong, not the gain
TILT_RATE_RAD_S = 4.0  # the runtime's default tilt-rate limit (fly --tilt-rate)


class TuneDesignError(Exception):
    """No usable design from this model (one line)."""


@dataclass(frozen=True)
class TunedDesign:
    gains: Gains
    design: Design
    c_before: float
    notes: tuple[str, ...]


def stress_step(d: Design, step_mps: float) -> float:
    """Steady RMS error (m/s, the last 3 s) of a ``step_mps`` step on the identified model with its
    velocity lag as a pure delay and :data:`STRESS_EXTRA_DELAY_S` more attitude dead time."""
    m = d.gains.model
    plant = dataclasses.replace(m, t_d_s=0.001, t_delay_s=m.t_delay_s + STRESS_EXTRA_DELAY_S)
    r = simulate(d, "rmismc", Target("step", step_mps), STRESS_DURATION_S, plant="linear", plant_model=plant,
                 sensor_delay_s=m.t_d_s, command_rate_max_rad_s=TILT_RATE_RAD_S)
    t, v = np.asarray(r.t_s), np.asarray(r.v_mps)
    tail = v[t >= t[-1] - 3.0]
    return float(np.sqrt(np.mean((step_mps - tail) ** 2))) if np.all(np.isfinite(tail)) else math.inf


def _force_state(g: Gains, step_mps: float) -> tuple[Gains, Design, float]:
    """The fastest force state of :data:`FORCE_STATE_Q` that passes :func:`stress_step` (else the slowest)."""
    for q in FORCE_STATE_Q:
        gq = dataclasses.replace(g, kalman=dataclasses.replace(g.kalman, disturbance_q=q))
        d = design(gq)
        rms = stress_step(d, step_mps)
        if rms <= STRESS_STEADY_RMS * step_mps:
            break
    return gq, d, rms


def tuned_gains(base: Gains, model: dict[str, float], mass_kg: float, name: str, step_mps: float = 3.0) -> TunedDesign:
    """The base file's tunables on the identified ``model``, designed as the module says
    (``step_mps``: the step the force state is stress-tested on, the tune's speed)."""
    try:
        g = dataclasses.replace(
            base.with_model(mass_kg=mass_kg, **model), name=name,
            description=f"identified and designed by flightctl tune from {base.name}",
            reference_model=dataclasses.replace(base.reference_model, tune=True, feedforward=True, hedge=True))
        gains_from_dict(gains_to_dict(g), name)  # the checks load_gains applies (ranges, sanity)
        g, d, stress = _force_state(g, step_mps)
    except (GainsError, DesignError) as exc:
        raise TuneDesignError(f"no design on the identified model: {exc}") from None
    notes, c0 = [f"force state disturbance_q {g.kalman.disturbance_q:g}: stress step steady RMS "
                 f"{stress:.3f} m/s at {step_mps:g} m/s (bound {STRESS_STEADY_RMS * step_mps:.3f})"], g.ismc.c
    while not d.authority.ok or d.authority.suggested_c > g.ismc.c + 1e-9:
        c = math.ceil(d.authority.suggested_c * 10.0 - 1e-9) / 10.0
        if c <= g.ismc.c:
            c = g.ismc.c + 0.1
        if c > MAX_C:
            raise TuneDesignError(f"the switching gain the envelope needs ({d.authority.suggested_c:.1f}) is beyond "
                                  f"{MAX_C:g}: lower [envelope] max_speed_mps or the payload range, or check the model")
        g = dataclasses.replace(g, ismc=dataclasses.replace(g.ismc, c=c))
        try:
            d = design(g)
        except DesignError as exc:
            raise TuneDesignError(f"no design on the identified model: {exc}") from None
    if g.ismc.c != c0:
        notes.append(f"c raised from {c0:g} to {g.ismc.c:g}: the switching authority {d.authority.authority_rad:.3f} rad "
                     f"covers what u_eq misses at {d.authority.max_speed_mps:g} m/s over "
                     f"{min(d.authority.masses_kg):g}-{max(d.authority.masses_kg):g} kg")
    notes += list(d.warnings)
    return TunedDesign(g, d, c0, tuple(notes))


class _AxisTarget:
    """One NED axis of a mission's velocity targets, as a simulation target ``r(t)``."""

    def __init__(self, mission: Mission, axis: int):
        self.mission, self.axis = mission, axis

    def __call__(self, t_s: float) -> float:
        return self.mission.target(t_s)[self.axis]


def predict(d: Design, mission: Mission, mass_kg: float | None = None) -> dict[str, np.ndarray]:
    """The identified model flying ``mission`` with the design (north and east simulated apart:
    the model is the same on both axes); ``t_s, target_vn_mps, target_ve_mps`` and the velocity
    as the vehicle reports it, ``vn_mps, ve_mps`` (eq. 5's lagged ``v_d``: what a flight record
    holds), with the true velocity as ``vn_true_mps, ve_true_mps``."""
    plant = d.gains.model if mass_kg is None else dataclasses.replace(d.gains.model, mass_kg=mass_kg)
    lag = math.exp(-d.dt_s / plant.t_d_s)
    out: dict[str, np.ndarray] = {}
    for axis, name in ((0, "vn"), (1, "ve")):
        r = simulate(d, "rmismc", _AxisTarget(mission, axis), mission.duration_s, plant="linear", plant_model=plant,
                     estimator="kalman", command_rate_max_rad_s=TILT_RATE_RAD_S)
        v = np.asarray(r.v_mps)
        v_d = np.empty_like(v)
        acc = 0.0
        for k, x in enumerate(v):  # v_d' = (v - v_d) / t_d, exactly over a tick of constant v
            v_d[k] = acc
            acc = lag * acc + (1.0 - lag) * x
        out["t_s"] = np.asarray(r.t_s)
        out[f"target_{name}_mps"] = np.asarray(r.target_mps)
        out[f"{name}_mps"] = v_d
        out[f"{name}_true_mps"] = v
    return out
