"""Pure preparation: quaternions, resampling, heading frame, windows."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightctl.ident.signals import (
    axis_attitude_rad,
    clean_time_us,
    heading_frame_velocity_mps,
    quat_to_euler_rad,
    resample_hold,
    resample_linear,
    split_windows,
    true_runs,
)


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-3.1, 3.1), st.floats(0.5, 2.0)
)
def test_quaternion_round_trip(roll, pitch, yaw, scale):
    q = euler_to_quat(roll, pitch, yaw)[None, :] * scale  # the reader normalises
    r, p, y = quat_to_euler_rad(q)
    assert np.allclose([r[0], p[0], y[0]], [roll, pitch, yaw], atol=1e-9)


def test_zero_quaternion_is_nan_not_level():
    r, p, y = quat_to_euler_rad(np.zeros((1, 4)))
    assert np.isnan(r[0]) and np.isnan(p[0]) and np.isnan(y[0])


def test_nose_down_pitch_is_positive_forward_theta():
    # PX4: nose down = negative pitch, accelerates forward; the paper's theta must be positive
    assert axis_attitude_rad("x", np.array([0.0]), np.array([-0.1]))[0] == 0.1
    assert axis_attitude_rad("y", np.array([0.1]), np.array([0.0]))[0] == 0.1


def test_heading_frame_rotation():
    # flying east with the nose east: all forward; nose north: all to the right
    fwd, right = heading_frame_velocity_mps(np.array([0.0, 0.0]), np.array([3.0, 3.0]), np.array([np.pi / 2, 0.0]))
    assert np.allclose(fwd, [3.0, 0.0]) and np.allclose(right, [0.0, 3.0])


def test_resample_linear_marks_gaps_and_ends():
    t = np.array([0.0, 0.1, 0.2, 1.5, 1.6])
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    grid = np.array([-0.1, 0.05, 0.2, 1.0, 1.55, 1.7])
    out = resample_linear(t, x, grid, max_gap_s=0.5)
    assert np.isnan(out[0]) and np.isnan(out[3]) and np.isnan(out[5])
    assert np.isclose(out[1], 0.5) and np.isclose(out[2], 2.0) and np.isclose(out[4], 3.5)


def test_resample_hold_and_time_cleaning():
    assert list(resample_hold(np.array([1.0, 2.0]), np.array([1.0, 0.0]), np.array([0.5, 1.0, 1.9, 2.5]), before=7.0)) == [7.0, 1.0, 1.0, 0.0]
    assert list(clean_time_us(np.array([5, 3, 3, 0, 9]))) == [1, 0, 4]


def test_windows_trim_split_and_drop_short():
    mask = np.zeros(3000, dtype=bool)
    mask[100:2600] = True  # 50 s at 50 Hz
    mask[2700:2800] = True  # 2 s: too short after trimming
    w = split_windows(mask, np.arange(3000.0), 50.0, min_len_s=3.0, max_len_s=20.0, trim_s=1.0)
    assert [(x.i0, x.i1) for x in w] == [(150, 950), (950, 1750), (1750, 2550)]
    assert true_runs(np.array([0, 1, 1, 0, 1], dtype=bool)) == [(1, 3), (4, 5)]
