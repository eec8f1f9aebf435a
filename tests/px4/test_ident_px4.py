"""The paper's pipeline on the real PX4: excitation flight -> the ULog PX4 wrote -> `flightctl identify`
-> design (the authority check on the paper's c) -> the 5 m/s step test flown with the designed gains.

One PX4 start for both flights (flightctl takes off again after PX4 disarmed), its simulated battery
held full (``SIM_BAT_MIN_PCT`` 100): PX4's battery simulator drains to 50 % over the first 30 s armed
and jumps back to full at the disarm, and once (fresh-clone CI, 2026-12-24) PX4 then reported
"Preflight Fail: Battery unhealthy" for the whole minute flightctl asked it to arm for the second
flight (exit 4, arming refused). A battery that never changes keeps the test on what it is about.
"""

from __future__ import annotations

import re

from flightctl.px4 import missions, pipeline
from flightctl.run_metrics import flight_metrics

from .conftest import GAINS, fly_to_the_end

PAPER_C = 1.6  # the paper's switching gain
PARAMS = {"SIM_BAT_MIN_PCT": 100}


def test_identify_px4_ulog_design_and_fly(px4_factory, fly, tmp_path):
    px4 = px4_factory(params=PARAMS)
    # base tunables: the vehicle's gains file (its law: feed-forward, hedged, tuned reference) with the
    # paper's c; the paper's law with the fitted dead time flew the steps at the edge of the bounds
    # (fresh-clone CI: t90 4.4-4.8 s, altitude 0.502 m), the vehicle's law is what it flies
    text = re.sub(r"(?m)^c\s*=.*$", f"c = {PAPER_C}", GAINS.read_text(encoding="utf-8"), count=1)
    base = tmp_path / "base.toml"
    base.write_text(text)

    ulog, summary = pipeline.fly_excitation(px4, tmp_path, base)
    assert ulog.stat().st_size > 1_000_000
    designed = tmp_path / "designed.toml"
    doc = pipeline.identify(ulog, base, designed, mass_kg=1.0, plot=tmp_path / "ident.png")
    model = doc["model"]
    print("identified on PX4 SIH:", {k: round(v, 4) for k, v in model.items()})
    for ax in doc["axes"]:
        a, v = ax["attitude"], ax["velocity"]
        print(f"axis {ax['axis']}: K {a['k_att']:.3f} T {a['t_att_s']:.3f} s R2 {a['quality']['r2']:.3f};"
              f" delay fit tau {ax['attitude_with_delay']['delay_s']:.3f} s; drag {v['drag_per_s']:.3f} 1/s"
              f" R2 {v['quality']['r2']:.3f}")
        assert a["quality"]["r2"] > 0.85
        assert 0.85 < a["k_att"] < 1.25 and 0.15 < a["t_att_s"] < 0.45
        assert v is not None and v["quality"]["r2"] > 0.8
        # SIH: linear drag 1.0 N/(m/s) on 1.0 kg
        assert 0.75 < v["drag_per_s"] < 1.3
    assert (tmp_path / "ident.png").stat().st_size > 10_000

    design = pipeline.raise_c_for_authority(designed)
    print("design:", design)
    # the feed-forward law supplies the drag's attitude itself: nothing for the switching term to
    # make up at either mass, so the paper's c holds and is kept
    assert max(abs(m) for m in design["u_eq_miss_rad"]) < 1e-6
    assert design["ok_before"] and design["ok_after"] and design["c_after"] == PAPER_C

    # the step test on the same PX4 with the designed gains
    mission = missions.write({"name": "steps", "segment": missions.STEPS["segment"][:3] + [
        {"kind": "hold", "duration_s": 4.0}]}, tmp_path / "steps.toml")
    on_px4 = iter([px4])  # then, if PX4 took the take-off, a fresh one
    _, flight, code = fly_to_the_end(lambda: next(on_px4, None) or px4_factory(params=PARAMS), fly, tmp_path / "rec",
                                     "--mission", str(mission), gains=designed, timeout_s=150)
    assert code == 0, flight.stderr[-2000:]
    m = flight_metrics(flight.record / "flight.csv")
    north, east = m["steps"][0], m["steps"][2]
    print("designed gains on PX4:", [(s["target_ned_mps"], round(s["t90_s"], 2), round(s["steady_rms_mps"], 3))
                                     for s in m["steps"]])
    for step in (north, east):
        assert step["step_mps"] > 4.5 and step["t90_s"] < 5.0, step
        assert step["steady_rms_mps"] < 0.3, step
    # the altitude bound of the other PX4 step flights (tests/px4/test_fly_px4.py: 10 runs 0.22-0.47 m,
    # bound 0.7); these designed gains flew 0.50-0.54 m (the fast steps lean hardest at their start)
    assert m["altitude_max_dev_m"] < 0.7
