"""The hover motion on PX4 SIH is the velocity loop following EKF2's velocity error.

``tests/data/px4_sih_ekf_velocity_error.csv`` is that error, recorded: EKF2's velocity minus SIH's
simulated truth (both in the flight's ULog) while PX4's own loop hovered. Fed to the linear hover
loop (:func:`flightctl.simulate.hover_noise_response`) it gives the hover oscillation ``compare --px4``
flew with the file's earlier filter (velocity variance 0.02 (m/s)^2: 0.032 rad on the east axis; flown
0.035-0.036, three flights). A filter that trusts the velocity less follows less of the error (1.0: flown
0.012-0.016 rad; 3.0: 0.013), but the velocity it sees wanders more, and the model's drag, which the
filter then leans on, is wrong by the payload's +81.5 % at one end of the envelope: with 1.0 kg's drag
the stop after a 5 m/s step at 1.815 kg overshoots by most of a metre per second (flown: 0.79 with 1.0,
0.87-1.02 with 3.0). The shipped file takes 1.0 with the drag of the envelope's middle (1.5 kg).
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from flightctl.design import design, hover_variant
from flightctl.gains import load_gains
from flightctl.simulate import hover_noise_response, simulate

from .test_beyond_paper import _StepAndBack, px4_like_plant

REPO = Path(__file__).resolve().parents[2]
ERROR_CSV = REPO / "tests" / "data" / "px4_sih_ekf_velocity_error.csv"


@pytest.fixture(scope="module")
def ekf_error():
    with ERROR_CSV.open(newline="") as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    t = np.array([float(r["t_s"]) for r in rows])
    assert t.size == 1800 and np.allclose(np.diff(t), 0.02)
    return {"north": np.array([float(r["vn_error_mps"]) for r in rows]),
            "east": np.array([float(r["ve_error_mps"]) for r in rows])}


@pytest.fixture(scope="module")
def shipped():
    return load_gains(REPO / "gains" / "px4_sih_hex.toml")


def _with_velocity_variance(gains, r_v):
    return dataclasses.replace(gains, kalman=dataclasses.replace(gains.kalman, r=(gains.kalman.r[0], r_v)))


IDENTIFIED_C_V = 0.5096  # px4_sih_hex's drag as identified at 1.0 kg (the file's header)


@pytest.fixture(scope="module")
def before(shipped):
    """The file before the hover work: the identified drag, velocity variance 0.02."""
    return _with_velocity_variance(shipped, 0.02).with_model(c_v=IDENTIFIED_C_V)


def test_the_recorded_error_is_slow_and_large(ekf_error):
    """0.1-0.3 m/s RMS, nearly all of it below 0.3 Hz, and still a few hundredths of a m/s in the
    0.3-1 Hz band the hover figure measures (the loop's crossover is there)."""
    for axis, e in ekf_error.items():
        e = e - e.mean()
        power = np.abs(np.fft.rfft(e)) ** 2
        f = np.fft.rfftfreq(e.size, 0.02)
        band_rms = e.std() * np.sqrt(power[(f > 0.3) & (f < 1.0)].sum() / power[1:].sum())
        assert 0.1 < e.std() < 0.35 and 0.01 < band_rms < 0.08, (axis, e.std(), band_rms)


def test_the_earlier_design_on_the_recorded_error_flies_the_measured_hover_motion(ekf_error, before, shipped):
    east = hover_noise_response(design(before), ekf_error["east"])
    north = hover_noise_response(design(before), ekf_error["north"])
    print(f"earlier px4_sih_hex on EKF2's error: east {east}, north {north}")
    # compare --px4's hover oscillation with that file: 0.031-0.036 rad (east: the larger axis)
    assert 0.025 < east["osc_rad"] < 0.045, east
    assert north["osc_rad"] < east["osc_rad"], (north, east)
    # the vehicle follows the error: its true velocity wanders more than the estimate it holds still
    assert east["true_rms_mps"] > 3 * east["measured_rms_mps"], east
    # the fifth session's fix, velocity variance 1.0 on the envelope's drag, on the vehicle's own drag
    # (the plant: 1.0 kg): less than half the motion (flown 0.012-0.016 rad), at a third more wander
    # seen. The shipped file flies steps with 0.02 again and holds with hover_r_v (the next test).
    fifth = hover_noise_response(design(_with_velocity_variance(shipped, 1.0)), ekf_error["east"],
                                 plant_model=before.model)
    print(f"velocity variance 1.0: {fifth}")
    assert fifth["osc_rad"] < 0.5 * east["osc_rad"] and fifth["measured_rms_mps"] < 1.4 * east["measured_rms_mps"], fifth


def test_in_a_hold_the_shipped_file_s_hover_filter_halves_the_motion_again(ekf_error, before, shipped):
    """``[kalman] hover_r_v``: what the runtime flies once a zero target has been held
    (flightctl/runtime/design_schedule.py). On the recorded error and the vehicle's own drag, the
    motion falls below 0.01 rad (replayed with the motion filter at velocity variance 1.0: 0.0155 ->
    0.0082 on the east axis; flown on PX4 SIH 0.015-0.016 -> 0.008-0.010 rad, PX4's own loop 0.010;
    the shipped motion filter, 0.02 since 2026-12-24, trusts EKF2 more in steps and stops, so the
    hold filter's share is larger: flown 0.008-0.0096 rad)."""
    d = design(shipped)
    hover = hover_variant(d)
    assert hover is not None and hover.gains.kalman.r == (shipped.kalman.r[0], shipped.kalman.hover_r_v)
    for axis, e in ekf_error.items():
        flown = hover_noise_response(d, e, plant_model=before.model)
        held = hover_noise_response(hover, e, plant_model=before.model)
        print(axis, "shipped", flown, "hover filter", held)
        assert held["osc_rad"] < 0.65 * flown["osc_rad"] and held["osc_rad"] < 0.01, (axis, flown, held)


def test_less_trust_in_the_velocity_less_hover_motion_more_wander_seen(ekf_error, before):
    """One knob, one front: the motion falls monotonically and the wander the loop sees rises."""
    runs = [hover_noise_response(design(_with_velocity_variance(before, r_v)), ekf_error["east"])
            for r_v in (0.02, 0.1, 0.3, 1.0, 3.0)]
    osc = [r["osc_rad"] for r in runs]
    seen = [r["measured_rms_mps"] for r in runs]
    print("osc", np.round(osc, 4), "seen", np.round(seen, 4))
    assert all(a > b for a, b in zip(osc, osc[1:])), osc
    assert all(a < b for a, b in zip(seen, seen[1:])), seen
    assert osc[-1] < 0.4 * osc[0] and seen[-1] < 1.6 * seen[0]


def test_leaning_on_the_model_needs_the_drag_of_the_envelope_s_middle(before, shipped):
    """The PX4-like plant (tests/unit/test_beyond_paper.py, SIH's 1 N/(m/s) on the vehicle's mass), a
    5 m/s step and back at 1.0 and 1.815 kg: the earlier file stops cleanly at both masses; its drag with
    the fifth session's variance (1.0: a filter leaning on the model) overshoots the heavier vehicle's
    stop by most of a metre per second (it has 0.55x the drag per kg the model has); the shipped file,
    with the middle's drag, stays within 0.2 m/s at both ends (flown: 0.18-0.31 m/s)."""
    def overshoot(gains, mass):
        r = simulate(design(gains), "rmismc", _StepAndBack(), 16.0, **px4_like_plant(before, mass))
        on, off = (r.t_s >= 1) & (r.t_s < 9), r.t_s >= 9
        return float(max(r.v_mps[on].max() - 5.0, -r.v_mps[off].min(), 0.0))

    one_end = _with_velocity_variance(before, 1.0)
    figures = {name: [overshoot(g, m) for m in (1.0, 1.815)]
               for name, g in (("before", before), ("one end", one_end), ("shipped", shipped))}
    print({k: [round(v, 3) for v in vs] for k, vs in figures.items()})
    assert max(figures["before"]) < 0.15
    assert figures["one end"][1] > 0.5
    assert max(figures["shipped"]) < 0.2


def test_no_design_of_the_family_holds_the_estimate_within_0_05_on_ekf2_s_error(ekf_error, shipped):
    """The issue's steady RMS target (0.05 m/s on the estimate) against what EKF2's recorded error alone
    leaves in a hover, over the knobs of the structure: the filter's velocity and force variances, the
    boundary layer and the surface's integral weight (24 designs around the shipped file; a 270-design
    grid, with the velocity weight too, gave at least 0.064, and at least 0.099 within PX4's own hover
    motion; filters that trust EKF2 100x more than the shipped one approach 0.058, at five times PX4's
    hover motion). Every one leaves more than 0.05 on the estimate (both axes), and the ones whose hover
    motion is within PX4's own (0.0085-0.0115 rad flown) about twice it: holding the estimate tighter is
    tilting the vehicle after the estimator's error (docs/design.md, "The steady RMS floor")."""
    s0 = np.array(shipped.ismc.s)
    results = []
    for r_v in (0.005, 0.1, 3.0, 30.0):
        for force_q in (0.001, 0.1):
            for delta, integral_weight in ((0.2, 1.0), (1.0, 0.5), (0.2, 2.0)):
                s = s0.copy()
                s[3] *= integral_weight
                g = dataclasses.replace(
                    shipped, kalman=dataclasses.replace(shipped.kalman, r=(shipped.kalman.r[0], r_v), disturbance_q=force_q),
                    ismc=dataclasses.replace(shipped.ismc, delta=delta, s=tuple(s)))
                d = design(g)
                runs = [hover_noise_response(d, e) for e in ekf_error.values()]
                seen = float(np.hypot(*(r["measured_rms_mps"] for r in runs)))
                results.append((seen, max(r["osc_rad"] for r in runs), r_v, force_q, delta, integral_weight))
    results.sort()
    for row in results[:4]:
        print("seen %.3f m/s, hover %.4f rad: velocity variance %g, force %g, delta %g, integral x%g" % row)
    assert results[0][0] > 0.055, results[0]
    calm = [r for r in results if r[1] <= 0.0115]
    assert calm and min(r[0] for r in calm) > 0.09, calm[:3]
