"""The PX4 comparison's figures on synthetic flight records: the hover attitude oscillation, the sine
RMS (the sine's ticks only), the figures against SIH's truth, the verdict's standing rule."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from flightctl.px4.compare import LABELS, _standing
from flightctl.px4.compare_metrics import (against_truth, dominant_frequency_hz, hover_oscillation, oscillation_amplitude,
                                          sine_rms)
from flightctl.runtime.record import COLUMNS


def test_oscillation_amplitude_of_a_sinusoid_on_a_lean_and_a_slow_wander():
    t = np.arange(0, 10, 0.02)
    slow = 0.3 + 0.01 * t + 0.05 * np.sin(2 * np.pi * 0.08 * t)  # a lean, a drift, a slow wander
    for hz in (1.0, 2.0, 3.3):
        x = 0.05 * np.sin(2 * np.pi * hz * t) + slow
        assert oscillation_amplitude(x) == pytest.approx(0.05, rel=0.03), hz
        assert dominant_frequency_hz(x, 0.02) == pytest.approx(hz, abs=0.1)
    assert oscillation_amplitude(slow) < 0.002  # no wobble at all
    assert math.isnan(oscillation_amplitude(np.array([1.0, 2.0])))


def _record(path, t, target_e, roll, pitch, ve=None):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore", restval="")
        w.writeheader()
        for k, tk in enumerate(t):
            w.writerow({"t_s": f"{tk:.3f}", "state": "mission", "mode": "OFFBOARD", "sent": "1", "vn_mps": "0.0",
                        "ve_mps": f"{(ve[k] if ve is not None else 0.0):.6f}", "target_vn_mps": "0.0",
                        "target_ve_mps": f"{target_e[k]:.6f}", "roll_rad": f"{roll[k]:.6f}",
                        "pitch_rad": f"{pitch[k]:.6f}", "z_m": "-5", "x_m": "0", "y_m": "0"})


def test_hover_oscillation_over_the_hover_pieces_only(tmp_path):
    """Two hovers around a 5 m/s piece: the 2 Hz, 0.05 rad roll wobble of the hovers is measured
    (from 2 s into each), the large tilt of the moving piece is not."""
    t = np.arange(0, 24, 0.02)
    moving = (t >= 8) & (t < 14)
    target = np.where(moving, 5.0, 0.0)
    roll = np.where(moving, 0.4, 0.05 * np.sin(2 * np.pi * 2.0 * t))
    pitch = 0.01 * np.sin(2 * np.pi * 0.7 * t)
    path = tmp_path / "flight.csv"
    _record(path, t, target, roll, pitch)
    h = hover_oscillation(path)
    assert h["amplitude_rad"] == pytest.approx(0.05, rel=0.03) and h["roll_amplitude_rad"] == h["amplitude_rad"]
    assert h["pitch_amplitude_rad"] == pytest.approx(0.01, rel=0.1)
    assert h["freq_hz"] == pytest.approx(2.0, abs=0.15)
    assert h["seconds"] == pytest.approx((8 - 2) + (10 - 2), abs=0.1)
    assert h["band_amplitude_rad"] == pytest.approx(0.05, rel=0.05)  # 2 Hz: the dead-time band


def test_the_dead_time_band_leaves_out_a_slower_wobble(tmp_path):
    """A 1 Hz hover wobble counts in the amplitude but not in the 1.5-3 Hz band of the dead-time oscillation."""
    t = np.arange(0, 20, 0.02)
    path = tmp_path / "flight.csv"
    _record(path, t, np.zeros_like(t), 0.05 * np.sin(2 * np.pi * 1.0 * t), 0.0 * t)
    h = hover_oscillation(path)
    assert h["amplitude_rad"] == pytest.approx(0.05, rel=0.03)
    assert h["band_amplitude_rad"] < 0.3 * 0.05


def test_sine_rms_leaves_out_the_step_edges(tmp_path):
    """A 5 m/s step and a sine flown perfectly: the sine's RMS is 0; counting the step's edge tick
    (the old rule) would have made it 5 / sqrt(n)."""
    t = np.arange(0, 30, 0.02)
    target = np.where((t >= 2) & (t < 8), 5.0, 0.0) + np.where(t >= 10, 2.0 * np.sin(2 * np.pi * (t - 10) / 12), 0.0)
    ve = np.concatenate(([0.0], target[:-1]))  # follows one tick late: 5 m/s of error on the step's edge
    ve[t >= 10] = target[t >= 10]
    path = tmp_path / "flight.csv"
    _record(path, t, target, np.zeros_like(t), np.zeros_like(t), ve)
    assert sine_rms(path) == pytest.approx(0.0, abs=1e-6)


def test_the_estimate_floor_is_the_estimators_error_over_the_steady_windows():
    """A vehicle whose true velocity settles on its target (5 m/s east for 8 s, then 6 s of hover) while
    its estimate is off the truth by 0.1 m/s north and a 0.05 m/s, 1 Hz wobble east: on the truth its
    steady RMS is ~0; a vehicle exactly on target would show sqrt(0.1^2 + 0.05^2 / 2) on the estimate in
    every piece (the floor), and so does the estimator's error over the mission."""
    t = np.arange(0, 14, 0.02)
    target_e = np.where(t < 8, 5.0, 0.0)
    true_e = np.zeros_like(t)
    for k in range(1, t.size):  # a 0.3 s lag onto the target
        true_e[k] = true_e[k - 1] + 0.02 / 0.3 * (target_e[k - 1] - true_e[k - 1])
    err_n, err_e = 0.1 * np.ones_like(t), 0.05 * np.sin(2 * np.pi * 1.0 * t)
    boot_s = 20.0  # the record's vehicle clock is PX4's boot time, the truth's too
    d = {"t_s": t, "vehicle_time_s": boot_s + t, "vn_mps": err_n, "ve_mps": true_e + err_e,
         "target_vn_mps": np.zeros_like(t), "target_ve_mps": target_e}
    fine = np.arange(0, 14, 0.004)  # the ULog's truth at its own rate
    out = against_truth(d, boot_s + fine, np.zeros_like(fine), np.interp(fine, t, true_e))
    want = math.sqrt(0.1 ** 2 + 0.05 ** 2 / 2)
    assert len(out["floor_steps"]) == len(out["true_steps"]) == 2
    for floor, true in zip(out["floor_steps"], out["true_steps"]):
        assert floor["steady_rms_mps"] == pytest.approx(want, rel=0.02)
        assert true["steady_rms_mps"] < 0.01
    assert out["ekf_error_rms_mps"] == pytest.approx(want, rel=0.05)  # the step edges' interpolation adds a little
    # a log that ended first: the pieces past its end have no truth (NaN), not the last value held
    short = against_truth(d, boot_s + fine[fine < 7], np.zeros(int(np.sum(fine < 7))), np.interp(fine[fine < 7], t, true_e))
    assert math.isnan(short["floor_steps"][1]["steady_rms_mps"]) and math.isnan(short["true_steps"][0]["steady_rms_mps"])


def test_standing_rule():
    assert _standing(1.0, {"pid": 1.2, "px4": math.inf}) == (True, f"best ({LABELS['pid']} 1.200)")
    holds, text = _standing(1.05, {"pid": 1.0})
    assert holds and text.startswith("5 % above")
    assert not _standing(1.2, {"pid": 1.0})[0]
    assert _standing(3.0, {"pid": math.inf, "px4": math.inf})[0]
    assert not _standing(math.inf, {"pid": 1.0})[0]


def test_a_flight_that_never_reached_the_mission_summarises_as_not_flown(tmp_path):
    """PX4 landed blind during take-off (its SIH sensors timed out on a starved machine): the
    record has no mission tick, and every figure is NaN instead of a crash."""
    from flightctl.px4.compare_metrics import skipped_periods, summarize

    path = tmp_path / "flight.csv"
    _record(path, [], [], [], [])
    with open(path, "a", newline="") as f:  # take-off ticks only
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore", restval="")
        for k in range(50):
            w.writerow({"t_s": f"{k * 0.02:.3f}", "state": "takeoff", "mode": "AUTO.TAKEOFF", "sent": "0"})
    assert math.isnan(sine_rms(path)) and math.isnan(skipped_periods(path))
    s = summarize({"exit_code": 4, "exit_reason": "timed out waiting for takeoff", "metrics": {"ticks": 0}}, path)
    assert s["exit_code"] == 4 and s["not_flown"] == []
    assert all(math.isnan(s[k]) for k in ("t90_s", "steady_rms_mps", "sine_rms_mps", "hover_osc_rad"))


def test_compare_flies_again_on_a_fresh_px4_only_when_px4_did_not_let_the_flight_start(tmp_path, monkeypatch):
    from flightctl.exits import ExitCode
    from flightctl.px4 import compare

    outcomes = {"rmismc": [ExitCode.NOT_FLOWN, ExitCode.OK], "pid": [ExitCode.NOT_FLOWN, ExitCode.NOT_FLOWN],
                "px4": [ExitCode.FAILSAFE]}
    flown = []

    def fake_fly(spec, controller, mass_kg, out, console=None):
        out.mkdir(parents=True)
        (out / "flight.csv").write_text("t_s\n")
        code = outcomes[controller].pop(0)
        flown.append(controller)
        return {"exit_code": int(code), "exit_reason": f"{controller} {code.name}", "metrics": {}}

    monkeypatch.setattr(compare, "_fly_on_fresh_px4", fake_fly)
    spec = compare.CompareSpec(out_dir=tmp_path, gains=tmp_path / "g.toml", mission={"name": "m"})
    said = []
    first = compare.fly_one(spec, "rmismc", 1.0, progress=said.append)
    assert first["exit_code"] == ExitCode.OK and len(first["not_flown"]) == 1
    assert (tmp_path / "m1kg" / "rmismc-not-flown-1" / "flight.csv").exists()
    assert (tmp_path / "m1kg" / "rmismc" / "run.json").exists() and len(said) == 1
    # at most one retry: a PX4 that refuses twice is reported as not flown
    assert compare.fly_one(spec, "pid", 1.0)["exit_code"] == ExitCode.NOT_FLOWN
    # a flight that started and then failed is a result, never flown again
    assert compare.fly_one(spec, "px4", 1.0)["not_flown"] == []
    assert flown == ["rmismc", "rmismc", "pid", "pid", "px4"]
