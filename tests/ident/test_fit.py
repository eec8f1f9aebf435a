"""Pure fitting on simulated eq. (5) data: recovery, intervals, properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightctl.ident.fit import (
    fit_attitude,
    fit_quality,
    fit_velocity,
    simulate_attitude_rad,
    simulate_eq5,
    simulate_velocity_mps,
)

from .conftest import excitation_rad, simulate_axis

DT = 0.02


def _split(x: np.ndarray, parts: int) -> list[np.ndarray]:
    return list(np.array_split(x, parts))


def test_cascade_simulators_match_the_4_state_model():
    rng = np.random.default_rng(1)
    u = excitation_rad(2000, DT, rng)
    x = simulate_eq5(u, DT, 0.93, 0.27, 0.8, 0.2, 9.81, x0=(0.01, 0.0, 0.5, 0.4))
    theta = simulate_attitude_rad(u, 0.01, DT, 0.93, 0.27)
    assert np.max(np.abs(theta - x[:, 0])) < 1e-12  # ZOH setpoint: exact
    # eq. (5) has a(0) = g theta(0) - D v(0) for this start; FOH of theta: O(dt^2) error only
    v, v_d = simulate_velocity_mps(x[:, 0], 0.5, 0.4, DT, 0.8, 0.2, 9.81)
    x0 = (0.01, 9.81 * 0.01 - 0.8 * 0.5, 0.5, 0.4)
    x = simulate_eq5(u, DT, 0.93, 0.27, 0.8, 0.2, 9.81, x0=x0)
    v, v_d = simulate_velocity_mps(x[:, 0], 0.5, 0.4, DT, 0.8, 0.2, 9.81)
    assert np.max(np.abs(v_d - x[:, 3])) < 5e-4 * np.max(np.abs(x[:, 3]))


def test_recovers_paper_model_from_noisy_data():
    rng = np.random.default_rng(2)
    n = 6000  # 120 s
    u = excitation_rad(n, DT, rng)
    theta, v_d = simulate_axis(u, DT, 0.93, 0.27, 0.6, 0.2)
    theta_m = theta + rng.normal(0, 0.002, n)
    v_m = v_d + rng.normal(0, 0.03, n)
    att = fit_attitude(_split(u, 6), _split(theta_m, 6), DT)
    assert att.k_att == pytest.approx(0.93, rel=0.02)
    assert att.t_att_s == pytest.approx(0.27, rel=0.03)
    assert att.quality.r2 > 0.99
    # the interval is honest: it covers the truth and is not absurdly wide
    assert abs(att.k_att - 0.93) < att.k_att_ci95 * 3 and att.k_att_ci95 < 0.05
    vel = fit_velocity(_split(theta_m, 6), _split(v_m, 6), DT, 9.81, 5.96)
    assert vel.drag_per_s == pytest.approx(0.6, rel=0.03)
    assert vel.t_d_s == pytest.approx(0.2, rel=0.05)
    assert vel.c_v == pytest.approx(0.6 * 5.96 / 2, rel=0.03)
    assert vel.quality.r2 > 0.98
    assert abs(vel.drag_per_s - 0.6) < 3 * vel.drag_ci95_per_s


def test_delay_variant_finds_a_pure_delay():
    rng = np.random.default_rng(3)
    u = excitation_rad(3000, DT, rng)
    delayed = np.r_[np.full(4, u[0]), u[:-4]]  # 0.08 s dead time
    theta = simulate_attitude_rad(delayed, 0.0, DT, 1.0, 0.15)
    fit = fit_attitude([u], [theta], DT, with_delay=True)
    assert fit.delay_s == pytest.approx(0.08, abs=0.005)
    assert fit.t_att_s == pytest.approx(0.15, rel=0.03)
    # without the delay term the lag moves into T (about T + tau)
    plain = fit_attitude([u], [theta], DT)
    assert 0.18 < plain.t_att_s < 0.26


def test_attitude_offset_between_windows_is_absorbed_by_bias():
    rng = np.random.default_rng(4)
    u = excitation_rad(4000, DT, rng)
    theta, _ = simulate_axis(u, DT, 1.0, 0.2, 0.5, 0.1)
    # a 1.5 deg trim offset: the vehicle flies level with theta = 1.5 deg
    bias = np.radians(1.5)
    x = simulate_eq5(u, DT, 1.0, 0.2, 0.5, 0.1, 9.81)
    _, v_d = simulate_velocity_mps(x[:, 0], 0.0, 0.0, DT, 0.5, 0.1, 9.81, bias_rad=bias)
    vel = fit_velocity(_split(x[:, 0], 2), _split(v_d, 2), DT, 9.81, 2.0)
    assert vel.drag_per_s == pytest.approx(0.5, rel=0.01)
    assert np.allclose(vel.bias_rad, bias, atol=np.radians(0.05))


def test_fit_quality_definitions():
    q = fit_quality([np.array([0.0, 2.0]), np.array([5.0, 7.0])], [np.array([0.0, 2.0]), np.array([5.0, 6.0])])
    assert q.n_samples == 4
    assert q.rmse == pytest.approx(0.5)
    assert q.r2 == pytest.approx(1 - 1 / 4)  # SS_tot about each window's mean
    assert q.nrmse == pytest.approx(np.sqrt(1 / 4))


@settings(max_examples=12, deadline=None)
@given(
    k=st.floats(0.6, 1.4),
    t=st.floats(0.08, 0.6),
    drag=st.floats(0.05, 1.5),
    t_d=st.floats(0.05, 0.5),
    seed=st.integers(0, 2**16),
)
def test_noiseless_fit_recovers_parameters(k, t, drag, t_d, seed):
    rng = np.random.default_rng(seed)
    u = excitation_rad(2500, DT, rng)  # 50 s
    theta, v_d = simulate_axis(u, DT, k, t, drag, t_d)
    att = fit_attitude(_split(u, 2), _split(theta, 2), DT)
    assert att.k_att == pytest.approx(k, rel=1e-3)
    assert att.t_att_s == pytest.approx(t, rel=1e-3)
    vel = fit_velocity(_split(theta, 2), _split(v_d, 2), DT, 9.81, 1.0)
    assert vel.drag_per_s == pytest.approx(drag, rel=0.02, abs=0.005)
    assert vel.t_d_s == pytest.approx(t_d, rel=0.02, abs=0.002)
