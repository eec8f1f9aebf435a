"""``flightctl fly`` end to end against the SITL over real UDP (lockstep, faster than real time)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightctl.builtin_missions import builtin_path
from flightctl.design import design
from flightctl.gains import load_gains

from .conftest import SITL_GAINS, read_record

pytestmark = pytest.mark.sitl

STEPS = builtin_path("steps")  # 5 m/s north, east, diagonal, each followed by a hold


def _reference_settle_s() -> float:
    """Time for the reference model's velocity to come within 2 % of a step."""
    ref = design(load_gains(SITL_GAINS)).reference
    x, t = np.zeros(3), 0.0
    last_out = 0.0
    for k in range(1000):
        x = ref.phi_m @ x + ref.gamma_m[:, 0]
        if abs(x[2] - 1.0) > 0.02:
            last_out = (k + 1) * 0.02
    return last_out


def _segments(rows):
    mission = [r for r in rows if r["state"] == "mission" and isinstance(r["vn_mps"], float)]
    t0 = mission[0]["t_s"]
    return mission, t0


def _check_step(mission, t0, start_s, end_s, target, settle_limit_s):
    seg = [r for r in mission if start_s <= r["t_s"] - t0 < end_s]
    t = np.array([r["t_s"] - t0 - start_s for r in seg])
    vn = np.array([r["vn_mps"] for r in seg])
    ve = np.array([r["ve_mps"] for r in seg])
    err = np.hypot(vn - target[0], ve - target[1])
    reached = float(t[np.argmax(err < 0.1)]) if np.any(err < 0.1) else math.inf
    steady = err[t > (end_s - start_s) - 2.0]
    return reached, float(np.mean(steady))


@pytest.mark.parametrize("controller", ["rmismc", "pid"])
def test_steps_on_each_axis_and_diagonal(sitl_factory, fly, tmp_path, controller):
    sitl = sitl_factory()
    f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--mission", str(STEPS), "--controller", controller)
    assert f.wait(180) == 0, f.stderr[-3000:]
    rows = read_record(tmp_path / "run" / "flight.csv")
    assert (tmp_path / "run" / "flight.tlog").stat().st_size > 10_000
    mission_rows, t0 = _segments(rows)
    settle = _reference_settle_s()
    results = {}
    for name, start, end, target in (("north", 0, 8, (5, 0)), ("east", 14, 22, (0, 5)),
                                     ("diagonal", 28, 36, (3.5355, 3.5355)), ("hold", 36, 44, (0, 0))):
        reached, steady = _check_step(mission_rows, t0, start, end, target, settle + 1.0)
        results[name] = (reached, steady)
    print(f"{controller}: reference settles in {settle:.2f} s; (reached within 0.1 m/s after s, steady error m/s) {results}")
    alt = np.array([-r["z_m"] for r in mission_rows])
    assert np.max(np.abs(alt - alt[0])) < 1.5
    if controller == "rmismc":
        for name, (reached, steady) in results.items():
            assert steady < 0.1, (name, steady)
            if name != "hold":
                assert reached <= settle + 1.0, (name, reached)
    # the vehicle landed and disarmed at the end, flown in lockstep to the last row: after the
    # hand-back flightctl answers each batch with a TIMESYNC (no setpoint), never leaving the
    # SITL to wait out its lockstep timeout (3 s of wall time per flight before)
    assert rows[-1]["state"] == "done"
    after = np.array([r["vehicle_time_s"] for r in rows if r["state"] in ("handing-back", "landing", "done")])
    assert after.size > 100 and np.allclose(np.diff(after), 0.02, atol=1e-3), np.diff(after).max()
    assert f.summary["exit_reason"] == "mission complete"
