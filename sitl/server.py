"""The SITL server: an :class:`~sitl.commander.Autopilot` behind PX4-style MAVLink UDP links.

One thread, one loop (``SitlServer.run``): read every link without blocking, handle messages,
advance simulated time, emit the telemetry streams that fell due, pace against the wall clock.

Time: all MAVLink time stamps are simulated time (``time_boot_ms = t_sim``). Pacing is either
``speed`` x real time (a float; ``math.inf`` = as fast as possible) or lockstep (see
sitl/README.md): once a peer streams setpoints, the server advances ``lockstep_period_s``,
sends that step's telemetry followed by a SYSTEM_TIME marker, and waits for the next setpoint;
after ``lockstep_timeout_s`` of wall time without one it free-runs at ``speed`` until setpoints
resume.
"""

from __future__ import annotations

import heapq
import itertools
import math
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

from . import codec
from .codec import MAV
from .commander import Autopilot, custom_mode_of, mode_of_main_sub
from .config import load_vehicle
from .link import UdpLink, wait_readable
from .params import ParamStore
from .sensors import ned_to_geodetic
from .signing import SigningConfig
from .vehicle import Vehicle

COMPONENT_ID = 1
# signing link ids (the signature's stream id): one per link, so a receiver sees the vehicle's
# two links as two signing streams, each with its own strictly increasing timestamps
OFFBOARD_LINK_ID = 0
GCS_LINK_ID = 1
FREE_RUN_CHUNK_S = 0.01
LOCKSTEP_RESEND_S = 0.05         # wall: repeat the batch terminator while waiting for a reply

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

DROP_COUNTERS = ("rx_bad_crc", "rx_garbage", "rx_oversize", "rx_nan", "rx_wrong_target",
                 "rx_bad_setpoint", "rx_unsupported", "rx_handler_error", "rx_unsigned",
                 "rx_bad_signature")

# short labels for the 50-character STATUSTEXT report ("rx drop crc=1 junk=3 ...")
DROP_LABELS = {"rx_bad_crc": "crc", "rx_garbage": "junk", "rx_oversize": "big", "rx_nan": "nan",
               "rx_wrong_target": "tgt", "rx_bad_setpoint": "badsp", "rx_unsupported": "unsup",
               "rx_handler_error": "err", "rx_unsigned": "unsig", "rx_bad_signature": "badsig"}


@dataclass
class SitlOptions:
    """Everything the CLI can set. Ports default to PX4's for ``instance``."""

    vehicle: str | None = None
    seed: int = 0
    instance: int = 0
    speed: float = 1.0                      # x real time; math.inf: as fast as possible
    lockstep: bool = False
    lockstep_period_s: float = 0.02
    lockstep_timeout_s: float = 0.2
    lockstep_start_timeout_s: float = 1.0   # wall: how long t = 0 waits for a first setpoint
    bind_host: str = "0.0.0.0"
    remote_host: str = "127.0.0.1"
    offboard_local_port: int | None = None  # default 14580 + N
    offboard_remote_port: int | None = None  # default 14540 + N
    gcs_local_port: int | None = None       # default 18570 + N
    gcs_remote_port: int | None = 14550     # None: no GCS link
    duration_s: float | None = None         # stop after this much simulated time
    payload_at_s: float | None = None       # attach the payload at this sim time (0: start)
    mass_kg: float | None = None
    cg_offset_m: tuple | None = None
    wind_ned_mps: tuple | None = None
    gust_sigma_mps: float | None = None
    payload_mass_kg: float | None = None    # payload mass; inertia scales with it
    params: dict = field(default_factory=dict)
    signing_key_file: str | None = None     # 32/40-byte key file: sign and require signing
    quiet: bool = False
    announce: bool = True                   # print the "SITL ready" line

    def ports(self) -> dict[str, int]:
        n = self.instance
        def pick(value: int | None, default: int) -> int:
            return default if value is None else value      # 0 is valid: the OS picks
        return {
            "offboard_local": pick(self.offboard_local_port, 14580 + n),
            "offboard_remote": pick(self.offboard_remote_port, 14540 + n),
            "gcs_local": pick(self.gcs_local_port, 18570 + n),
            "gcs_remote": self.gcs_remote_port,
        }


def build_autopilot(opts: SitlOptions) -> Autopilot:
    """Vehicle file + CLI overrides -> Autopilot (validated like the file)."""
    cfg = load_vehicle(opts.vehicle)
    changes: dict = {}
    if opts.mass_kg is not None:
        changes.setdefault("body", {})["mass_kg"] = opts.mass_kg
    if opts.cg_offset_m is not None:
        changes.setdefault("body", {})["cg_offset_m"] = list(opts.cg_offset_m)
    if opts.payload_at_s is not None:
        changes.setdefault("payload", {})["attach_time_s"] = opts.payload_at_s
    if opts.payload_mass_kg is not None:
        # same shape and mounting as the file's payload: inertia in proportion to the mass
        p = cfg.payload
        k = opts.payload_mass_kg / p.mass_kg if p.mass_kg > 0 else 0.0
        changes.setdefault("payload", {}).update(
            mass_kg=opts.payload_mass_kg, inertia_kg_m2=[k * i for i in p.inertia_kg_m2])
    if opts.wind_ned_mps is not None:
        changes.setdefault("wind", {})["steady_ned_mps"] = list(opts.wind_ned_mps)
    if opts.gust_sigma_mps is not None:
        changes.setdefault("wind", {})["gust_sigma_mps"] = opts.gust_sigma_mps
    if changes:
        cfg = cfg.with_changes(**changes)
    params = ParamStore()
    ap = Autopilot(Vehicle(cfg, seed=opts.seed), params)
    for k, v in opts.params.items():
        if not ap.set_param(k, float(v)):
            raise ValueError(f"parameter {k}={v}: unknown, read-only or out of range")
    return ap


class _Stream:
    __slots__ = ("name", "interval_s", "default_interval_s", "next_s", "version")

    def __init__(self, name: str, rate_hz: float):
        self.name = name
        self.interval_s = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self.default_interval_s = self.interval_s
        self.next_s = 0.0
        self.version = 0          # bumped when the interval changes: stale heap entries skip


class SitlServer:
    def __init__(self, opts: SitlOptions, autopilot: Autopilot | None = None):
        self.opts = opts
        # the key first: a bad key file must fail before any port is bound
        self.signing = (SigningConfig.from_file(opts.signing_key_file)
                        if opts.signing_key_file else None)
        self.ap = autopilot or build_autopilot(opts)
        self.v = self.ap.vehicle
        self.system_id = opts.instance + 1
        ports = opts.ports()
        self.links: list[UdpLink] = []
        self.offboard = UdpLink("offboard", opts.bind_host, ports["offboard_local"],
                                (opts.remote_host, ports["offboard_remote"]), self.system_id,
                                signing=self.signing, link_id=OFFBOARD_LINK_ID)
        self.links.append(self.offboard)
        self.streams: dict[UdpLink, dict[str, _Stream]] = {
            self.offboard: {n: _Stream(n, r) for n, r in ONBOARD_RATES_HZ.items()}}
        self.gcs: UdpLink | None = None
        if ports["gcs_remote"] is not None:
            self.gcs = UdpLink("gcs", opts.bind_host, ports["gcs_local"],
                               (opts.remote_host, ports["gcs_remote"]), self.system_id,
                               signing=self.signing, link_id=GCS_LINK_ID)
            self.links.append(self.gcs)
            self.streams[self.gcs] = {n: _Stream(n, r) for n, r in GCS_RATES_HZ.items()}
        self.counters: Counter = Counter()
        self.stop_event = threading.Event()
        self.ready_event = threading.Event()
        self._next_due_s = 0.0
        # min-heap of (due time, tie-break, link, stream, version): only due streams are touched
        self._heap: list = []
        self._tie = itertools.count()
        for link, streams in self.streams.items():
            for st in streams.values():
                self._schedule(link, st)
        self._msg_cursor = 0
        self._drops_reported = 0
        self._drops_report_t = -1e9
        self.lockstep_engaged = False
        self._sp_since_step = False
        self._batch_ms = -1_000_000           # time_boot_ms of the last lockstep batch
        self._sp_seen_count = 0
        self.wall_start = time.monotonic()
        self.last_handler_error = ""

    # ------------------------------------------------------------------ public API
    def drop_counters(self) -> dict[str, int]:
        """Malformed/hostile input counters, summed over links and the message handlers."""
        total: Counter = Counter()
        for link in self.links:
            total.update(link.counters)
        total.update(self.counters)
        return {k: int(total[k]) for k in (*DROP_COUNTERS, "rx_messages", "rx_datagrams",
                                           "tx_packets", "lockstep_steps", "lockstep_timeouts",
                                           "lockstep_stale", "lockstep_resends")}

    def stop(self) -> None:
        self.stop_event.set()

    def close(self) -> None:
        for link in self.links:
            link.close()

    @property
    def t_s(self) -> float:
        return self.v.t_s

    # ------------------------------------------------------------------ main loop
    def run(self) -> None:
        """Serve until stop() or duration_s of simulated time; always closes the sockets."""
        try:
            self._run()
        finally:
            self.close()

    def _run(self) -> None:
        o = self.opts
        speed = o.speed if o.speed > 0 else math.inf
        anchor_wall = time.monotonic()
        anchor_sim = self.t_s
        self._emit_due()
        self.ready_event.set()
        if o.announce:           # the start-up handshake SitlProcess waits for (even if quiet)
            p = o.ports()
            print(f"SITL ready: sysid {self.system_id}, offboard udp {self.offboard.local_port}"
                  f" -> {p['offboard_remote']}, gcs "
                  f"{self.gcs.local_port if self.gcs else '-'} -> {p['gcs_remote']}, "
                  f"speed {'max' if math.isinf(speed) else speed}, "
                  f"lockstep {'on' if o.lockstep else 'off'}"
                  f"{', signing required' if self.signing else ''}", flush=True)
        wait_started = time.monotonic()
        starting = False
        if o.lockstep:
            # locked from t = 0: a client that answers from the first batch gets a run that
            # depends only on the seed and its own setpoints (reproducible)
            self.lockstep_engaged = starting = True
            self._end_batch()
        last_resend = wait_started
        while not self.stop_event.is_set():
            if o.duration_s is not None and self.t_s >= o.duration_s - 1e-9:
                break
            self._service()
            if o.lockstep and self.lockstep_engaged:
                if self._sp_since_step:
                    self._sp_since_step = False
                    starting = False
                    self._advance(o.lockstep_period_s)
                    self._end_batch()
                    self.counters["lockstep_steps"] += 1
                    wait_started = last_resend = time.monotonic()
                    continue
                now = time.monotonic()
                limit = o.lockstep_start_timeout_s if starting else o.lockstep_timeout_s
                remaining = wait_started + limit - now
                if remaining <= 0.0:
                    # dead or slow client: free-run so sim-time failsafes still happen
                    self.lockstep_engaged = starting = False
                    self.counters["lockstep_timeouts"] += 1
                    anchor_wall, anchor_sim = time.monotonic(), self.t_s
                    continue
                if now - last_resend >= LOCKSTEP_RESEND_S:
                    # the batch terminator (or the reply) may have been lost: say it again;
                    # a duplicate reply is stale and does not release a second step
                    last_resend = now
                    self._end_batch(with_heartbeat=starting)
                    self.counters["lockstep_resends"] += 1
                wait_readable(self.links, min(remaining, LOCKSTEP_RESEND_S))
                continue
            # free run at `speed`
            if o.lockstep and self._sp_since_step:
                self.lockstep_engaged = True       # setpoints (re)appeared: lock on
                continue
            if not math.isinf(speed):
                deadline = anchor_wall + (self.t_s + FREE_RUN_CHUNK_S - anchor_sim) / speed
                now = time.monotonic()
                if deadline - now > 0.5 or now - deadline > 0.5:
                    anchor_wall, anchor_sim = now, self.t_s     # no catch-up bursts
                    deadline = now + FREE_RUN_CHUNK_S / speed
                while not self.stop_event.is_set():
                    left = deadline - time.monotonic()
                    if left <= 0.0:
                        break
                    if wait_readable(self.links, left):
                        self._service()
                        if o.lockstep and self._sp_since_step:
                            break
                if o.lockstep and self._sp_since_step:
                    continue
            self._advance(FREE_RUN_CHUNK_S)

    def _advance(self, duration_s: float) -> None:
        """Step the autopilot for duration_s of simulated time, emitting streams on time."""
        ap = self.ap
        n = int(round(duration_s / self.v.dt_s))
        for _ in range(n):
            ap.step()
            if self.v.t_s + 1e-9 >= self._next_due_s:
                self._emit_due()
        self._flush_statustext()
        self._report_drops()

    def _end_batch(self, with_heartbeat: bool = False) -> None:
        """Lockstep batch terminator: SYSTEM_TIME with time_boot_ms = the step's end."""
        self._batch_ms = self._boot_ms()
        for link in self.links:
            if with_heartbeat:         # waiting at t = 0: let a late client discover us
                link.send(self.encode(link.mav, "HEARTBEAT"))
            link.send_msg(link.mav.system_time_encode(0, self._boot_ms()))

    def _service(self) -> None:
        for link in self.links:
            for msg, addr in link.poll():
                try:
                    self._handle(link, msg, addr)
                except Exception as e:          # never let input crash the simulation
                    self.counters["rx_handler_error"] += 1
                    self.last_handler_error = f"{msg.get_type()}: {e!r}"
                    if not self.opts.quiet:
                        print(f"SITL: handler error on {msg.get_type()}: {e!r}", file=sys.stderr)

    # ------------------------------------------------------------------ telemetry
    def _boot_ms(self) -> int:
        return int(self.t_s * 1000.0 + 1e-6)

    def _schedule(self, link: UdpLink, st: _Stream) -> None:
        if math.isfinite(st.next_s):
            heapq.heappush(self._heap, (st.next_s, next(self._tie), link, st, st.version))

    def _emit_due(self) -> None:
        """Send every stream whose sim-time deadline has passed, reschedule it."""
        t = self.t_s + 1e-9
        h = self._heap
        while h and h[0][0] <= t:
            _, _, link, st, version = heapq.heappop(h)
            if version != st.version:
                continue
            self._send_stream(link, st.name)
            st.next_s += st.interval_s
            if st.next_s < t:                 # fell behind (e.g. interval shortened)
                st.next_s = t + st.interval_s
            self._schedule(link, st)
        self._next_due_s = h[0][0] if h else math.inf
        for link in self.links:
            link.flush()

    def _send_stream(self, link: UdpLink, name: str) -> None:
        if name == "SYSTEM_TIME" and self.lockstep_engaged:
            return          # in lockstep the batch terminator is the only SYSTEM_TIME
        data = self.encode(link.mav, name)
        if data is not None:
            link.queue(data)

    def encode(self, mav, name: str) -> bytes | None:
        """Encode one telemetry message from the current simulated state (advances seq)."""
        m = self._message(mav, name)
        if m is None or isinstance(m, bytes):
            return m
        return codec.pack(mav, m)

    def _message(self, mav, name: str):
        """A pymavlink message (or, for the high-rate streams, ready frame bytes)."""
        v, ap = self.v, self.ap
        ms = self._boot_ms()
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
            p, vel = v.rtk.pos_ned_m, v.rtk.vel_ned_mps
            s = v.cfg.sensors
            lat, lon, alt = ned_to_geodetic(p, s.home_lat_deg, s.home_lon_deg, s.home_alt_m)
            gs = math.hypot(vel[0], vel[1])
            cog = (math.degrees(math.atan2(vel[1], vel[0])) % 360.0) if gs > 0.2 else 0.0
            eph = max(1, int(s.rtk_pos_noise_m * 100))
            return mav.gps_raw_int_encode(
                int(v.rtk.sample_time_s * 1e6), s.gps_fix_type, int(lat * 1e7), int(lon * 1e7),
                int(alt * 1000), eph, eph, int(gs * 100), int(cog * 100) % 36000,
                s.gps_satellites, int(alt * 1000), int(s.rtk_pos_noise_m * 1000),
                int(s.rtk_pos_noise_m * 1000), int(s.rtk_vel_noise_mps * 1000), 0)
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
            if self.t_s >= ap.settle_time_s and v.landed and not ap.armed:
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
                                            int(self.t_s * 1e6))
        if name == "ALTITUDE":
            z = v.rtk.pos_ned_m[2]
            amsl = v.cfg.sensors.home_alt_m - z
            return mav.altitude_encode(int(self.t_s * 1e6), amsl, amsl, -z, -z, math.nan,
                                       -z)
        if name == "SYSTEM_TIME":
            return mav.system_time_encode(0, ms)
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
            return mav.highres_imu_encode(int(self.t_s * 1e6), a[0], a[1], a[2], g[0], g[1], g[2],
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

    def _flush_statustext(self) -> None:
        msgs = self.ap.messages
        while self._msg_cursor < len(msgs):
            sev, text = msgs[self._msg_cursor]
            self._msg_cursor += 1
            self._statustext(sev, text)
        if self._msg_cursor > 10:            # keep the commander's list short
            del msgs[:self._msg_cursor]
            self._msg_cursor = 0

    def _statustext(self, severity: int, text: str) -> None:
        for link in self.links:
            link.send_msg(link.mav.statustext_encode(severity, text.encode()[:50]))

    def _report_drops(self) -> None:
        """STATUSTEXT with the drop counters when they change (at most once per sim second)."""
        if self.t_s - self._drops_report_t < 1.0:
            return
        self._drops_report_t = self.t_s
        d = self.drop_counters()
        total = sum(d[k] for k in DROP_COUNTERS)
        if total != self._drops_reported:
            self._drops_reported = total
            short = " ".join(f"{DROP_LABELS[k]}={d[k]}" for k in DROP_COUNTERS if d[k])
            self._statustext(MAV.MAV_SEVERITY_WARNING, f"rx drop {short}"[:50])

    # ------------------------------------------------------------------ input
    def _handle(self, link: UdpLink, msg, addr: tuple) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            # a GCS or a companion (on a vehicle, the companion shares our system id: component 191)
            if (msg.get_srcSystem(), msg.get_srcComponent()) != (self.system_id, COMPONENT_ID):
                self.ap.peer_heartbeat()
            return
        if t in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG",
                 "COMMAND_INT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET",
                 "SET_MODE"):
            if not codec.target_matches(msg, self.system_id, COMPONENT_ID):
                self.counters["rx_wrong_target"] += 1
                return
        if t == "SET_ATTITUDE_TARGET":
            self._on_setpoint(msg, lambda: codec.decode_attitude_target(
                msg, self.v.q_sp, self.v.thrust_sp_norm))
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg, lambda: codec.decode_position_target(
                msg, self.v.euler_est_rad[2]))
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(link, msg, addr)
        elif t == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.ap.params.names):
                self._send_param(link, addr, name, i)
        elif t == "PARAM_REQUEST_READ":
            self._on_param_read(link, msg, addr)
        elif t == "PARAM_SET":
            self._on_param_set(link, msg, addr)
        elif t == "SET_MODE":
            mode = mode_of_main_sub((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
            if mode is not None:
                self.ap.set_mode(mode)
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                link.send_msg_to(link.mav.timesync_encode(int(self.t_s * 1e9), msg.ts1), addr)
        else:
            self.counters["rx_ignored"] += 1

    def _on_setpoint(self, msg, decode) -> None:
        try:
            sp = decode()
        except codec.SetpointError as e:
            self.counters[e.counter] += 1
            return
        self.ap.offboard_setpoint(sp)
        if self._is_stale_reply(msg.time_boot_ms):
            self.counters["lockstep_stale"] += 1     # a 2nd reply to an earlier batch
        else:
            self._sp_since_step = True

    def _is_stale_reply(self, stamp_ms: int) -> bool:
        """Lockstep: a setpoint stamped with an earlier batch's time does not release a step.

        A client answering every batch echoes its SYSTEM_TIME time_boot_ms; extra replies to
        a batch (e.g. one per ATTITUDE) then arrive stamped with an older batch time and must
        not advance time a second time. Stamp 0 (or any other clock) always releases.
        """
        if not self.lockstep_engaged or stamp_ms == 0:
            return False
        period_ms = self.opts.lockstep_period_s * 1000.0
        # an older batch is at least one period back; half a period of slack absorbs clients
        # that truncate (int(4.18 * 1000) == 4179)
        return self._batch_ms - 3.0 * period_ms <= stamp_ms <= self._batch_ms - 0.5 * period_ms

    # ------------------------------------------------------------------ commands
    def _ack(self, link: UdpLink, addr: tuple, msg, command: int, result: int) -> None:
        link.send_msg_to(link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                 msg.get_srcComponent()), addr)

    def _on_command(self, link: UdpLink, msg, addr: tuple) -> None:
        cmd = msg.command
        if msg.get_type() == "COMMAND_INT":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                 msg.param7)
        ok, denied, temp, unsup = (MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_DENIED,
                                   MAV.MAV_RESULT_TEMPORARILY_REJECTED, MAV.MAV_RESULT_UNSUPPORTED)
        ap = self.ap
        int_params = _INT_PARAMS.get(cmd, 0)
        if int_params and not all(math.isfinite(v) and abs(v) < 2**31 for v in p[:int_params]):
            self.counters["rx_nan"] += 1                 # NaN/inf where an integer is needed
            self._ack(link, addr, msg, cmd, denied)
            return
        if cmd == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - 21196) < 0.5
            if p[0] >= 0.5:
                accepted, reason = ap.arm(force)
                res = ok if accepted else (temp if "settled" in reason else denied)
            else:
                accepted, _ = ap.disarm(force)
                res = ok if accepted else denied
        elif cmd == MAV.MAV_CMD_DO_SET_MODE:
            sub = p[2] if math.isfinite(p[2]) and abs(p[2]) < 256 else 0
            mode = mode_of_main_sub(p[1], sub) if int(p[0]) & 1 else None
            if mode is None:
                res = unsup
            else:
                res = ok if ap.set_mode(mode)[0] else denied
        elif cmd == MAV.MAV_CMD_NAV_TAKEOFF:
            res = ok if ap.takeoff(p[6] if math.isfinite(p[6]) else None)[0] else denied
        elif cmd == MAV.MAV_CMD_NAV_LAND:
            res = ok if ap.land()[0] else denied
        elif cmd == MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            res = ok if ap.rtl()[0] else denied
        elif cmd == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_interval(link, int(p[0]), p[1])
        elif cmd == MAV.MAV_CMD_REQUEST_MESSAGE:
            res = self._request_message(link, addr, int(p[0]))
        elif cmd == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(link, addr, msg, cmd, ok)
            link.send_to(self.encode(link.mav, "AUTOPILOT_VERSION"), addr)
            return
        elif cmd == MAV.MAV_CMD_GET_HOME_POSITION:
            res = self._request_message(link, addr, MSG_IDS["HOME_POSITION"])
        else:
            res = unsup
        self._ack(link, addr, msg, cmd, res)
        if cmd == MAV.MAV_CMD_REQUEST_MESSAGE and res == ok:
            link.send_to(self.encode(link.mav, NAMES_BY_ID[int(p[0])]), addr)

    def _set_interval(self, link: UdpLink, msg_id: int, interval_us: float) -> int:
        name = NAMES_BY_ID.get(msg_id)
        streams = self.streams[link]
        if name is None or name not in streams or not math.isfinite(interval_us):
            return MAV.MAV_RESULT_UNSUPPORTED
        s = streams[name]
        if interval_us < 0:
            s.interval_s = math.inf
        elif interval_us == 0:
            s.interval_s = s.default_interval_s
        else:
            s.interval_s = max(interval_us * 1e-6, self.v.dt_s)
        s.next_s = self.t_s + s.interval_s            # inf when disabled
        s.version += 1
        self._schedule(link, s)
        self._next_due_s = self._heap[0][0] if self._heap else math.inf
        return MAV.MAV_RESULT_ACCEPTED

    def _request_message(self, link: UdpLink, addr: tuple, msg_id: int) -> int:
        if msg_id not in NAMES_BY_ID:
            return MAV.MAV_RESULT_UNSUPPORTED
        return MAV.MAV_RESULT_ACCEPTED      # sent right after the ACK by _on_command

    # ------------------------------------------------------------------ parameters
    def _send_param(self, link: UdpLink, addr: tuple, name: str, index: int) -> None:
        self.ap.refresh_readonly_params()
        params = self.ap.params
        link.send_msg_to(link.mav.param_value_encode(name.encode(), params[name],
                                                 MAV.MAV_PARAM_TYPE_REAL32, len(params.names),
                                                 index), addr)

    def _on_param_read(self, link: UdpLink, msg, addr: tuple) -> None:
        params = self.ap.params
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(params.names):
                name = params.names[msg.param_index]
            else:
                return
        if name in params:
            self._send_param(link, addr, name, params.index(name))

    def _on_param_set(self, link: UdpLink, msg, addr: tuple) -> None:
        name = _param_name(msg.param_id)
        if name not in self.ap.params:
            self.counters["rx_unknown_param"] += 1
            return
        if not self.ap.set_param(name, float(msg.param_value)):
            self._statustext(MAV.MAV_SEVERITY_WARNING, f"param {name}: rejected")
        # PX4 answers with the (possibly unchanged) current value
        self._send_param(link, addr, name, self.ap.params.index(name))


def _param_name(pid) -> str:
    if isinstance(pid, bytes):
        pid = pid.decode(errors="replace")
    return pid.split("\x00", 1)[0].strip()


_ZERO_Q = (0.0, 0.0, 0.0, 0.0)
# commands whose first n parameters must be finite integers
# (MAVSDK sends NaN in unused parameters, e.g. ARM_DISARM param2: those stay allowed)
_INT_PARAMS = {MAV.MAV_CMD_DO_SET_MODE: 2, MAV.MAV_CMD_SET_MESSAGE_INTERVAL: 1,
               MAV.MAV_CMD_REQUEST_MESSAGE: 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM: 1}


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(v)))
