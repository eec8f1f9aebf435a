"""Beyond the paper: the reference tuned from the limits, the feed-forward law and hedging, the
attitude dead time (filter prediction and the law's predictor), the force state of the filter.

Every option is off in the paper's file; these tests switch them on one at a time and check
numbers: the tuned reference's demand against the limit, t90 with and without the feed-forward,
the predictor against a delayed plant, the linearised closed loop with and without the dead time
in the design, and the filter's estimate of the force a mass change leaves unexplained.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from flightctl.control import SteadyStateKalman, make_controller
from flightctl.control.fast import RmIsmcAxisTick
from flightctl.design import (DesignError, dare_doubling, design, feedforward_law, reference_demand, scaled_k_m,
                              tune_reference)
from flightctl.gains import GainsError, gains_from_dict, gains_to_dict, load_gains
from flightctl.metrics import step_metrics
from flightctl.model import delayed_input, input_invariant, split_delay, velocity_model, zoh
from flightctl.simulate import Target, linearised_closed_loop, simulate

REPO = Path(__file__).resolve().parents[2]
PX4 = REPO / "gains" / "px4_sih_hex.toml"


def _ref(g, **kw):
    return dataclasses.replace(g, reference_model=dataclasses.replace(g.reference_model, **kw))


@pytest.fixture(scope="module")
def px4_gains():
    return load_gains(PX4)


@pytest.fixture(scope="module")
def sih_like(paper_gains):
    """The paper's tunables on an SIH-like airframe: K 1.0, T 0.15 s, 1 N/(m/s) per kg of drag, 0.6 rad."""
    g = paper_gains.with_model(k_att=1.0, t_att_s=0.15, mass_kg=1.0, c_v=0.5, t_d_s=0.01)
    return dataclasses.replace(g, ismc=dataclasses.replace(g.ismc, c=4.0, u_max_rad=0.6),
                               envelope=dataclasses.replace(g.envelope, max_speed_mps=5.0, mass_range_kg=(1.0, 1.815)))


# ------------------------------------------------------------------------------------- options


def test_new_options_default_to_the_paper(paper_gains, tmp_path):
    """A file without the new fields loads with the paper's behaviour; unknown fields stay refused."""
    assert paper_gains.model.t_delay_s == 0.0
    rm = paper_gains.reference_model
    assert (rm.tune, rm.feedforward, rm.hedge) == (False, False, False)
    d = design(paper_gains)
    assert d.tuning is None and not d.law.feedforward and not d.law.hedge and d.delay.ticks == 0
    assert d.law.ff_r == d.reference.k1 and np.array_equal(d.law.state_gain, d.reference.k2)
    doc = gains_to_dict(paper_gains)
    doc["reference_model"]["tune_fast"] = True
    with pytest.raises(GainsError, match=r"\[reference_model\] tune_fast is not a known field"):
        gains_from_dict(doc, "x.toml")
    doc = gains_to_dict(paper_gains)
    doc["model"]["t_delay_s"] = 2.0
    with pytest.raises(GainsError, match=r"\[model\] t_delay_s must be in \[0, 1\]"):
        gains_from_dict(doc, "x.toml")


# ------------------------------------------------------------------------- the tuned reference


def test_tuned_reference_uses_the_tilt_limit_for_the_largest_step(sih_like):
    """`tune`: the fastest scale of the paper's shape whose 5 m/s step at the lightest mass asks no
    more than (1 - margin) u_max; 1 % faster asks more. The paper's k_m ask far less, slowly."""
    g = _ref(sih_like, tune=True)
    t = tune_reference(g)
    assert (t.step_mps, t.mass_kg) == (5.0, 1.0) and t.limit_rad == pytest.approx(0.9 * 0.6)
    assert t.peak_u_rad <= t.limit_rad and t.peak_u_rad > 0.999 * t.limit_rad
    faster = reference_demand(g.model, scaled_k_m(g.reference_model.k_m, 1.01 * t.scale), g.dt_s, 5.0)[0]
    assert faster > t.limit_rad
    # the demand the design then flies: the feed-forward along the tuned reference's step
    d = design(_ref(g, feedforward=True))
    assert d.tuning.k_m == pytest.approx(scaled_k_m(sih_like.reference_model.k_m, t.scale))
    x, peak = np.zeros(3), 0.0
    for _ in range(1000):
        peak = max(peak, abs(d.law.ff_x @ x + d.law.ff_r * 5.0))
        x = d.reference.phi_m @ x + d.reference.gamma_m[:, 0] * 5.0
    assert peak == pytest.approx(t.peak_u_rad, rel=1e-9) and x[2] == pytest.approx(5.0, abs=1e-6)
    paper_peak, paper_t90 = reference_demand(g.model, g.reference_model.k_m, g.dt_s, 5.0)
    assert paper_t90 > 1.2 * t.t90_s  # the paper's k_m were not chosen for this vehicle's limits
    print(f"tuned scale {t.scale:.3f}: t90 {t.t90_s:.2f} s, peak {t.peak_u_rad:.3f} rad; paper's k_m: "
          f"t90 {paper_t90:.2f} s, peak {paper_peak:.3f} rad")


def test_tuning_a_smaller_step_or_a_heavier_mass_is_faster_and_a_top_speed_beyond_the_limit_is_refused(sih_like):
    base = tune_reference(_ref(sih_like, tune=True))
    small = tune_reference(_ref(sih_like, tune=True, tune_step_mps=1.0))
    heavy = tune_reference(_ref(sih_like, tune=True, tune_mass_kg=1.815))
    assert small.scale > 2 * base.scale and heavy.scale > base.scale
    # 5 m/s at 1 kg needs ~0.51 rad for drag alone: a 0.2 margin leaves 0.48
    with pytest.raises(DesignError, match=r"tune: holding 5 m/s at 1 kg needs 0\.51\d rad") as exc:
        design(_ref(sih_like, tune=True, tune_margin=0.2))
    assert "\n" not in str(exc.value)


# ------------------------------------------------------------------------- the feed-forward law


def test_feedforward_target_is_a_trajectory_of_the_plant(sih_like):
    """X_t = [(a_m + d v_m)/g, a_m, v_m] with u_ff satisfies the plant's eq. (5) exactly (continuous)."""
    d = design(_ref(sih_like, tune=True, feedforward=True))
    law, ref, m = d.law, d.reference, d.model
    rng = np.random.default_rng(0)
    for _ in range(10):
        x_m, r = rng.normal(size=3), rng.normal()
        x_t = law.target_x @ x_m
        dx_m = ref.a_m @ x_m + ref.b_m[:, 0] * r
        dx_t = law.target_x @ dx_m  # d/dt of X_t
        u_ff = law.ff_x @ x_m + law.ff_r * r
        assert np.allclose(dx_t, m.a3 @ x_t + m.b3[:, 0] * u_ff, atol=1e-12)
    assert law.ff_r == pytest.approx(ref.k1)  # the r feed-through is K1, as in the paper
    assert len(d.surface.poles) == 2 and np.all(d.surface.poles.real < 0)  # z is held apart


def test_feedforward_improves_t90_on_the_linear_model(sih_like):
    """On eq. (5) itself (no dead time) and the same tuned reference, the feed-forward law follows
    the shaped step from the first tick; the paper's law waits for the error to build."""
    g = _ref(sih_like, tune=True, tune_step_mps=5.0)
    runs = {}
    for ff in (False, True):
        d = design(_ref(g, feedforward=ff))
        r = simulate(d, "rmismc", Target("step", 5.0), 10.0, plant="linear", estimator="truth")
        runs[ff] = (step_metrics(r.t_s, r.target_mps, r.v_mps, r.u_rad), np.max(np.abs(r.v_ref_mps - r.v_mps)))
    (plain, lag_plain), (ff, lag_ff) = runs[False], runs[True]
    print(f"t90: paper's law {plain['rise_90pct_s']:.2f} s (lag {lag_plain:.3f}), feed-forward "
          f"{ff['rise_90pct_s']:.2f} s (lag {lag_ff:.4f}); reference {design(g).tuning.t90_s:.2f} s")
    assert ff["rise_90pct_s"] < plain["rise_90pct_s"] - 0.2
    assert lag_ff < 0.02 < lag_plain  # it flies the reference itself
    assert ff["overshoot"] < 0.01 and ff["steady_error_mps"] < 0.01


def px4_like_plant(g, mass_kg):
    """PX4 SIH as simulate() can have it: the gains file's attitude loop and dead time, 1 N/(m/s) of
    linear drag, thrust tilt g tan(theta), PX4's attitude rate limit (MC_ROLLRATE_MAX 220 deg/s)."""
    return dict(plant="quadratic", plant_model=dataclasses.replace(g.model, c_v=0.0, mass_kg=mass_kg),
                linear_drag_per_s=1.0 / mass_kg, tan_tilt=True, attitude_rate_max_rad_s=3.84,
                command_rate_max_rad_s=4.0)


def test_hedging_flies_a_step_beyond_the_limit_without_overshoot(px4_gains):
    """PX4's file: the reference is tuned for 0.4 m/s steps. A 5 m/s step and back on the PX4-like
    plant at both masses: unhedged, the law sits on the limit while the reference runs away and the
    vehicle overshoots by about 1 m/s; hedged, the reference is denied what the vehicle is and
    follows it while it is held at the limit: overshoot below 0.2 m/s (0.16 / 0.13 since the file's
    filter leans on the drag of the envelope's middle: tests/unit/test_hover_noise.py), t90 near the tilt
    limit's."""
    out = {}
    for hedge in (False, True):
        d = design(_ref(px4_gains, hedge=hedge))
        for mass in (1.0, 1.815):
            r = simulate(d, "rmismc", _StepAndBack(), 16.0, **px4_like_plant(px4_gains, mass))
            on, off = (r.t_s >= 1) & (r.t_s < 9), r.t_s >= 9
            t90 = float(r.t_s[on][np.argmax(r.v_mps[on] >= 4.5)] - 1.0)
            out[hedge, mass] = (t90, max(r.v_mps[on].max() - 5.0, -r.v_mps[off].min(), 0.0))
    print({k: (round(a, 2), round(b, 3)) for k, (a, b) in out.items()})
    for mass in (1.0, 1.815):
        assert out[False, mass][1] > 0.8
        assert out[True, mass][1] < 0.2
    assert out[True, 1.0][0] < 1.7 and out[True, 1.815][0] < 1.4


class _StepAndBack:
    """5 m/s from 1 s to 9 s, then hover."""

    def __call__(self, t_s: float) -> float:
        return 5.0 if 1.0 <= t_s < 9.0 else 0.0


# ---------------------------------------------------------------------------- the dead time


@pytest.mark.parametrize("delay_s", [0.0, 0.02, 0.05, 0.116, 0.2])
def test_predictor_matches_a_delayed_plant(px4_gains, delay_s):
    """The delayed ZOH model against the continuous plant on a fine grid, and the predictor's state
    ``tau`` ahead against the plant there, for random commands."""
    model = velocity_model(px4_gains.model)
    dt = px4_gains.dt_s
    dl = delayed_input(model, dt, delay_s)
    fine = 200  # sub-steps per period: the command switches on the fine grid exactly when delay/dt*fine is whole
    phi_h, gam_h = zoh(model.a, model.b, dt / fine)
    lag = int(round(delay_s / dt * fine))
    rng = np.random.default_rng(int(delay_s * 1000))
    u = rng.normal(scale=0.2, size=60)
    x_fine = [np.zeros(4)]
    for j in range(60 * fine + lag + fine):
        k = (j - lag) // fine  # the command the plant sees at fine step j
        x_fine.append(phi_h @ x_fine[-1] + gam_h[:, 0] * (u[k] if 0 <= k < 60 else 0.0))
    x = np.zeros(4)
    sent = [0.0] * (dl.ticks + 2)
    for k in range(40):
        assert np.allclose(x, x_fine[k * fine], atol=1e-12)
        ub = np.array(sent[:dl.ticks + 1])  # u[k-1] ... u[k-n-1]
        pred = dl.pred_x @ x + dl.pred_u @ ub
        assert np.allclose(pred, x_fine[k * fine + lag], atol=1e-12)  # the state when u[k] starts to act
        sent = [u[k]] + sent[:-1]
        x = model_step(dl, x, sent)
    assert split_delay(0.1, 0.02) == (5, 0.0) and split_delay(0.116, 0.02)[0] == 5


def model_step(dl, x, sent):
    """X[k+1] = Phi X[k] + Gamma_0 u[k-n] + Gamma_1 u[k-n-1], ``sent[i] = u[k-i]``."""
    n = dl.ticks
    return dl.phi @ x + dl.gamma0 * sent[n] + dl.gamma1 * sent[n + 1]


def test_delay_does_not_change_the_kalman_gain(px4_gains):
    """Past commands are known: the delay-free DARE is the augmented filter's (well posed, solvers agree)."""
    with_delay = design(px4_gains.with_model(t_delay_s=0.116))
    without = design(px4_gains.with_model(t_delay_s=0.0))
    assert np.array_equal(with_delay.kalman_m, without.kalman_m)
    d = with_delay.discrete
    qq = d.gamma @ d.gamma.T * px4_gains.kalman.q
    qq[1, 1] += px4_gains.kalman.disturbance_q
    r = np.diag(px4_gains.kalman.r)
    assert np.allclose(dare_doubling(d.phi.T, d.h.T, qq, r), scipy.linalg.solve_discrete_are(d.phi.T, d.h.T, qq, r),
                       rtol=1e-8, atol=1e-12)


def _least_damped(eigs, dt=0.02, min_hz=0.3):
    ev = eigs[np.abs(eigs) > 0.2].astype(complex)
    s = np.log(ev) / dt
    hz, zeta = np.abs(s.imag) / (2 * np.pi), -s.real / np.abs(s)
    osc = hz > min_hz
    if not osc.any():  # no oscillatory mode above min_hz at all: as damped as can be
        return 0.0, 1.0
    i = np.argmin(zeta[osc])
    return float(hz[osc][i]), float(zeta[osc][i])


def test_dead_time_in_the_design_removes_the_hover_oscillation(px4_gains):
    """The linearised hover loop on a plant with PX4's identified attitude loop (K 0.9955, T 0.1515 s,
    0.116 s dead time): the old design (first-order fit with the dead time lumped into T, no delay)
    has an unstable pair at about 2 Hz, PX4's hover oscillation; with the dead time in the model the
    filter and the law's predictor remove it (stable, no lightly damped mode above 0.3 Hz)."""
    truth = px4_gains.model
    assert truth.t_delay_s == pytest.approx(0.116)
    lumped = px4_gains.with_model(k_att=1.0362, t_att_s=0.2954, t_delay_s=0.0)
    lumped = _ref(lumped, tune=False, feedforward=False, hedge=False, k_m=(-15.0, -40.0, -3.0, -2.0))
    ev_old = linearised_closed_loop(design(lumped), truth)
    hz, zeta = _least_damped(ev_old)
    assert np.max(np.abs(ev_old)) > 1.0 and 1.5 < hz < 3.0 and zeta < 0, (hz, zeta)
    ev_new = linearised_closed_loop(design(px4_gains), truth)
    assert np.max(np.abs(ev_new)) < 1.0
    assert _least_damped(ev_new)[1] > 0.3
    # on its own model, the paper's design was stable (the dead time is what it misses)
    assert np.max(np.abs(linearised_closed_loop(design(lumped)))) < 1.0
    print(f"old design on the delayed plant: {hz:.2f} Hz, damping {zeta:.3f}; new: least damped "
          f"{_least_damped(ev_new)}")


# ---------------------------------------------------------------------------- the force state


def test_force_state_learns_what_a_mass_change_leaves_unexplained(paper_gains):
    """The filter's disturbance state (disturbance_q > 0) is the force eq. (5) does not explain,
    ``f = a - (g theta - d v) = -z X``: flown at 5 m/s on a plant 2 kg lighter than designed, the
    steady estimate is the drag the design mass misses, ``(d_design - d_true) v``."""
    g = dataclasses.replace(paper_gains, kalman=dataclasses.replace(paper_gains.kalman, disturbance_q=0.01))
    d = design(g)
    z, _ = input_invariant(d.model)
    plant = g.with_model(mass_kg=g.model.mass_kg - 2.0).model
    r = simulate(d, "rmismc", Target("step", 5.0), 60.0, plant="linear", plant_model=plant)
    kf = SteadyStateKalman.from_design(d)  # replay the run to read the estimate's z
    kf.reset()
    dm = velocity_model(plant)
    from flightctl.model import discretise

    pm = discretise(dm, d.dt_s)
    x = np.zeros(4)
    for u in r.u_rad:
        est = kf.update(np.array([x[0], x[3]]))
        kf.predict(u)
        x = pm.phi @ x + pm.gamma[:, 0] * u
    force = -float(z @ est)
    d_design, d_true = 2 * g.model.c_v / g.model.mass_kg, 2 * g.model.c_v / plant.mass_kg
    expected = (d_design - d_true) * x[2]
    print(f"estimated force {force:.5f} m/s^2, unexplained drag {expected:.5f} m/s^2")
    assert force == pytest.approx(expected, rel=0.05)
    # without the force state the filter holds z = 0: it cannot see it
    plain = design(paper_gains)
    assert plain.kalman.holds_invariant and np.allclose(z @ plain.kalman_m, 0.0, atol=1e-14)


def test_table3_through_the_filter_with_the_force_state(paper_gains):
    from flightctl.reproduce import ROBUST_DISTURBANCE_Q, _mass_sensitivity, _table3

    plain = _table3(design(paper_gains), "kalman")
    g = dataclasses.replace(paper_gains, kalman=dataclasses.replace(paper_gains.kalman,
                                                                    disturbance_q=ROBUST_DISTURBANCE_Q))
    robust = _table3(design(g), "kalman")
    ratio_plain = _mass_sensitivity(plain, "A") / _mass_sensitivity(plain, "C")
    ratio = _mass_sensitivity(robust, "A") / _mass_sensitivity(robust, "C")
    print(f"PID / RM-ISMC change through the filter: paper's filter {ratio_plain:.1f}x, with the force state {ratio:.1f}x")
    assert ratio_plain < 3 and ratio >= 10
    assert robust["C"]["ori"] == pytest.approx(plain["C"]["ori"], abs=1e-9)  # nominal unchanged (no noise)


# ------------------------------------------------------------------------------- the hot path


def _variant(px4_gains, delay, ff, hedge, tune_step, innovation):
    g = px4_gains.with_model(t_delay_s=delay)
    g = _ref(g, feedforward=ff, hedge=hedge, tune=tune_step > 0, tune_step_mps=tune_step)
    return dataclasses.replace(g, ismc=dataclasses.replace(g.ismc, integrate_innovation=innovation))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), amp=st.floats(0.1, 8.0), delay=st.sampled_from([0.0, 0.01, 0.04, 0.116]),
       ff=st.booleans(), hedge=st.booleans(), tune_step=st.sampled_from([0.0, 1.0, 5.0]), innovation=st.booleans())
def test_hot_path_equals_reference_with_every_option(px4_gains, seed, amp, delay, ff, hedge, tune_step, innovation):
    d = design(_variant(px4_gains, delay, ff, hedge, tune_step, innovation))
    rng = np.random.default_rng(seed)
    n = 300
    inputs = np.column_stack([0.1 * rng.standard_normal(n), amp * rng.standard_normal(n),
                              np.repeat(amp * rng.uniform(-1, 1, n // 50), 50)]).tolist()
    kf = SteadyStateKalman.from_design(d)
    kf.reset()
    ctl = make_controller("rmismc", d)
    ref = []
    for th, v, r in inputs:
        x = kf.update(np.array([th, v]))
        cmd = ctl.step(kf.control_estimate(), r, v)
        kf.predict(cmd.u_rad)
        ref.append((cmd.u_rad, cmd.sigma, *x))
    fast = RmIsmcAxisTick(d)
    got = []
    for th, v, r in inputs:
        u = fast.tick(th, v, r)
        got.append((u, fast.sigma, *fast.x_post))
    assert np.max(np.abs(np.array(got) - np.array(ref))) < 1e-12


def test_hot_path_runtime_split_and_take_over(px4_gains):
    """tick(predict=False) + predict(u_sent) with a further limit: the filter and (hedged) reference
    see what was sent; start() puts the reference at rest and the next command continues u_now."""
    d = design(px4_gains)
    a, b = RmIsmcAxisTick(d), RmIsmcAxisTick(d)
    for k in range(200):
        r = 5.0 if k > 20 else 0.0
        u_a = a.tick(0.01 * np.sin(k / 7), 0.02 * k, r, predict=False)
        sent = max(min(u_a, 0.3), -0.3)  # the vehicle's tilt limit, tighter than u_max
        a.predict(sent)
        b.tick(0.01 * np.sin(k / 7), 0.02 * k, r, predict=False)
        b.predict(u_a)
    assert a.ub[0] == pytest.approx(max(min(u_a, 0.3), -0.3)) and a.x != b.x and a.x_m != b.x_m
    fresh = RmIsmcAxisTick(d)
    fresh.start([0.1, 0.0, 3.0, 3.0], 3.0, 0.12)
    assert fresh.ub == [0.12] * (d.delay.ticks + 1)
    assert fresh.x_m == pytest.approx(list(d.reference.steady_state(3.0)))
    u = fresh.tick(0.1, 3.0, 3.0)
    assert u == pytest.approx(0.12, abs=0.02)
