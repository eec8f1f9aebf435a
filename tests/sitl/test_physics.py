"""In-process physics tests: no sockets, no wall clock; simulated time only."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.physics import quat
from sitl.physics.ident import fit_roll_model
from sitl.physics.motors import MotorBank, effectiveness_matrix, Mixer
from sitl.autopilot.vehicle import Vehicle

PAPER_K_ATT, PAPER_T_ATT = 0.93, 0.27


def _vehicle(payload: bool, seed: int = 1, **sections) -> Vehicle:
    return Vehicle.from_file(seed=seed, payload={"attach_time_s": 0.0 if payload else -1.0},
                             **sections)


def test_roll_response_matches_paper_first_order_model():
    """Fit K_att, T_att to the SITL's own 10 deg roll step at 5.96 kg and 10.82 kg."""
    light = fit_roll_model(_vehicle(False))
    heavy = fit_roll_model(_vehicle(True))
    for r in (light, heavy):
        print(f"\nroll step fit at {r['mass_kg']:.2f} kg: K_att = {r['k_att']:.3f}, "
              f"T_att = {r['t_att_s']:.3f} s (rms {math.degrees(r['rms_rad']):.2f} deg)")
    assert light["mass_kg"] == pytest.approx(5.96)
    assert heavy["mass_kg"] == pytest.approx(10.82)
    assert light["k_att"] == pytest.approx(PAPER_K_ATT, rel=0.15)
    assert light["t_att_s"] == pytest.approx(PAPER_T_ATT, rel=0.15)
    # same gains, more inertia (payload): the attitude loop is slower
    assert heavy["t_att_s"] > light["t_att_s"]


@pytest.mark.parametrize("payload", [False, True], ids=["5.96kg", "10.82kg"])
def test_hover_60s_position_hold_no_drift_no_saturation(payload):
    v = _vehicle(payload)
    v.arm()
    v.set_position_target((0.0, 0.0, -5.0), 0.0)
    v.run_for(10.0)
    v.saturation_steps = 0
    xs = []
    for _ in range(60):
        v.run_for(1.0)
        xs.append(tuple(v.state.pos_ned_m))
    xs = np.array(xs)
    err = np.linalg.norm(xs - np.array([0.0, 0.0, -5.0]), axis=1)
    print(f"\nhover {v.mass_kg:.2f} kg: max position error {err.max():.3f} m, "
          f"hover thrust est {v.hover_thrust_norm:.3f} (true {v.true_hover_thrust_norm:.3f}), "
          f"max motor cmd {max(v.motor_cmd):.2f}")
    assert err.max() < 0.25
    assert abs(xs[-1] - xs[0]).max() < 0.2                  # no drift over the minute
    assert v.saturation_steps == 0
    assert max(v.motor_cmd) < 0.85                          # margin left at 10.82 kg too
    assert v.hover_thrust_norm == pytest.approx(v.true_hover_thrust_norm, abs=0.02)


def test_hover_in_paper_gusts_stays_close():
    """3-5 m/s gusts (steady 4 m/s + sigma 1 m/s): position hold within a couple of metres."""
    v = _vehicle(False, wind={"steady_ned_mps": [0.0, 4.0, 0.0], "gust_sigma_mps": 1.0})
    v.arm()
    v.set_position_target((0.0, 0.0, -5.0), 0.0)
    v.run_for(15.0)
    errs = []
    for _ in range(150):
        v.run_for(0.2)
        errs.append(math.dist(v.state.pos_ned_m, (0.0, 0.0, -5.0)))
    print(f"\ngust hover: max error {max(errs):.2f} m, rms {np.sqrt(np.mean(np.square(errs))):.2f} m")
    assert max(errs) < 2.0


def test_payload_step_is_a_mass_and_inertia_step_and_hover_thrust_follows():
    v = Vehicle.from_file(seed=3, payload={"attach_time_s": 12.0})
    v.arm()
    v.set_position_target((0.0, 0.0, -5.0), 0.0)
    v.run_for(11.9)
    assert v.mass_kg == pytest.approx(5.96)
    i_before = v.body.inertia_kg_m2
    v.run_for(0.2)
    assert v.mass_kg == pytest.approx(10.82)
    assert v.body.inertia_kg_m2[0] == pytest.approx(i_before[0] + 0.086)
    sag = []
    for _ in range(100):
        v.run_for(0.1)
        sag.append(v.state.pos_ned_m[2])
    print(f"\npayload step: max sag {max(sag) + 5.0:.2f} m, hover est {v.hover_thrust_norm:.3f}")
    assert max(sag) < -3.5                                  # dips, but recovers
    assert v.state.pos_ned_m[2] == pytest.approx(-5.0, abs=0.2)
    assert v.hover_thrust_norm == pytest.approx(v.true_hover_thrust_norm, abs=0.03)


def test_cg_offset_gives_hover_roll_bias_like_the_paper():
    """A 4 cm lateral CG offset with the limited rate integrator: ~0.1 rad hover roll bias.

    The rate integrator (clamped at 0.6 N m) cannot trim the 2.3 N m CG torque, so the rest
    must come from a standing attitude error: the vehicle hovers level (it would accelerate
    otherwise) while the roll *target* that holds it there sits ~0.1 rad off, which is what an
    outer velocity/position controller (the paper's RM-ISMC) sees as a hover roll offset.
    """
    v = _vehicle(False, body={"cg_offset_m": [0.0, 0.04, 0.0]})
    v.arm()
    v.set_position_target((0.0, 0.0, -5.0), 0.0)
    v.run_for(20.0)
    roll_sp, roll = [], []
    for _ in range(50):
        v.run_for(0.1)
        roll_sp.append(quat.to_euler(v.q_sp)[0])
        roll.append(v.euler_true_rad[0])
    bias = float(np.mean(roll_sp))
    print(f"\nCG offset 0.04 m: hover roll-target bias {bias:.3f} rad, "
          f"actual roll {np.mean(roll):.3f} rad")
    assert 0.05 < abs(bias) < 0.15
    assert abs(np.mean(roll)) < 0.02
    # and without the offset there is none
    v0 = _vehicle(False)
    v0.arm()
    v0.set_position_target((0.0, 0.0, -5.0), 0.0)
    v0.run_for(20.0)
    assert abs(quat.to_euler(v0.q_sp)[0]) < 0.02


def test_tilt_limit_clamps_attitude_targets():
    v = _vehicle(False)
    v.arm()
    v.set_attitude_target_euler(math.radians(80.0), 0.0, 0.3, 0.3)
    assert quat.tilt_rad(v.q_sp) == pytest.approx(v.cfg.attitude_control.tilt_max_rad, abs=1e-6)
    assert quat.to_euler(v.q_sp)[2] == pytest.approx(0.3, abs=1e-6)


def test_ground_contact_and_landed_detection():
    v = _vehicle(False)
    v.run_for(2.0)                       # disarmed: sits on the ground
    assert v.state.pos_ned_m[2] == 0.0 and v.landed
    v.arm()
    v.set_attitude_target_euler(0.0, 0.0, 0.0, 0.2)   # below hover thrust: stays down
    v.run_for(2.0)
    assert v.state.pos_ned_m[2] == 0.0 and v.landed
    v.set_attitude_target_euler(0.0, 0.0, 0.0, 0.45)  # climbs
    v.run_for(1.0)
    assert v.state.pos_ned_m[2] < -0.5 and not v.landed
    v.set_attitude_target_euler(0.0, 0.0, 0.0, 0.0)   # drops: no falling through the floor
    for _ in range(300):
        v.step()
        assert v.state.pos_ned_m[2] <= 0.0
    v.run_for(1.0)
    assert v.landed


def test_motor_first_order_lag():
    m = MotorBank(32.0, 740.0, 0.06, 0.016, 0.002)
    th = None
    for _ in range(30):                  # one time constant
        th = m.step([1.0] * 6)
    # speed reaches 1 - e^-1 of its target; thrust goes as speed squared
    assert th[0] / 32.0 == pytest.approx((1 - math.exp(-1)) ** 2, rel=0.02)


def test_mixer_reproduces_torque_and_thrust_when_not_saturated():
    mix = Mixer(0.48, 0.016, 32.0, 0.0)
    u = mix.mix(0.5, -0.3, 0.1, 0.4)
    wrench = effectiveness_matrix(0.48, 0.016) @ (np.array(u) * 32.0)
    assert wrench == pytest.approx([0.5, -0.3, 0.1, 0.4 * 6 * 32.0], abs=1e-9)
    assert not mix.saturated


def test_same_seed_same_flight_different_seed_different_noise():
    def fly(seed):
        v = Vehicle.from_file(seed=seed, wind={"gust_sigma_mps": 1.0})
        v.arm()
        v.set_position_target((0.0, 0.0, -3.0), 0.0)
        v.run_for(5.0)
        return tuple(v.state.pos_ned_m) + tuple(v.state.q)
    assert fly(7) == fly(7)
    assert fly(7) != fly(8)


def test_fused_motor_wrench_matches_the_reference_functions():
    from sitl.physics.dynamics import rotor_wrench
    from sitl.physics.motors import HEXA_X_LAYOUT, rotor_positions_m
    xy = rotor_positions_m(0.48)
    spins = tuple(s for _, s in HEXA_X_LAYOUT)
    a = MotorBank(32.0, 740.0, 0.06, 0.016, 0.002)
    b = MotorBank(32.0, 740.0, 0.06, 0.016, 0.002)
    a.set_geometry(xy, spins, 0.01, -0.02)
    cmd = [0.1, 0.5, 0.3, 0.9, 0.0, 0.6]
    for _ in range(20):
        fused = a.step_wrench(a.speed_targets(cmd))
        ref = rotor_wrench(b.step(cmd), xy, spins, 0.016, 0.01, -0.02)
    assert fused == pytest.approx(ref, rel=1e-12, abs=1e-12)
