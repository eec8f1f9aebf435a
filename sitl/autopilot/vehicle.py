"""The simulated hexacopter: physics + sensors + PX4-like onboard control, no I/O, no clock.

Time only advances through :meth:`Vehicle.step` (one physics step of ``dt_s``) or
:meth:`Vehicle.run_for` / :meth:`Vehicle.run_until`. Typical in-process use::

    v = Vehicle.from_file(seed=1)                 # packaged hexa960.toml
    v.arm()
    v.set_position_target((0.0, 0.0, -5.0))       # onboard position hold at 5 m
    v.run_for(10.0)
    v.set_attitude_target_euler(math.radians(10), 0.0, 0.0, v.hover_thrust_norm)
    v.run_for(2.0)

Control modes (what the onboard controller tracks):

* ``"off"``: motors stopped (disarmed);
* ``"idle"``: armed, motors at idle (on the ground);
* ``"attitude"``: attitude quaternion + normalized collective thrust (SET_ATTITUDE_TARGET);
* ``"velocity"``: NED velocity + yaw through the PX4-like velocity loop;
* ``"position"``: NED position (+ velocity feed-forward) + yaw.

Rates (vehicle file ``[sim]``): rigid body and motors at ``physics_rate_hz`` (400 Hz); IMU,
attitude/rate loop and mixer at ``control_rate_hz`` (200 Hz, zero-order hold in between);
position/velocity loop and hover-thrust estimator at ``position_rate_hz`` (50 Hz).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..physics import quat
from ..physics.config import VehicleConfig, load_vehicle
from ..physics.dynamics import RigidBody
from ..physics.motors import HEXA_X_LAYOUT, Mixer, MotorBank, rotor_positions_m
from ..physics.sensors import AttitudeEstimate, Imu, NoiseSource, Rtk
from ..physics.wind import WindModel
from .attitude_control import AttitudeController
from .position_control import HoverThrustEstimator, PositionController

CONTROL_MODES = ("off", "idle", "attitude", "velocity", "position")


class Vehicle:
    def __init__(self, cfg: VehicleConfig, seed: int = 0):
        self.cfg = cfg
        self.seed = seed
        self.dt_s = cfg.physics_dt_s
        # controller ticks are whole multiples of the physics step
        self.ctrl_every = max(1, round(cfg.sim.physics_rate_hz / cfg.sim.control_rate_hz))
        self.ctrl_dt_s = self.ctrl_every * self.dt_s
        self.pos_every = max(1, round(cfg.sim.physics_rate_hz / cfg.sim.position_rate_hz))
        self.pos_every -= self.pos_every % self.ctrl_every   # position ticks on control ticks
        self.pos_every = max(self.pos_every, self.ctrl_every)
        self.pos_dt_s = self.pos_every * self.dt_s
        self.g = cfg.body.gravity_mps2
        rng = np.random.default_rng(seed)
        # independent streams so that e.g. enabling wind does not change the sensor noise
        self.noise_imu = NoiseSource(np.random.default_rng(rng.integers(2**63)))
        self.noise_att = NoiseSource(np.random.default_rng(rng.integers(2**63)))
        self.noise_rtk = NoiseSource(np.random.default_rng(rng.integers(2**63)))
        self.noise_wind = NoiseSource(np.random.default_rng(rng.integers(2**63)))

        b, m, d = cfg.body, cfg.motors, cfg.drag
        self.body = RigidBody(b.mass_kg, b.inertia_kg_m2, self.g, d.linear_ns_per_m,
                              d.quadratic_ns2_per_m2, d.rotor_flap_nm_s_per_m,
                              d.angular_nm_s_per_rad)
        self.motors = MotorBank(m.max_thrust_n, m.max_speed_radps, m.tau_s, m.torque_coeff_m,
                                self.dt_s)
        self.mixer = Mixer(b.arm_length_m, m.torque_coeff_m, m.max_thrust_n, m.idle_norm)
        self.rotor_xy_m = rotor_positions_m(b.arm_length_m)
        self.spins = tuple(s for _, s in HEXA_X_LAYOUT)
        self.cg_offset_m = tuple(b.cg_offset_m)
        self.motors.set_geometry(self.rotor_xy_m, self.spins, self.cg_offset_m[0],
                                 self.cg_offset_m[1])

        self.att_ctrl = AttitudeController(cfg.attitude_control, self.ctrl_dt_s)
        self.pos_ctrl = PositionController(cfg.position_control, self.g)
        self.hte = HoverThrustEstimator(cfg.hover_thrust_estimator,
                                        cfg.position_control.hover_thrust_norm)
        self.imu = Imu(cfg.sensors, self.noise_imu)
        self.att_est = AttitudeEstimate(cfg.sensors, self.noise_att)
        self.rtk = Rtk(cfg.sensors, self.noise_rtk)
        self.wind = WindModel(cfg.wind, self.noise_wind)

        self.step_count = 0
        self.t_s = 0.0
        self.payload_attached = False
        self.extra_mass_kg = 0.0                  # picked up in flight (fault injection)
        self.extra_inertia_kg_m2 = (0.0, 0.0, 0.0)
        self._payload_time_s = cfg.payload.attach_time_s if cfg.payload.mass_kg > 0 else -1.0
        if self._payload_time_s == 0.0:
            self.attach_payload()

        self.mode = "off"
        self.q_sp = quat.IDENTITY
        self.thrust_sp_norm = 0.0
        self.pos_sp_ned_m: tuple | None = None
        self.vel_ff_ned_mps = (0.0, 0.0, 0.0)
        self.yaw_sp_rad = 0.0
        self.motor_cmd = [0.0] * 6
        self.speed_target_radps = [0.0] * 6
        self.saturated = False
        self.saturation_steps = 0           # physics steps with any motor command at 1.0
        self.ground_time_s = 0.0
        self.pos_est_ned_m = (0.0, 0.0, 0.0)
        self.vel_est_ned_mps = (0.0, 0.0, 0.0)
        self._euler_q = None
        self._euler_est = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_file(cls, path: str | Path | None = None, seed: int = 0, **sections) -> "Vehicle":
        """Load a vehicle file; keyword sections override fields, e.g. ``body={"mass_kg": 7}``."""
        cfg = load_vehicle(path)
        if sections:
            cfg = cfg.with_changes(**sections)
        return cls(cfg, seed=seed)

    # ------------------------------------------------------------------ payload
    @property
    def mass_kg(self) -> float:
        return self.body.mass_kg

    def attach_payload(self) -> None:
        """Add the configured payload mass and inertia (a step change, as in the paper)."""
        if self.payload_attached:
            return
        self.payload_attached = True
        self._update_mass_properties()

    def detach_payload(self) -> None:
        """The payload falls off: back to the empty vehicle (plus anything picked up)."""
        if not self.payload_attached:
            return
        self.payload_attached = False
        self._payload_time_s = -1.0              # a scheduled attach does not bring it back
        self._update_mass_properties()

    def set_extra_mass(self, mass_kg: float, inertia_kg_m2: tuple) -> None:
        """Mass and inertia (about the CG) carried besides the body and the file's payload."""
        self.extra_mass_kg = float(mass_kg)
        self.extra_inertia_kg_m2 = tuple(float(i) for i in inertia_kg_m2)
        self._update_mass_properties()

    def _update_mass_properties(self) -> None:
        p, b = self.cfg.payload, self.cfg.body
        mass = b.mass_kg + self.extra_mass_kg
        inertia = [i + di for i, di in zip(b.inertia_kg_m2, self.extra_inertia_kg_m2)]
        if self.payload_attached:
            mass += p.mass_kg
            inertia = [i + di for i, di in zip(inertia, p.inertia_kg_m2)]
        self.body.set_mass_properties(mass, tuple(inertia))

    # ------------------------------------------------------------------ commands
    def arm(self) -> None:
        """Motors enabled at idle (the commander applies the pre-arm rules)."""
        if self.mode == "off":
            self.mode = "idle"
            self.att_ctrl.reset()
            self.pos_ctrl.reset()

    def disarm(self) -> None:
        self.mode = "off"

    @property
    def armed(self) -> bool:
        return self.mode != "off"

    def set_idle(self) -> None:
        if self.armed:
            self.mode = "idle"

    def set_attitude_target(self, q_sp: tuple, thrust_norm: float,
                            rate_ff_radps: tuple | None = None) -> None:
        """Attitude target (w, x, y, z, FRD->NED) and collective thrust (0..1); tilt-limited.

        ``rate_ff_radps``: optional body-rate feed-forward added to the attitude loop's output.
        """
        if not self.armed:
            return
        self.q_sp = quat.limit_tilt(quat.normalize(q_sp), self.cfg.attitude_control.tilt_max_rad)
        self.thrust_sp_norm = min(max(thrust_norm, 0.0), 1.0)
        self.att_ctrl.rate_ff_radps = rate_ff_radps or (0.0, 0.0, 0.0)
        self.mode = "attitude"

    def set_attitude_target_euler(self, roll_rad: float, pitch_rad: float, yaw_rad: float,
                                  thrust_norm: float) -> None:
        self.set_attitude_target(quat.from_euler(roll_rad, pitch_rad, yaw_rad), thrust_norm)

    def set_velocity_target(self, vel_ned_mps: tuple, yaw_rad: float | None = None) -> None:
        if not self.armed:
            return
        if self.mode not in ("velocity", "position"):
            self._seed_position_loop()
        self.pos_sp_ned_m = None
        self.vel_ff_ned_mps = tuple(vel_ned_mps)
        if yaw_rad is not None and math.isfinite(yaw_rad):
            self.yaw_sp_rad = yaw_rad
        self.mode = "velocity"

    def set_position_target(self, pos_ned_m: tuple, yaw_rad: float | None = None,
                            vel_ff_ned_mps: tuple = (0.0, 0.0, 0.0)) -> None:
        if not self.armed:
            return
        if self.mode not in ("velocity", "position"):
            self._seed_position_loop()
        self.pos_sp_ned_m = tuple(pos_ned_m)
        self.vel_ff_ned_mps = tuple(vel_ff_ned_mps)
        if yaw_rad is not None and math.isfinite(yaw_rad):
            self.yaw_sp_rad = yaw_rad
        self.mode = "position"

    def _seed_position_loop(self) -> None:
        """Entering position/velocity control: start from the current heading, fresh integrators."""
        self.pos_ctrl.reset()
        self.att_ctrl.rate_ff_radps = (0.0, 0.0, 0.0)
        self.yaw_sp_rad = self.euler_est_rad[2]

    # ------------------------------------------------------------------ estimates
    @property
    def state(self):
        """True :class:`~sitl.physics.dynamics.BodyState` (ground truth)."""
        return self.body.state

    @property
    def q_est(self) -> tuple:
        return self.att_est.q

    @property
    def euler_est_rad(self) -> tuple:
        """Roll, pitch, yaw (rad) of the attitude estimate (cached per estimator update)."""
        q = self.att_est.q
        if q is not self._euler_q:
            self._euler_q = q
            self._euler_est = quat.to_euler(q)
        return self._euler_est

    @property
    def euler_true_rad(self) -> tuple:
        return quat.to_euler(self.body.state.q)

    @property
    def hover_thrust_norm(self) -> float:
        """Current hover-thrust estimate (normalized collective)."""
        return self.hte.hover_thrust_norm

    @property
    def true_hover_thrust_norm(self) -> float:
        return self.body.mass_kg * self.g / (6.0 * self.cfg.motors.max_thrust_n)

    @property
    def landed(self) -> bool:
        """Land detector: resting on the ground for 0.2 s (or disarmed on the ground)."""
        return self.body.state.on_ground and (self.ground_time_s >= 0.2 or not self.armed)

    # ------------------------------------------------------------------ simulation
    def step(self) -> None:
        """Advance one physics step (dt_s): sensors -> control -> motors -> rigid body."""
        dt = self.dt_s
        self.step_count += 1
        self.t_s = self.step_count * dt
        if self.step_count % self.ctrl_every == 0:
            if 0.0 < self._payload_time_s <= self.t_s and not self.payload_attached:
                self.attach_payload()
            self._control_tick()
        t_sum, tx, ty, tz = self.motors.step_wrench(self.speed_target_radps)
        self.body.step(dt, t_sum, tx, ty, tz, self.wind.wind_ned_mps)
        self.ground_time_s = self.ground_time_s + dt if self.body.state.on_ground else 0.0

    def _control_tick(self) -> None:
        """Sensors, position loop (every pos_every steps), attitude/rate loop and mixer."""
        s = self.body.state
        t = self.t_s
        self.wind.update(t)
        self.imu.sample(s.rate_frd_radps, s.accel_frd_mps2, self.motors.mean_speed_fraction())
        q_est = self.att_est.update(t, s.q)
        self.rtk.update(t, s.pos_ned_m, s.vel_ned_mps)
        mode = self.mode
        landed = self.landed
        pos_tick = self.step_count % self.pos_every == 0
        if mode in ("velocity", "position") and pos_tick:
            p_est, v_est = self.rtk.compensated(s.pos_ned_m, s.vel_ned_mps)
            self.pos_est_ned_m, self.vel_est_ned_mps = p_est, v_est
            if not landed:
                self._update_hover_thrust(q_est)
            self.q_sp, self.thrust_sp_norm = self.pos_ctrl.update(
                self.pos_sp_ned_m, self.vel_ff_ned_mps, self.yaw_sp_rad, p_est, v_est,
                self.hte.hover_thrust_norm, self.pos_dt_s)
        elif mode == "attitude" and pos_tick and not landed:
            # the estimator keeps learning while an offboard peer flies attitude + thrust
            self._update_hover_thrust(q_est)

        if mode == "off":
            self.motor_cmd = [0.0] * 6
            self.att_ctrl.reset()
        elif mode == "idle":
            self.motor_cmd = [self.cfg.motors.idle_norm] * 6
            self.att_ctrl.reset()
        else:
            tau = self.att_ctrl.update(q_est, self.imu.gyro_radps, self.q_sp, self.saturated,
                                       landed and self.thrust_sp_norm < self.hte.hover_thrust_norm)
            cmd = self.mixer.mix(tau[0], tau[1], tau[2], self.thrust_sp_norm)
            self.saturated = self.mixer.saturated
            if max(cmd) >= 1.0:
                self.saturation_steps += 1
            self.motor_cmd = cmd
        self.speed_target_radps = self.motors.speed_targets(self.motor_cmd)

    def _update_hover_thrust(self, q_est: tuple) -> None:
        """Feed the hover-thrust EKF: vertical part of the thrust vs measured up-acceleration."""
        bz = quat.body_z_axis(q_est)
        thrust_up = self.thrust_sp_norm * bz[2]
        a_ned = quat.rotate(q_est, self.imu.accel_mps2)
        accel_up = -(a_ned[2] + self.g)
        self.hte.update(thrust_up, accel_up, self.pos_dt_s, self.g)

    def run_for(self, duration_s: float) -> None:
        self.run_until(self.t_s + duration_s)

    def run_until(self, t_end_s: float) -> None:
        n = int(round((t_end_s - self.t_s) / self.dt_s))
        for _ in range(max(n, 0)):
            self.step()
