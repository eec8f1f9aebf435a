"""Reproducible retune of the PID baseline ([pid] of a gains file) on the identified model.

The PID gets the same information RM-ISMC is designed from: the gains file's identified
eq. (5) model. A grid over (kp, ki, kd) is simulated on the linear model (with the Kalman
filter, the 0.5 rad attitude limit, 50 Hz) for a 5 m/s step at both ends of the envelope's
mass range; the cost is the mean absolute tracking error over the 8 s step plus twice the
overshoot plus twice the RMS error of its last 2 s (the comparison's figures), summed over the
two masses. Nothing is tuned on PX4 itself.

    python -m flightctl.px4.pid_tune gains/px4_sih_hex.toml
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
from pathlib import Path

import numpy as np

KP = (-0.12, -0.2, -0.25, -0.3, -0.4, -0.5, -0.6)
KI = (-0.01, -0.02, -0.04, -0.06, -0.08, -0.12)
KD = (0.0, -0.02, -0.05, -0.08)


def cost(gains, kp: float, ki: float, kd: float, step_mps: float = 5.0, duration_s: float = 8.0) -> dict:
    from flightctl.design import design
    from flightctl.simulate import Target, simulate

    g = dataclasses.replace(gains, pid=dataclasses.replace(gains.pid, kp=kp, ki=ki, kd=kd))
    d = design(g)
    out = {"kp": kp, "ki": ki, "kd": kd, "cost": 0.0}
    for mass in sorted(set(g.envelope.mass_range_kg)):
        r = simulate(d, "pid", Target("step", step_mps, 0.0, 0.0), duration_s, plant="linear",
                     plant_model=dataclasses.replace(g.model, mass_kg=mass), estimator="kalman")
        v = np.asarray(r.v_mps)
        iae = float(np.mean(np.abs(step_mps - v)))
        over = float(max(0.0, np.max(v) - step_mps))
        t = np.asarray(r.t_s)
        steady = float(np.sqrt(np.mean((step_mps - v[t >= t[-1] - 2.0]) ** 2)))  # the comparison's steady RMS
        if not np.all(np.isfinite(v)) or np.max(np.abs(v)) > 3 * step_mps:
            iae, over = 1e3, 1e3
        out[f"iae_{mass:g}"] = iae
        out[f"overshoot_{mass:g}"] = over
        out[f"steady_{mass:g}"] = steady
        out["cost"] += iae + 2.0 * over + 2.0 * steady
    return out


def tune(gains) -> list[dict]:
    """Every grid point, best first."""
    rows = [cost(gains, kp, ki, kd) for kp, ki, kd in itertools.product(KP, KI, KD)]
    return sorted(rows, key=lambda r: r["cost"])


def main(argv: list[str]) -> int:
    from flightctl.gains import load_gains

    path = Path(argv[0] if argv else "gains/px4_sih_hex.toml")
    g = load_gains(path)
    rows = tune(g)
    now = cost(g, g.pid.kp, g.pid.ki, g.pid.kd)
    print(f"current [pid] kp {g.pid.kp:g} ki {g.pid.ki:g} kd {g.pid.kd:g}: cost {now['cost']:.4f} {now}")
    for r in rows[:8]:
        print(" ".join(f"{k} {v:.4g}" for k, v in r.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
