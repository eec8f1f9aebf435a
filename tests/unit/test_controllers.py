"""Per-axis control laws driven directly: the paper's step, saturation, windup, determinism."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightctl.control import SteadyStateKalman, make_controller
from flightctl.control.fast import RmIsmcAxisTick
from flightctl.control.pid import VelocityPid
from flightctl.design import design
from flightctl.metrics import step_metrics
from flightctl.simulate import Target, simulate

STEP5 = Target("step", 5.0)


def test_rmismc_paper_step(paper_design):
    r = simulate(paper_design, "rmismc", STEP5, 15.0)
    m = step_metrics(r.t_s, r.target_mps, r.v_mps, r.u_rad)
    assert m["settle_2pct_s"] <= 6.0
    assert 0.3 <= m["peak_abs_u_rad"] <= 0.45
    assert m["steady_error_mps"] < 0.01
    assert m["steady_du_sign_changes"] <= 3  # no chattering


def test_rmismc_tracks_its_reference_model(paper_design):
    r = simulate(paper_design, "rmismc", STEP5, 15.0)
    assert np.max(np.abs(r.v_ref_mps - r.v_mps)) < 0.1


@pytest.mark.parametrize("kind", ["rmismc", "pid", "lqr-ismc"])
def test_every_controller_reaches_a_negative_step(paper_design, kind):
    r = simulate(paper_design, kind, Target("step", -4.0), 20.0)
    assert r.v_mps[-1] == pytest.approx(-4.0, abs=0.1)
    assert np.max(np.abs(r.u_rad)) <= paper_design.gains.ismc.u_max_rad


def test_lqr_ismc_chatters_a_little_as_in_fig8(paper_design):
    r = simulate(paper_design, "lqr-ismc", STEP5, 15.0)
    m = step_metrics(r.t_s, r.target_mps, r.v_mps, r.u_rad)
    assert m["steady_du_sign_changes"] > 20  # sign() switching, Fig. 8b
    assert np.max(np.abs(np.diff(r.u_rad[-150:]))) < 0.05  # but only rho-sized


def _law(design, x, x_m, e_i, r, sign):
    """Eq. (20)-(23) written out, with e = sign * (X3 - X_m) and e_i = integral of sign * e_v."""
    srf, ref = design.surface, design.reference
    e_s = np.append(sign * (x[:3] - x_m), e_i)
    sigma = srf.s @ e_s
    u = -(srf.s_as @ e_s) / srf.sb + ref.k2 @ x[:3] + ref.k1 * r - srf.c / srf.sb * sigma / (abs(sigma) + srf.delta)
    return float(np.clip(u, -0.5, 0.5)), e_s[2]


@pytest.mark.parametrize("sign,converges", [(+1.0, True), (-1.0, False)])
def test_error_sign_corrected_converges_printed_diverges(paper_design, sign, converges):
    """docs/paper-corrections.md: with the printed e_X = X_m - X3 the loop runs away; X3 - X_m converges."""
    dm, ref = paper_design.discrete, paper_design.reference
    x, x_m, e_i = np.zeros(4), np.zeros(3), 0.0
    for _ in range(int(15 / dm.dt_s)):
        u, e_v = _law(paper_design, x, x_m, e_i, 5.0, sign)
        e_i += dm.dt_s * e_v
        x = dm.phi @ x + dm.gamma[:, 0] * u
        x_m = ref.phi_m @ x_m + ref.gamma_m[:, 0] * 5.0
    assert (abs(x[2] - 5.0) < 0.05) == converges


@pytest.mark.parametrize("kind", ["rmismc", "pid", "lqr-ismc"])
def test_output_limit_is_exact(paper_design, kind):
    ctl = make_controller(kind, paper_design)
    for r in (50.0, -50.0):
        cmd = ctl.step(np.zeros(4), r)
        assert abs(cmd.u_rad) == pytest.approx(paper_design.gains.ismc.u_max_rad)
        assert cmd.saturated


def test_rmismc_integral_frozen_while_saturated(paper_design):
    ctl = make_controller("rmismc", paper_design)
    ctl.reference.reset(np.array([0.0, 0.0, 30.0]))  # reference far ahead: saturated, e_v < 0
    for _ in range(50):
        cmd = ctl.step(np.zeros(4), 30.0)
        assert cmd.saturated
    assert ctl.e_i == 0.0
    ctl.reset()
    assert ctl.e_i == 0.0 and not ctl.reference.x.any()


def test_pid_integral_frozen_while_saturated_and_reset(paper_design):
    pid = make_controller("pid", paper_design)
    for _ in range(100):
        assert pid.step(np.zeros(4), 20.0).saturated
    assert pid.integral == 0.0
    pid.step(np.array([0, 0, 0.5, 0.5]), 0.0)
    assert pid.integral != 0.0
    pid.reset()
    assert pid.integral == 0.0


def test_pid_derivative_on_measurement_has_no_kick(paper_design):
    on = VelocityPid(-0.12, -0.001, -0.1, 5.0, 0.02, derivative_on_measurement=True)
    off = VelocityPid(-0.12, -0.001, -0.1, 5.0, 0.02, derivative_on_measurement=False)
    on.step(np.zeros(4), 0.0)
    off.step(np.zeros(4), 0.0)
    assert on.step(np.zeros(4), 1.0).u_rad == pytest.approx(0.12)
    assert off.step(np.zeros(4), 1.0).u_unlimited_rad == pytest.approx(0.12 + 0.1 / 0.02)  # D kick of Kd * 1/dt


def test_sign_of_the_response(paper_design):
    # faster than the reference -> pitch back (negative), slower -> forward
    for kind in ("rmismc", "pid", "lqr-ismc"):
        ctl = make_controller(kind, paper_design)
        assert ctl.step(np.array([0, 0, 2.0, 2.0]), 0.0).u_rad < 0
        ctl = make_controller(kind, paper_design)
        assert ctl.step(np.array([0, 0, -2.0, -2.0]), 0.0).u_rad > 0


def test_nan_refused_without_poisoning_state(paper_design):
    ctl = make_controller("rmismc", paper_design)
    ctl.step(np.zeros(4), 1.0)
    before = (ctl.e_i, ctl.reference.x.copy())
    with pytest.raises(ValueError):
        ctl.step(np.array([math.nan, 0, 0, 0]), 1.0)
    assert ctl.e_i == before[0] and np.array_equal(ctl.reference.x, before[1])
    fast = RmIsmcAxisTick(paper_design)
    fast.tick(0.0, 0.0, 1.0)
    snapshot = (list(fast.x), list(fast.x_m), fast.e_i)
    for bad in ((math.nan, 0.0, 1.0), (0.0, math.inf, 1.0), (0.0, 0.0, math.nan)):
        with pytest.raises(ValueError):
            fast.tick(*bad)
    assert (fast.x, fast.x_m, fast.e_i) == snapshot


def test_unknown_controller(paper_design):
    with pytest.raises(ValueError, match="unknown controller 'mpc'"):
        make_controller("mpc", paper_design)


def test_innovation_integral_removes_estimator_bias(paper_gains):
    """On the quadratic-drag plant the paper's filter settles ~0.04 m/s off (model mismatch);
    integrating the innovation as well drives the *measured* velocity to the target."""
    import dataclasses

    plain = design(paper_gains)
    fixed = design(dataclasses.replace(paper_gains, ismc=dataclasses.replace(paper_gains.ismc, integrate_innovation=True)))
    biased = simulate(plain, "rmismc", STEP5, 40.0, plant="quadratic")
    cured = simulate(fixed, "rmismc", STEP5, 40.0, plant="quadratic")
    assert abs(biased.v_mps[-1] - 5.0) > 0.03
    assert abs(cured.v_mps[-1] - 5.0) < 0.005
    m = step_metrics(cured.t_s, cured.target_mps, cured.v_mps, cured.u_rad)
    assert m["settle_2pct_s"] <= 6.0 and m["steady_du_sign_changes"] <= 3


def _reference_run(design, inputs):
    kf = SteadyStateKalman.from_design(design)
    kf.reset()
    ctl = make_controller("rmismc", design)
    out = []
    for th, v, r in inputs:
        x = kf.update(np.array([th, v]))
        cmd = ctl.step(x, r, v)
        kf.predict(cmd.u_rad)
        out.append((cmd.u_rad, cmd.sigma, *x))
    return np.array(out)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), amp=st.floats(0.1, 12.0), innovation=st.booleans())
def test_hot_path_equals_reference_to_1e12(paper_gains, seed, amp, innovation):
    import dataclasses

    paper_design = design(dataclasses.replace(paper_gains, ismc=dataclasses.replace(paper_gains.ismc,
                                                                                  integrate_innovation=innovation)))
    rng = np.random.default_rng(seed)
    n = 400
    inputs = np.column_stack([0.1 * rng.standard_normal(n), amp * rng.standard_normal(n),
                              np.repeat(amp * rng.uniform(-1, 1, n // 50), 50)]).tolist()
    ref = _reference_run(paper_design, inputs)
    fast = RmIsmcAxisTick(paper_design)
    got = []
    for th, v, r in inputs:
        u = fast.tick(th, v, r)
        got.append((u, fast.sigma, *fast.x_post))
    assert np.max(np.abs(np.array(got) - ref)) < 1e-12


def test_deterministic(paper_design):
    a = simulate(paper_design, "rmismc", STEP5, 5.0, noise_std=(0.01, 0.1), seed=3)
    b = simulate(paper_design, "rmismc", STEP5, 5.0, noise_std=(0.01, 0.1), seed=3)
    c = simulate(paper_design, "rmismc", STEP5, 5.0, noise_std=(0.01, 0.1), seed=4)
    assert np.array_equal(a.u_rad, b.u_rad) and not np.array_equal(a.u_rad, c.u_rad)
