"""Closed-loop simulations: plants, targets, mass robustness (Table 3), Fig. 13, sensors."""

import numpy as np
import pytest

from flightctl.design import design
from flightctl.metrics import overshoot_fraction, rise_time_s, settle_time_s, sign_changes, tracking_error_stats
from flightctl.reproduce import _mass_sensitivity, _table3
from flightctl.simulate import Target, parse_target, simulate

STEP5 = Target("step", 5.0)


def test_table3_rmismc_mass_change_ten_times_smaller_than_pid(paper_design):
    t = _table3(paper_design, "truth")
    pid, ismc = _mass_sensitivity(t, "A"), _mass_sensitivity(t, "C")
    print(f"Table 3 change in mean error: PID {pid:.5f}, RM-ISMC {ismc:.5f}, ratio {pid / ismc:.1f}")
    assert pid >= 10 * ismc
    # and the nominal means are near the paper's (0.5559 / 0.4923)
    assert t["A"]["ori"][0] == pytest.approx(0.5559, rel=0.05)
    assert t["C"]["ori"][0] == pytest.approx(0.4923, rel=0.05)
    # a lighter vehicle leaves PID behind more (paper: 'a' +0.0494, 'b' -0.0257)
    assert t["A"]["a"][0] > 0 > t["A"]["b"][0]


def test_fig13_designs_on_deviated_models_still_track(paper_gains):
    for changes in ({"k_att": 0.8, "t_att_s": 0.3, "mass_kg": 5.0}, {"k_att": 1.0, "t_att_s": 0.2, "mass_kg": 4.0}):
        d = design(paper_gains.with_model(**changes))
        r = simulate(d, "rmismc", STEP5, 15.0, plant_model=paper_gains.model)
        assert abs(r.v_mps[-1] - 5.0) < 0.05


def test_quadratic_plant_and_linear_agree_at_low_speed(paper_design):
    lin = simulate(paper_design, "rmismc", Target("step", 1.0), 10.0, plant="linear", estimator="truth")
    quad = simulate(paper_design, "rmismc", Target("step", 1.0), 10.0, plant="quadratic", estimator="truth")
    assert np.max(np.abs(lin.v_mps - quad.v_mps)) < 0.02


def test_paper_tunables_fall_short_on_sih_like_drag(paper_gains):
    """docs/paper-corrections.md: 1 N/(m/s) per kg of drag holds a 5 m/s target at only ~4.1 m/s with c = 1.6."""
    import dataclasses

    sih = paper_gains.with_model(k_att=1.06, t_att_s=0.26, mass_kg=1.0, c_v=0.5)
    plant = dataclasses.replace(sih.model, c_v=0.0)
    r = simulate(design(sih), "rmismc", STEP5, 30.0, plant="quadratic", plant_model=plant, linear_drag_per_s=1.0)
    assert r.v_mps[-1] == pytest.approx(4.1, abs=0.1)
    stronger = dataclasses.replace(sih, ismc=dataclasses.replace(sih.ismc, c=4.0))
    r = simulate(design(stronger), "rmismc", STEP5, 30.0, plant="quadratic", plant_model=plant, linear_drag_per_s=1.0)
    assert r.v_mps[-1] == pytest.approx(5.0, abs=0.02)


def test_noise_and_delay_go_through_the_kalman_filter(paper_design):
    r = simulate(paper_design, "rmismc", STEP5, 20.0, noise_std=(0.01, 0.3), sensor_delay_s=0.2, seed=1)
    steady = r.t_s > 12
    assert abs(np.mean(r.v_mps[steady]) - 5.0) < 0.1
    assert np.std(r.v_est_mps[steady] - r.v_mps[steady]) < 0.2  # the filter removes most of 0.3 m/s noise


def test_targets():
    assert parse_target("step:5")(0.0) == 5.0
    t = parse_target("step:5@2")
    assert t(1.9) == 0.0 and t(2.0) == 5.0
    s = parse_target("sine:2:10")
    assert s(2.5) == pytest.approx(2.0)
    q = parse_target("square:3:8")
    assert q(1.0) == 3.0 and q(5.0) == -3.0
    for bad in ("ramp:1", "step", "sine:1", "sine:1:0", "step:x", "step:nan"):
        with pytest.raises(ValueError, match="bad target"):
            parse_target(bad)


def test_simulate_rejects_bad_options(paper_design):
    with pytest.raises(ValueError, match="unknown plant"):
        simulate(paper_design, "rmismc", STEP5, 1.0, plant="nonlinear")
    with pytest.raises(ValueError, match="unknown estimator"):
        simulate(paper_design, "rmismc", STEP5, 1.0, estimator="oracle")


def test_metrics_by_hand():
    t = np.arange(0, 10, 0.5)
    v = np.minimum(t, 5.0)
    assert settle_time_s(t, v, 5.0, 0.02) == 5.0
    assert rise_time_s(t, v, 5.0, 0.9) == 4.5
    assert overshoot_fraction(np.array([0, 5.5, 5.0]), 5.0) == pytest.approx(0.1)
    assert sign_changes(np.array([1, -1, 0, -2, 3])) == 2
    assert tracking_error_stats(np.array([1.0, 1.0]), np.array([0.0, 1.0])) == (0.5, 0.25)
