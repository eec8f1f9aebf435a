"""Sensor models: IMU with vibration, attitude estimate, delayed RTK position/velocity, GPS info.

All randomness comes from a :class:`NoiseSource` built on one ``numpy.random.Generator``, so a
seed makes a run repeatable. Normals are drawn in blocks (drawing one at a time from numpy costs
about 1 us per call, more than the rest of a physics step's arithmetic).

* IMU: ``gyro = w + n_g + n_vib,g``, ``accel = f + n_a + n_vib,a``; the vibration part scales with
  the mean rotor speed fraction (rotor imbalance grows with speed).
* attitude estimate: the true attitude rotated by a small error whose roll/pitch/yaw follow a
  first-order Gauss-Markov process (std ``attitude_noise_rad``, time constant
  ``attitude_noise_tau_s``), standing in for EKF2's slowly wandering tilt error.
* RTK: sampled at ``rtk_rate_hz`` with white noise, delivered ``rtk_latency_s`` late (the paper's
  t_d). Each sample also stores the truth at its sample time, so a delay-compensated estimate
  ``x_now ~= x_rtk,delayed + (x_true,now - x_true,then)`` is available: this is what an ideal
  EKF output predictor (IMU propagation over the delay horizon) gives; the onboard position hold
  uses it, the MAVLink position messages carry the delayed RTK solution.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from . import quat
from .config import Sensors as SensorCfg

_BLOCK = 4096


class NoiseSource:
    """Standard normal numbers from a seeded numpy Generator, handed out one by one."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self._buf: list[float] = []
        self._i = 0

    def normal(self) -> float:
        if self._i >= len(self._buf):
            self._refill()
        v = self._buf[self._i]
        self._i += 1
        return v

    def normals(self, n: int) -> list[float]:
        """n standard normals at once (cheaper than n calls to :meth:`normal`)."""
        if self._i + n > len(self._buf):
            self._refill()
        i = self._i
        self._i = i + n
        return self._buf[i:i + n]

    def _refill(self) -> None:
        self._buf = self.rng.standard_normal(_BLOCK).tolist()
        self._i = 0


class Imu:
    def __init__(self, cfg: SensorCfg, noise: NoiseSource):
        self.cfg = cfg
        self.noise = noise
        self.gyro_radps = (0.0, 0.0, 0.0)
        self.accel_mps2 = (0.0, 0.0, -9.81)

    def sample(self, rate_true: tuple, accel_true: tuple, rotor_speed_fraction: float) -> None:
        """Noisy gyro (rad/s) and accelerometer (m/s^2, specific force) in FRD."""
        c = self.cfg
        n0, n1, n2, n3, n4, n5 = self.noise.normals(6)
        sg = c.gyro_noise_radps + c.vibration_gyro_radps * rotor_speed_fraction
        sa = c.accel_noise_mps2 + c.vibration_accel_mps2 * rotor_speed_fraction
        self.gyro_radps = (rate_true[0] + sg * n0, rate_true[1] + sg * n1, rate_true[2] + sg * n2)
        self.accel_mps2 = (accel_true[0] + sa * n3, accel_true[1] + sa * n4,
                           accel_true[2] + sa * n5)


class AttitudeEstimate:
    """True attitude with a Gauss-Markov rotation error, updated at ``update_hz``."""

    def __init__(self, cfg: SensorCfg, noise: NoiseSource, update_hz: float = 50.0):
        self.noise = noise
        self.sigma = cfg.attitude_noise_rad
        self.dt = 1.0 / update_hz
        self.a = math.exp(-self.dt / cfg.attitude_noise_tau_s)
        self.b = self.sigma * math.sqrt(1.0 - self.a * self.a)
        self.err_rad = [0.0, 0.0, 0.0]
        self.q_err = quat.IDENTITY
        self._t_next = 0.0
        self.q = quat.IDENTITY
        # fault injection (sitl/faults/injector.py): a fixed roll/pitch bias and extra white noise
        self.fault_bias_rad = (0.0, 0.0)
        self.fault_noise_rad = 0.0
        self.fault_noise: NoiseSource | None = None
        self._fault_active = False
        self._q_bias = quat.IDENTITY

    def set_fault(self, bias_rad: tuple = (0.0, 0.0), noise_rad: float = 0.0,
                  noise: NoiseSource | None = None) -> None:
        """Estimate error on top of the Gauss-Markov one: roll/pitch ``bias_rad`` and white
        noise of std ``noise_rad`` per axis (roll, pitch), drawn from ``noise`` every update."""
        self.fault_bias_rad = (float(bias_rad[0]), float(bias_rad[1]))
        self.fault_noise_rad = float(noise_rad)
        if noise is not None:
            self.fault_noise = noise
        self._q_bias = quat.from_euler(self.fault_bias_rad[0], self.fault_bias_rad[1], 0.0)
        self._fault_active = (self.fault_bias_rad != (0.0, 0.0)
                              or (self.fault_noise_rad > 0.0 and self.fault_noise is not None))

    def update(self, t_s: float, q_true: tuple) -> tuple:
        if self.sigma > 0.0 and t_s >= self._t_next:
            self._t_next = t_s + self.dt
            n = self.noise.normal
            e = self.err_rad
            for i in range(3):
                e[i] = self.a * e[i] + self.b * n()
            self.q_err = quat.from_euler(e[0], e[1], e[2])
        self.q = quat.mul(q_true, self.q_err) if self.sigma > 0.0 else q_true
        if self._fault_active:
            self.q = quat.mul(self.q, self._fault_q())
        return self.q

    def _fault_q(self) -> tuple:
        a = self.fault_noise_rad
        if a > 0.0 and self.fault_noise is not None:
            n0, n1 = self.fault_noise.normals(2)
            return quat.from_euler(self.fault_bias_rad[0] + a * n0,
                                   self.fault_bias_rad[1] + a * n1, 0.0)
        return self._q_bias


class Rtk:
    """Delayed, noisy RTK position/velocity and a delay-compensated estimate (module doc)."""

    def __init__(self, cfg: SensorCfg, noise: NoiseSource):
        self.cfg = cfg
        self.noise = noise
        self.period_s = 1.0 / cfg.rtk_rate_hz
        self.latency_s = cfg.rtk_latency_s
        self._t_next = 0.0
        self._queue: deque = deque()
        zero = (0.0, 0.0, 0.0)
        # delivered (delayed) sample: time stamp of the measurement, measurement, truth then
        self.sample_time_s = 0.0
        self.pos_ned_m = zero
        self.vel_ned_mps = zero
        self._true_pos_then = zero
        self._true_vel_then = zero
        self.new_sample = False
        # fault injection: offsets added to the delivered solution (an RTK jump)
        self.offset_pos_m = zero
        self.offset_vel_mps = zero
        self._raw_pos = zero
        self._raw_vel = zero

    @property
    def true_pos_then_m(self) -> tuple:
        """The true position at the delivered sample's time (what a perfect receiver saw)."""
        return self._true_pos_then

    @property
    def true_vel_then_mps(self) -> tuple:
        return self._true_vel_then

    def set_offset(self, pos_m: tuple, vel_mps: tuple) -> None:
        """Add these offsets to the delivered solution from now on (the current one included):
        the MAVLink position messages and the onboard delay-compensated estimate both move."""
        self.offset_pos_m = tuple(float(x) for x in pos_m)
        self.offset_vel_mps = tuple(float(x) for x in vel_mps)
        self._apply_offset()

    def _apply_offset(self) -> None:
        op, ov, p, v = self.offset_pos_m, self.offset_vel_mps, self._raw_pos, self._raw_vel
        if op == (0.0, 0.0, 0.0) and ov == (0.0, 0.0, 0.0):
            self.pos_ned_m, self.vel_ned_mps = p, v       # no fault: the solution untouched
            return
        self.pos_ned_m = (p[0] + op[0], p[1] + op[1], p[2] + op[2])
        self.vel_ned_mps = (v[0] + ov[0], v[1] + ov[1], v[2] + ov[2])

    def update(self, t_s: float, pos_true: list, vel_true: list) -> None:
        """Take a sample when due; deliver the newest sample older than the latency."""
        self.new_sample = False
        if t_s + 1e-9 >= self._t_next:
            self._t_next += self.period_s
            if self._t_next < t_s:
                self._t_next = t_s + self.period_s
            n = self.noise.normal
            sp, sv = self.cfg.rtk_pos_noise_m, self.cfg.rtk_vel_noise_mps
            tp = (pos_true[0], pos_true[1], pos_true[2])
            tv = (vel_true[0], vel_true[1], vel_true[2])
            meas_p = (tp[0] + sp * n(), tp[1] + sp * n(), tp[2] + sp * n())
            meas_v = (tv[0] + sv * n(), tv[1] + sv * n(), tv[2] + sv * n())
            self._queue.append((t_s, meas_p, meas_v, tp, tv))
        q = self._queue
        while q and q[0][0] <= t_s - self.latency_s + 1e-9:
            (self.sample_time_s, self._raw_pos, self._raw_vel,
             self._true_pos_then, self._true_vel_then) = q.popleft()
            self.new_sample = True
        if self.new_sample:
            self._apply_offset()

    def compensated(self, pos_true: list, vel_true: list) -> tuple[tuple, tuple]:
        """Delay-compensated position (m) and velocity (m/s) estimate in NED."""
        p, v = self.pos_ned_m, self.vel_ned_mps
        tp, tv = self._true_pos_then, self._true_vel_then
        return ((p[0] + pos_true[0] - tp[0], p[1] + pos_true[1] - tp[1],
                 p[2] + pos_true[2] - tp[2]),
                (v[0] + vel_true[0] - tv[0], v[1] + vel_true[1] - tv[1], v[2] + vel_true[2] - tv[2]))


def ned_to_geodetic(pos_ned_m: tuple, lat0_deg: float, lon0_deg: float,
                    alt0_m: float) -> tuple[float, float, float]:
    """Flat-earth (local tangent plane) NED offset -> latitude, longitude (deg), altitude (m)."""
    r_earth = 6378137.0
    lat = lat0_deg + math.degrees(pos_ned_m[0] / r_earth)
    lon = lon0_deg + math.degrees(pos_ned_m[1] / (r_earth * math.cos(math.radians(lat0_deg))))
    return lat, lon, alt0_m - pos_ned_m[2]
