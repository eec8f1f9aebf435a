"""The vertical axis: the [vertical] gains section, its design, the altitude loops driven directly on
a simulated vertical plant, the collective's tilt compensation, and the vertical identification."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import pytest

from flightctl.design import design
from flightctl.gains import GainsError, VerticalParams, gains_from_dict, gains_to_dict, load_gains
from flightctl.ident.vertical import VerticalIdentError, fit_vertical, simulate_climb
from flightctl.runtime.flight_control import FlightControl, TickInput
from flightctl.simulate import Target, simulate

G = 9.81
DT = 0.02


@pytest.fixture(scope="module")
def sitl_gains():
    return load_gains("sitl_hexa960_feedforward")


def with_vertical(gains, **fields):
    return gains_from_dict(gains_to_dict(dataclasses.replace(gains, vertical=VerticalParams(**fields))))


def test_the_section_is_optional_checked_and_round_trips(sitl_gains):
    assert sitl_gains.vertical is None or sitl_gains.vertical.controller in ("pi", "rmismc")
    g = with_vertical(sitl_gains, controller="rmismc", kp_z=1.2, ki_z=0.3)
    assert (g.vertical.controller, g.vertical.kp_z, g.vertical.ki_z) == ("rmismc", 1.2, 0.3)
    doc = gains_to_dict(g)
    for field, bad, why in (("controller", "lqr", "must be one of pi, rmismc"), ("ki_z", -1.0, "must be >= 0"),
                            ("u_max", 3.0, "must be in"), ("t_thrust_s", 0.0, "must be > 0")):
        broken = {**doc, "vertical": {**doc["vertical"], field: bad}}
        with pytest.raises(GainsError, match=rf"^x.toml: \[vertical\] {field} {why}"):
            gains_from_dict(broken, "x.toml")
    without = {k: v for k, v in doc.items() if k != "vertical"}
    assert gains_from_dict(without).vertical is None


def test_design_holds_a_vertical_rmismc_only_when_asked(sitl_gains):
    assert design(with_vertical(sitl_gains, controller="pi")).vertical is None
    d = design(with_vertical(sitl_gains, controller="rmismc")).vertical
    assert d is not None and np.max(d.surface.poles.real) < 0 and d.kalman.radius < 1
    # the realised collective is not measured: the filter's gain on its innovation is nil
    assert np.max(np.abs(d.kalman_m[:, 0])) < 1e-5 < np.min(np.abs(d.kalman_m[:, 1]))
    assert d.gains.model.k_att == 1.0 and d.gains.model.t_att_s == 0.08 and d.gains.ismc.u_max_rad == 1.0


def test_the_vertical_law_tracks_a_climb_step_on_its_model_and_a_lighter_thrust(sitl_gains):
    d = design(with_vertical(sitl_gains, controller="rmismc")).vertical
    for k in (1.0, 0.7):  # 0.7: the hover thrust 30 % short (a payload not yet learnt)
        r = simulate(d, "rmismc", Target("step", 0.5, start_s=1.0), 10.0, plant="linear",
                     plant_model=dataclasses.replace(d.gains.model, k_att=k))
        t, v = np.asarray(r.t_s), np.asarray(r.v_mps)
        assert abs(np.mean(v[t > 7.0]) - 0.5) < 0.01, k
        assert v[np.searchsorted(t, 3.0)] > 0.45, k  # within 2 s of the step


class VerticalPlant:
    """Point mass under the collective: thrust lag (the motors), linear drag, the climb rate and the
    altitude reported ``latency_s`` late (RTK), and a ``vd_bias_mps`` on the reported climb rate."""

    def __init__(self, hover_fraction: float, tau_s=0.06, drag_per_s=0.08, latency_s=0.2, vd_bias_mps=0.0):
        self.hover, self.tau, self.drag, self.bias = hover_fraction, tau_s, drag_per_s, vd_bias_mps
        self.z, self.vd, self.thrust = -5.0, 0.0, hover_fraction
        self.queue = deque([(-5.0, 0.0)] * max(1, int(round(latency_s / DT))))

    def step(self, thrust_cmd: float) -> None:
        for _ in range(10):
            h = DT / 10
            self.thrust += (thrust_cmd - self.thrust) * h / self.tau
            accel_down = G * (1.0 - self.thrust / self.hover) - self.drag * self.vd
            self.vd += accel_down * h
            self.z += self.vd * h
        self.queue.append((self.z, self.vd))

    def reported(self) -> tuple[float, float]:
        z, vd = self.queue.popleft()
        return z, vd + self.bias


def fly_hold(gains, plant: VerticalPlant, seconds: float, hover_guess: float) -> tuple[FlightControl, np.ndarray]:
    fc = FlightControl(design(gains), "rmismc", hover_thrust=hover_guess)
    z, vd = plant.reported()
    inp = TickInput(0.0, 0.0, 0.0, 0.0, 0.0, vd, z, True, 0.0, 0.0)
    fc.engage(inp)
    alt = []
    for _ in range(int(seconds / DT)):
        z, vd = plant.reported()
        out = fc.tick(TickInput(0.0, 0.0, 0.0, 0.0, 0.0, vd, z, True, 0.0, 0.0))
        plant.step(out.thrust_norm)
        alt.append(plant.z - fc.z_hold_m)
    return fc, np.asarray(alt)


def test_either_loop_holds_height_with_a_payload_it_was_not_told_of(sitl_gains):
    """Hover thrust 0.55 (the +4.86 kg payload) where the loop was told 0.30: each sinks, recovers and
    learns the hover thrust; RM-ISMC sinks less (measured 3.6 m against the PI's 5.4 m)."""
    sink = {}
    for controller in ("pi", "rmismc"):
        fc, dz = fly_hold(with_vertical(sitl_gains, controller=controller), VerticalPlant(0.55), 30.0, hover_guess=0.30)
        assert np.max(np.abs(dz[-250:])) < 0.03, controller  # the last 5 s
        assert fc.hover_thrust == pytest.approx(0.55, abs=0.01), controller
        sink[controller] = float(np.max(dz))  # down is +
    assert 0.5 < sink["rmismc"] < 0.8 * sink["pi"], sink


def test_the_altitude_integral_or_the_climb_blend_removes_a_climb_rate_bias(sitl_gains):
    """A climb rate reported 0.2 m/s off (PX4's EKF at speed): the P alone holds bias / kp_z off
    the altitude; with ki_z, or with the climb rate blended with the altitude's derivative, the hold
    returns to it."""
    p_only = with_vertical(sitl_gains, controller="rmismc", kp_z=1.0)
    _, dz = fly_hold(p_only, VerticalPlant(0.30, vd_bias_mps=0.2), 30.0, hover_guess=0.30)
    assert np.mean(dz[-250:]) == pytest.approx(-0.2, abs=0.03)  # 0.2 m above (NED z negative)
    with_i = with_vertical(sitl_gains, controller="rmismc", kp_z=1.0, ki_z=0.5)
    _, dz = fly_hold(with_i, VerticalPlant(0.30, vd_bias_mps=0.2), 30.0, hover_guess=0.30)
    assert abs(np.mean(dz[-250:])) < 0.02
    for law in ("pi", "rmismc"):  # or the climb rate's drift from the altitude's derivative learnt
        blended = with_vertical(sitl_gains, controller=law, kp_z=1.0, climb_blend_s=1.0)
        fc, dz = fly_hold(blended, VerticalPlant(0.30, vd_bias_mps=0.2), 30.0, hover_guess=0.30)
        assert abs(np.mean(dz[-250:])) < 0.02, law
        assert fc.altitude.climb.drift_mps == pytest.approx(0.2, abs=0.01), law  # reported 0.2 m/s too low


def test_the_collective_is_compensated_for_the_tilt_the_vehicle_will_have(sitl_gains):
    lead, ticks = FlightControl.tilt_lead(sitl_gains)
    assert lead == pytest.approx(1.0 - math.exp(-0.08 / 0.27)) and ticks == 0
    px4 = load_gains("px4_sih_hex")
    assert FlightControl.tilt_lead(px4)[1] == round(px4.model.t_delay_s * 50)
    fc = FlightControl(design(sitl_gains), "rmismc", hover_thrust=0.3)
    level = TickInput(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -5.0, True, 0.0, 0.0)
    fc.engage(level)
    # a setpoint of 0.4 rad of roll while the vehicle is still level: the collective rises by the lead's share
    thrust = fc._thrust(level, 0.4, 0.0)
    assert thrust == pytest.approx(0.3 / math.cos(lead * 0.4), rel=1e-6)


def test_the_vertical_fit_recovers_a_known_model_and_refuses_a_flat_collective():
    rng = np.random.default_rng(1)
    n = 3000
    t = np.arange(n) * DT
    u = np.repeat(rng.uniform(-0.08, 0.08, n // 50), 50)
    truth = np.array([0.9, 0.07, 0.12, 0.04, 0.03])  # k, lag, drag, dead time, u0
    v = simulate_climb(u, 0.0, truth, 0.2, DT, G) + rng.normal(0.0, 0.02, n)
    fit = fit_vertical(t, u, v, np.ones(n, bool), 0.2, DT, G)
    assert fit.k_thrust == pytest.approx(0.9, rel=0.02) and fit.drag_per_s == pytest.approx(0.12, rel=0.05)
    assert fit.t_thrust_s + fit.delay_s == pytest.approx(0.11, abs=0.01) and fit.u0 == pytest.approx(0.03, abs=0.002)
    assert fit.quality.r2 > 0.99 and fit.c_v(2.0) == pytest.approx(fit.drag_per_s)
    with pytest.raises(VerticalIdentError, match="the collective hardly moved"):
        fit_vertical(t, np.zeros(n), v, np.ones(n, bool), 0.2, DT, G)
    with pytest.raises(VerticalIdentError, match="no airborne stretch"):
        fit_vertical(t, u, v, np.zeros(n, bool), 0.2, DT, G)


def _autopilot_climb(hover: float, tilt_rad: float = 0.0, dt_s: float = 0.02):
    """PX4's climb after a take-off, as the companion sees it: accelerating to 1.5 m/s over 1 s, a steady
    climb for 3 s, slowing over 1 s, a hover; its collective ``hover (1 + a_up / g) / cos(tilt)``, the
    climb rate reported at 30 Hz (held between samples). Yields ``(t_s, thrust, vd_mps)``."""
    v_up, reported, next_sample = 0.0, 0.0, 0.0
    for k in range(int(7.0 / dt_s)):
        t = k * dt_s
        a_up = 1.5 if t < 1.0 else -1.5 if 4.0 <= t < 5.0 else 0.0
        v_up += a_up * dt_s
        if t >= next_sample:
            reported, next_sample = v_up, next_sample + 1.0 / 30.0
        yield t, hover * (1.0 + a_up / 9.80665) / math.cos(tilt_rad), -reported


def test_the_hover_thrust_is_learnt_in_a_steady_climb_and_not_while_it_accelerates():
    """A pilot may select OFFBOARD while PX4 still climbs after its take-off: the collective that climbs
    steadily is the hover thrust (gated on a low climb rate, the estimate stayed at MPC_THR_HOVER 0.5
    against the 0.34 flown on PX4 SIH, and the take-over climbed on 0.42 m)."""
    from flightctl.runtime.vertical import HoverThrustLearner

    for tilt in (0.0, 0.2):
        learner, hover, seen = HoverThrustLearner(), 0.5, {}
        for t, thrust, vd in _autopilot_climb(0.34, tilt):
            hover = learner.update(t, hover, thrust, vd, math.cos(tilt))
            seen[round(t, 2)] = hover
        assert seen[1.0] == 0.5, tilt  # the acceleration: its collective is not the hover thrust
        assert seen[3.0] == pytest.approx(0.34, abs=0.005), tilt  # learnt in the steady climb
        # and not unlearnt while the climb slows (its collective drops before the climb rate does)
        assert all(h == pytest.approx(0.34, abs=0.005) for t, h in seen.items() if t >= 3.0), tilt
    # no collective heard, or a gap in the ticks: nothing learnt across it
    learner = HoverThrustLearner()
    assert all(learner.update(0.02 * k, 0.5, None, -1.5, 1.0) == 0.5 for k in range(100))
    learner.update(0.0, 0.5, 0.34, 0.0, 1.0)
    assert learner.update(10.0, 0.5, 0.34, -3.0, 1.0) == 0.5  # 10 s later, 3 m/s: no acceleration from it
