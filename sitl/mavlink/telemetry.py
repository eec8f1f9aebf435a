"""Telemetry: which streams fall due when (sim time), and each message encoded from the state.

* :class:`StreamScheduler`: per link, one :class:`Stream` per message at a sim-time rate (PX4's
  onboard rates on the offboard link, its normal rates on the GCS link), kept in a min-heap of
  due times so a physics step touches only the streams that fell due. SET_MESSAGE_INTERVAL
  changes one link's stream (-1 off, 0 default).
* :class:`TelemetryEncoder`: one message from the current simulated state of an
  :class:`~sitl.autopilot.commander.Autopilot`, as bytes ready to send (the high-rate streams through
  the precomputed :class:`~sitl.mavlink.codec.FastFrame` framing). All time stamps are simulated time.

No sockets here: the server queues the bytes on its links.
"""

from __future__ import annotations

import heapq
import itertools
import math

from ..autopilot.commander import Autopilot, custom_mode_of
from ..physics.sensors import ned_to_geodetic
from . import codec
from .codec import MAV

# MAV_SYS_STATUS_SENSOR bits reported present + enabled + healthy (what MAVSDK checks)
SENSOR_BITS = (
    MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | MAV.MAV_SYS_STATUS_SENSOR_3D_MAG | MAV.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | MAV.MAV_SYS_STATUS_SENSOR_GPS | MAV.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | MAV.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | MAV.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | MAV.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | MAV.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | MAV.MAV_SYS_STATUS_AHRS
    | MAV.MAV_SYS_STATUS_SENSOR_BATTERY
)

# PX4 mavlink_main.cpp, "onboard" mode rates (Hz) for the API link; "normal" for the GCS link
ONBOARD_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 5.0, "EXTENDED_SYS_STATE": 5.0, "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 30.0, "GLOBAL_POSITION_INT": 50.0,
    "GPS_RAW_INT": 10.0, "HOME_POSITION": 0.5, "ALTITUDE": 10.0, "SYSTEM_TIME": 1.0,
    "ATTITUDE_TARGET": 10.0, "HIGHRES_IMU": 0.0,     # HIGHRES_IMU: on request only
}
GCS_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 15.0,
    "ATTITUDE_QUATERNION": 5.0, "LOCAL_POSITION_NED": 5.0, "GLOBAL_POSITION_INT": 5.0,
    "GPS_RAW_INT": 1.0, "HOME_POSITION": 0.5, "ALTITUDE": 1.0, "SYSTEM_TIME": 1.0,
    "ATTITUDE_TARGET": 0.0, "HIGHRES_IMU": 0.0,
}
MSG_IDS = {name: getattr(MAV, f"MAVLINK_MSG_ID_{name}") for name in ONBOARD_RATES_HZ}
MSG_IDS["AUTOPILOT_VERSION"] = MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION
NAMES_BY_ID = {v: k for k, v in MSG_IDS.items()}

_ZERO_Q = (0.0, 0.0, 0.0, 0.0)
_UINT16_UNKNOWN = 65535


class Stream:
    __slots__ = ("name", "interval_s", "default_interval_s", "next_s", "version")

    def __init__(self, name: str, rate_hz: float):
        self.name = name
        self.interval_s = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self.default_interval_s = self.interval_s
        self.next_s = 0.0
        self.version = 0          # bumped when the interval changes: stale heap entries skip


class StreamScheduler:
    """Sim-time deadlines of every (link, stream); ``next_due_s`` is the earliest one."""

    def __init__(self):
        self.streams: dict[object, dict[str, Stream]] = {}
        # min-heap of (due time, tie-break, link, stream, version): only due streams are touched
        self._heap: list = []
        self._tie = itertools.count()
        self.next_due_s = 0.0

    def add_link(self, link, rates_hz: dict[str, float]) -> None:
        self.streams[link] = {n: Stream(n, r) for n, r in rates_hz.items()}
        for st in self.streams[link].values():
            self._schedule(link, st)
        self.next_due_s = self._heap[0][0] if self._heap else math.inf

    def _schedule(self, link, st: Stream) -> None:
        if math.isfinite(st.next_s):
            heapq.heappush(self._heap, (st.next_s, next(self._tie), link, st, st.version))

    def pop_due(self, t_s: float) -> list[tuple[object, str]]:
        """(link, stream name) of every stream due at t_s, in deadline order; rescheduled."""
        t = t_s + 1e-9
        h = self._heap
        due = []
        while h and h[0][0] <= t:
            _, _, link, st, version = heapq.heappop(h)
            if version != st.version:
                continue
            due.append((link, st.name))
            st.next_s += st.interval_s
            if st.next_s < t:                 # fell behind (e.g. interval shortened)
                st.next_s = t + st.interval_s
            self._schedule(link, st)
        self.next_due_s = h[0][0] if h else math.inf
        return due

    def set_interval(self, link, name: str, interval_us: float, t_s: float,
                     min_interval_s: float) -> bool:
        """SET_MESSAGE_INTERVAL on one link: < 0 off, 0 default, else that interval (us)."""
        streams = self.streams[link]
        if name not in streams or not math.isfinite(interval_us):
            return False
        s = streams[name]
        if interval_us < 0:
            s.interval_s = math.inf
        elif interval_us == 0:
            s.interval_s = s.default_interval_s
        else:
            s.interval_s = max(interval_us * 1e-6, min_interval_s)
        s.next_s = t_s + s.interval_s            # inf when disabled
        s.version += 1
        self._schedule(link, s)
        self.next_due_s = self._heap[0][0] if self._heap else math.inf
        return True


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(v)))


class TelemetryEncoder:
    """Telemetry messages from the autopilot's current state.

    ``withheld``: names that are not sent at all, on any link, also not on request (a sensor
    fault: the estimate is invalid). ``gps_frozen``: while set, GPS_RAW_INT reports this
    (sample time, position, fix type) with no satellites and unknown accuracy instead of the
    live RTK solution (an RTK dropout with no fix at all). ``gps_standalone``: while set,
    (fix type, position noise m, velocity noise m/s, NoiseSource): GPS_RAW_INT reports a
    standalone fix instead of the RTK one: the truth at each RTK sample's time plus white
    noise (one draw per sample, so every link sees the same fix).
    """

    def __init__(self, ap: Autopilot, system_id: int):
        self.ap = ap
        self.v = ap.vehicle
        self.system_id = system_id
        self.withheld: frozenset[str] = frozenset()
        self.gps_frozen: tuple | None = None
        self.gps_standalone: tuple | None = None
        self._standalone_sample: tuple = (None, None)

    def boot_ms(self) -> int:
        return int(self.v.t_s * 1000.0 + 1e-6)

    def encode(self, mav, name: str) -> bytes | None:
        """Encode one telemetry message from the current simulated state (advances seq).

        None for a message that is withheld or that the SITL does not produce."""
        if name in self.withheld:
            return None
        m = self.message(mav, name)
        if m is None or isinstance(m, bytes):
            return m
        return codec.pack(mav, m)

    def message(self, mav, name: str):
        """A pymavlink message (or, for the high-rate streams, ready frame bytes)."""
        v, ap = self.v, self.ap
        ms = self.boot_ms()
        t_s = v.t_s
        if name == "ATTITUDE":
            r, p, y = v.euler_est_rad
            g = v.imu.gyro_radps
            return codec.FAST_ATTITUDE.pack(mav, ms, r, p, y, g[0], g[1], g[2])
        if name == "ATTITUDE_QUATERNION":
            q = v.q_est
            g = v.imu.gyro_radps
            return codec.FAST_ATTITUDE_QUATERNION.pack(mav, ms, q[0], q[1], q[2], q[3],
                                                       g[0], g[1], g[2], _ZERO_Q)
        if name == "LOCAL_POSITION_NED":
            p, vel = v.rtk.pos_ned_m, v.rtk.vel_ned_mps
            return codec.FAST_LOCAL_POSITION_NED.pack(mav, ms, p[0], p[1], p[2],
                                                      vel[0], vel[1], vel[2])
        if name == "GLOBAL_POSITION_INT":
            p, vel = v.rtk.pos_ned_m, v.rtk.vel_ned_mps
            s = v.cfg.sensors
            lat, lon, alt = ned_to_geodetic(p, s.home_lat_deg, s.home_lon_deg, s.home_alt_m)
            hdg = math.degrees(v.euler_est_rad[2]) % 360.0
            return codec.FAST_GLOBAL_POSITION_INT.pack(
                mav, ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(-p[2] * 1000),
                _i16(vel[0] * 100), _i16(vel[1] * 100), _i16(vel[2] * 100),
                int(hdg * 100) % 36000)
        if name == "GPS_RAW_INT":
            return self._gps_raw_int(mav)
        if name == "HEARTBEAT":
            base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
            if ap.armed:
                base |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
            if ap.mode.startswith("AUTO") or ap.mode == "OFFBOARD":
                base |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED
            if ap.mode.startswith("AUTO"):
                base |= MAV.MAV_MODE_FLAG_AUTO_ENABLED
            state = MAV.MAV_STATE_ACTIVE if ap.armed else MAV.MAV_STATE_STANDBY
            if ap.failsafe_hold_since_s is not None:
                state = MAV.MAV_STATE_CRITICAL
            return mav.heartbeat_encode(MAV.MAV_TYPE_HEXAROTOR, MAV.MAV_AUTOPILOT_PX4, base,
                                        custom_mode_of(ap.mode), state)
        if name == "SYS_STATUS":
            health = SENSOR_BITS
            if t_s >= ap.settle_time_s and v.landed and not ap.armed:
                health |= MAV.MAV_SYS_STATUS_PREARM_CHECK
            elif ap.armed:
                health |= MAV.MAV_SYS_STATUS_PREARM_CHECK
            present = SENSOR_BITS | MAV.MAV_SYS_STATUS_PREARM_CHECK
            load = 200
            return mav.sys_status_encode(present, present, health, load, 24000, -1, 90,
                                         0, 0, 0, 0, 0, 0)
        if name == "EXTENDED_SYS_STATE":
            return mav.extended_sys_state_encode(MAV.MAV_VTOL_STATE_UNDEFINED,
                                                 ap.landed_state)
        if name == "HOME_POSITION":
            s = v.cfg.sensors
            return mav.home_position_encode(int(s.home_lat_deg * 1e7), int(s.home_lon_deg * 1e7),
                                            int(s.home_alt_m * 1000), 0.0, 0.0, 0.0,
                                            (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0,
                                            int(t_s * 1e6))
        if name == "ALTITUDE":
            z = v.rtk.pos_ned_m[2]
            amsl = v.cfg.sensors.home_alt_m - z
            return mav.altitude_encode(int(t_s * 1e6), amsl, amsl, -z, -z, math.nan,
                                       -z)
        if name == "SYSTEM_TIME":
            return codec.FAST_SYSTEM_TIME.pack(mav, 0, ms)
        if name == "ATTITUDE_TARGET":
            # what the onboard attitude loop is tracking: in Hold this thrust is PX4's hover
            # thrust (an offboard client can learn it from here, as from PX4)
            r = v.att_ctrl.rate_sp_radps
            return mav.attitude_target_encode(ms, 0, v.q_sp, r[0], r[1], r[2],
                                              v.thrust_sp_norm)
        if name == "HIGHRES_IMU":
            a, g = v.imu.accel_mps2, v.imu.gyro_radps
            alt = v.cfg.sensors.home_alt_m - v.state.pos_ned_m[2]
            press_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
            return mav.highres_imu_encode(int(t_s * 1e6), a[0], a[1], a[2], g[0], g[1], g[2],
                                          0.21, 0.0, 0.42, press_hpa, 0.0, alt, 25.0,
                                          0x1FFF)
        if name == "AUTOPILOT_VERSION":
            caps = (MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | MAV.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
            # flight_sw_version 1.15.0 release (major << 24 | minor << 16 | patch << 8 | type)
            return mav.autopilot_version_encode(caps, (1 << 24) | (15 << 16) | 0xFF, 0, 0, 0,
                                                [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                0x5349544C00000000 + self.system_id)
        return None

    def _gps_raw_int(self, mav):
        v = self.v
        s = v.cfg.sensors
        if self.gps_frozen is not None:
            # no new fix: the last solution's time and position, fix type as the fault says,
            # accuracy and velocity unknown (UINT16_MAX), no satellites
            sample_s, p, fix_type = self.gps_frozen
            lat, lon, alt = ned_to_geodetic(p, s.home_lat_deg, s.home_lon_deg, s.home_alt_m)
            return mav.gps_raw_int_encode(
                int(sample_s * 1e6), fix_type, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                _UINT16_UNKNOWN, _UINT16_UNKNOWN, _UINT16_UNKNOWN, _UINT16_UNKNOWN, 0,
                int(alt * 1000), 0, 0, 0, 0)
        if self.gps_standalone is not None:
            return self._gps_standalone(mav)
        p, vel = v.rtk.pos_ned_m, v.rtk.vel_ned_mps
        lat, lon, alt = ned_to_geodetic(p, s.home_lat_deg, s.home_lon_deg, s.home_alt_m)
        gs = math.hypot(vel[0], vel[1])
        cog = (math.degrees(math.atan2(vel[1], vel[0])) % 360.0) if gs > 0.2 else 0.0
        eph = max(1, int(s.rtk_pos_noise_m * 100))
        return mav.gps_raw_int_encode(
            int(v.rtk.sample_time_s * 1e6), s.gps_fix_type, int(lat * 1e7), int(lon * 1e7),
            int(alt * 1000), eph, eph, int(gs * 100), int(cog * 100) % 36000,
            s.gps_satellites, int(alt * 1000), int(s.rtk_pos_noise_m * 1000),
            int(s.rtk_pos_noise_m * 1000), int(s.rtk_vel_noise_mps * 1000), 0)

    def _gps_standalone(self, mav):
        """A standalone (non-RTK) fix: current, with metre-level position noise."""
        v = self.v
        s = v.cfg.sensors
        fix_type, sp, sv, noise = self.gps_standalone
        r = v.rtk
        t_sample, fix = self._standalone_sample
        if t_sample != r.sample_time_s:
            tp, tv = r.true_pos_then_m, r.true_vel_then_mps
            n = noise.normals(6)
            fix = ((tp[0] + sp * n[0], tp[1] + sp * n[1], tp[2] + 1.5 * sp * n[2]),
                   (tv[0] + sv * n[3], tv[1] + sv * n[4], tv[2] + sv * n[5]))
            self._standalone_sample = (r.sample_time_s, fix)
        p, vel = fix
        lat, lon, alt = ned_to_geodetic(p, s.home_lat_deg, s.home_lon_deg, s.home_alt_m)
        gs = math.hypot(vel[0], vel[1])
        cog = (math.degrees(math.atan2(vel[1], vel[0])) % 360.0) if gs > 0.2 else 0.0
        eph = max(1, min(65534, int(sp * 100)))
        return mav.gps_raw_int_encode(
            int(r.sample_time_s * 1e6), fix_type, int(lat * 1e7), int(lon * 1e7),
            int(alt * 1000), eph, min(65534, int(1.5 * eph)), int(gs * 100),
            int(cog * 100) % 36000, 9, int(alt * 1000), int(sp * 1000), int(1.5 * sp * 1000),
            int(sv * 1000), 0)
