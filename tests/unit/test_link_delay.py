"""The link's round trip (TIMESYNC) and the law's predictor carrying it: the bookkeeping, the design
with more dead time, its benefit on the linear model, and the bumpless switch to it."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from flightctl.design import LINK_DELAY_TOLERATED_S, design, with_link_delay
from flightctl.design.surface import boundary_layer_for_delay, delayed_correction_bound
from flightctl.gains import load_gains
from flightctl.mavlink.round_trip import RoundTrip
from flightctl.runtime.flight_control import FlightControl, TickInput
from flightctl.simulate import Target, simulate


def test_round_trip_is_the_median_of_answers_to_our_own_requests():
    rt = RoundTrip()
    assert rt.rtt_s is None and rt.excess_s == 0.0
    lock = rt.request(12.34, lockstep=True)
    assert lock.tc1 == 0 and lock.ts1 == 12_340 * 1_000_000  # the lockstep stamp: the batch's ms
    wall = rt.request(100.0, lockstep=False)
    assert wall.ts1 == 100 * 1_000_000_000
    rt.answered(lock.ts1, 12.36)
    rt.answered(wall.ts1, 100.05)
    rt.answered(wall.ts1, 100.9)  # a duplicate answer: not ours any more
    rt.answered(123, 5.0)  # another client's
    assert rt.answers == 2 and rt.unknown == 2
    assert rt.best_s == pytest.approx(0.02) and rt.rtt_s == pytest.approx(0.035)
    for k, rtt in enumerate((0.32, 0.31, 0.33, 0.30, 0.9)):  # the link slows; one very late datagram
        m = rt.request(200.0 + k, lockstep=False)
        rt.answered(m.ts1, 200.0 + k + rtt)
    assert rt.rtt_s == pytest.approx(0.32) and rt.excess_s == pytest.approx(0.30)


@pytest.fixture(scope="module")
def sitl_design():
    return design(load_gains("sitl_hexa960_feedforward"))


def test_with_link_delay_changes_the_predictor_and_the_boundary_layer_only(sitl_design):
    d = sitl_design
    late = with_link_delay(d, 0.3)
    predicted = 0.3 - LINK_DELAY_TOLERATED_S  # the predictor carries what exceeds the tolerated dead time
    assert late.delay.ticks == d.delay.ticks + round(predicted / 0.02)
    assert late.gains.model.t_delay_s == pytest.approx(predicted)
    assert np.array_equal(late.reference.a_m, d.reference.a_m) and np.array_equal(late.surface.s, d.surface.s)
    assert np.array_equal(late.kalman_m, d.kalman_m) and late.gains.ismc == d.gains.ismc
    assert late.surface.c == d.surface.c and late.surface.sb == d.surface.sb
    # the layer is widened for the whole of the link's delay, predicted or not
    assert late.surface.delta == pytest.approx(boundary_layer_for_delay(d.surface.delta, 0.02, 0.0, 0.3))
    within = with_link_delay(d, 0.1)
    assert within.delay.ticks == d.delay.ticks and within.gains.model.t_delay_s == d.gains.model.t_delay_s
    assert within.surface.delta == pytest.approx(boundary_layer_for_delay(d.surface.delta, 0.02, 0.0, 0.1))
    assert with_link_delay(d, 0.0).surface.delta == d.surface.delta


@pytest.mark.parametrize("n", [0, 1, 3, 6, 15])
def test_the_delayed_correction_bound_is_where_the_recurrence_turns_unstable(n):
    """sigma_{k+1} = sigma_k - g sigma_{k-n}: its characteristic roots, z^{n+1} - z^n + g = 0, leave
    the unit circle at g = 2 sin(pi / (2 (2n + 1))) (the textbook delayed integrator)."""
    g = delayed_correction_bound(n)

    def spectral_radius(gain: float) -> float:
        coefficients = [1.0, gain - 1.0] if n == 0 else [1.0, -1.0] + [0.0] * (n - 1) + [gain]
        return float(np.max(np.abs(np.roots(coefficients))))

    assert spectral_radius(0.98 * g) < 1.0 < spectral_radius(1.02 * g)
    if n == 0:
        assert g == pytest.approx(2.0)


def test_the_boundary_layer_widens_with_the_delay_by_the_bounds_ratio():
    assert boundary_layer_for_delay(0.2, 0.02, 0.0, 0.0) == 0.2  # no extra delay: as designed
    assert boundary_layer_for_delay(0.2, 0.02, 0.0, -0.1) == 0.2
    # 4 ticks beyond none: 2 / (2 sin(pi / 18)) = 5.76; on PX4 SIH's 0.116 s design 2 ticks more: x1.31
    assert boundary_layer_for_delay(0.2, 0.02, 0.0, 0.08) / 0.2 == pytest.approx(5.759, abs=1e-3)
    assert boundary_layer_for_delay(1.0, 0.02, 0.116, 0.04) == pytest.approx(1.31, abs=0.01)
    widths = [boundary_layer_for_delay(0.2, 0.02, 0.0, x) for x in (0.02, 0.08, 0.2, 0.5)]
    assert widths == sorted(widths) and widths[0] > 0.2


@pytest.mark.parametrize("extra_s", [0.08, 0.16])
def test_the_widened_layer_holds_a_noisy_velocity_closer_through_the_delay(sitl_design, extra_s):
    """On the linear plant with the link's dead time and noisy measurements (theta 0.005 rad,
    velocity 0.1 m/s), the switching inside the design's layer passes the noise, seen a dead
    time late, back into the tilt; the widened one less (measured steady RMS over seeds 1-3,
    unpredicted: 0.033 -> 0.026 m/s at 0.08 s, 0.041 -> 0.029 at 0.16 s)."""
    d = sitl_design
    plant = dataclasses.replace(d.gains.model, t_delay_s=d.gains.model.t_delay_s + extra_s)
    late = with_link_delay(d, extra_s)
    narrow = dataclasses.replace(late, surface=dataclasses.replace(late.surface, delta=d.surface.delta))
    steady = {}
    for name, dd in (("design's layer", narrow), ("widened", late)):
        rms = []
        for seed in (1, 2, 3):
            r = simulate(dd, "rmismc", Target("step", 5.0, start_s=1.0), 20.0, plant="linear", plant_model=plant,
                         command_rate_max_rad_s=4.0, noise_std=(0.005, 0.1), seed=seed)
            t, v = np.asarray(r.t_s), np.asarray(r.v_mps)
            rms.append(float(np.sqrt(np.mean((v[t > 8] - 5.0) ** 2))))
        steady[name] = float(np.mean(rms))
    assert steady["widened"] < 0.85 * steady["design's layer"], steady


@pytest.mark.parametrize("extra_s", [0.4, 0.5])
def test_past_the_tolerated_delay_the_predictor_takes_out_the_overshoot(sitl_design, extra_s):
    """On the linear model a dead time the design did not know overshoots a 2 m/s step by 0.95 /
    1.34 m/s (0.4 / 0.5 s); carried (the layer widened, the predictor over what exceeds
    LINK_DELAY_TOLERATED_S) by 0.14 m/s. Within the tolerance the linear model shows the cost of
    flying unpredicted: 0.10 / 0.32 m/s at 0.1 / 0.16 s where the design alone overshoots by
    0.00 / 0.03 (noise-free; with the SITL's noise the tracking mission is flown better so, docs/design.md)."""
    d = sitl_design
    plant = dataclasses.replace(d.gains.model, t_delay_s=d.gains.model.t_delay_s + extra_s)
    figures = {}
    for name, dd in (("as designed", d), ("link delay carried", with_link_delay(d, extra_s))):
        r = simulate(dd, "rmismc", Target("step", 2.0, start_s=1.0), 15.0, plant="linear", plant_model=plant,
                     command_rate_max_rad_s=4.0)
        t, v = np.asarray(r.t_s), np.asarray(r.v_mps)
        figures[name] = (float(v.max() - 2.0), float(np.sqrt(np.mean((v[t > 8] - 2.0) ** 2))))
    assert figures["as designed"][0] > 0.5 and figures["as designed"][1] > 0.1, figures
    assert figures["link delay carried"][0] < 0.25 * figures["as designed"][0], figures
    assert figures["link delay carried"][1] < 0.02, figures


def test_the_widened_loop_holds_its_damping_unpredicted_up_to_the_tolerated_delay(sitl_design):
    """Linearised about hover (:func:`~flightctl.simulate.linearised_closed_loop`), the loop flown
    through a dead time it does not predict keeps its oscillatory modes as damped as the design's
    own (largest |z| 0.941 at 0.45 Hz; measured 0.946 at 0.16 s and 0.942 at 0.4 s): the tolerance
    is far inside the margin. With the design's own layer the same loop crosses the unit circle
    near 0.3 s (|z| 1.002 at 0.72 Hz; 1.012 at 0.4 s)."""
    from flightctl.simulate import linearised_closed_loop

    d = sitl_design

    def oscillatory_radius(dd, extra_s: float) -> float:
        plant = dataclasses.replace(d.gains.model, t_delay_s=d.gains.model.t_delay_s + extra_s)
        ev = linearised_closed_loop(dd, plant)
        return float(np.max(np.abs(ev[np.abs(np.angle(ev)) > 2 * np.pi * 0.2 * d.dt_s])))

    nominal = oscillatory_radius(d, 0.0)
    for extra_s in (LINK_DELAY_TOLERATED_S, 0.4):
        widened_unpredicted = dataclasses.replace(d, surface=with_link_delay(d, extra_s).surface)
        assert oscillatory_radius(widened_unpredicted, extra_s) < nominal + 0.01, extra_s
    assert oscillatory_radius(d, 0.4) > 1.005  # the design's own layer, the same dead time: unstable


def test_the_delayed_design_takes_over_every_state(sitl_design):
    fc = FlightControl(sitl_design, "rmismc", hover_thrust=0.3)
    inp = TickInput(0.0, -0.05, 0.3, 1.0, 0.2, 0.0, -5.0, True, 2.0, 0.0)
    fc.engage(inp)
    for _ in range(50):
        fc.tick(inp)
    late = fc.with_design(with_link_delay(sitl_design, 0.46))  # 0.3 s predicted
    assert late.design.delay.ticks == 15 and late.altitude is fc.altitude
    # nothing is reset: the estimate, the reference, the integral and the commands in flight carry over
    for new, old in ((late.forward._fast, fc.forward._fast), (late.right._fast, fc.right._fast)):
        assert (new.x, new.x_m, new.e_i) == (old.x, old.x_m, old.e_i)
        assert new.ub[:len(old.ub)] == old.ub and len(new.ub) == 16 and set(new.ub[len(old.ub):]) == {old.ub[-1]}
    assert (late.z_hold_m, late.yaw_hold_rad) == (fc.z_hold_m, fc.yaw_hold_rad)
    same = fc.with_design(sitl_design)  # the same design: exactly the same next command
    assert same.tick(inp).pitch_sp_rad == pytest.approx(copy.deepcopy(fc).tick(inp).pitch_sp_rad, abs=1e-12)
