"""The PX4 comparison's figures on synthetic flight records: the hover attitude oscillation, the sine
RMS (the sine's ticks only), the verdict's standing rule."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from flightctl.px4.compare import LABELS, _standing
from flightctl.px4.compare_metrics import dominant_frequency_hz, hover_oscillation, oscillation_amplitude, sine_rms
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


def test_standing_rule():
    assert _standing(1.0, {"pid": 1.2, "px4": math.inf}) == (True, f"best ({LABELS['pid']} 1.200)")
    holds, text = _standing(1.05, {"pid": 1.0})
    assert holds and text.startswith("5 % above")
    assert not _standing(1.2, {"pid": 1.0})[0]
    assert _standing(3.0, {"pid": math.inf, "px4": math.inf})[0]
    assert not _standing(math.inf, {"pid": 1.0})[0]
