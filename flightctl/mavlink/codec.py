"""Pure MAVLink 2 codec for the offboard client: no sockets, no clock.

Typed telemetry (and the log protocol's LOG_ENTRY, LOG_DATA) out of pymavlink messages; the
messages flightctl sends (SET_ATTITUDE_TARGET, commands, HEARTBEAT, log requests) as pymavlink
message objects, which the link frames with its own identity and sequence number
(:func:`frame`); PX4 custom modes (``custom_mode = main << 16 | sub << 24``,
px4_custom_mode.h) and the attitude quaternion (w, x, y, z; FRD body -> NED world).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

MAV = mavlink2

# Our identity on the link: a component of the vehicle we fly, so its system id (learnt from
# its first HEARTBEAT; PX4's default until then) and the companion computer's component id.
DEFAULT_SYSTEM_ID = 1
COMPANION_COMPONENT_ID = MAV.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPONENT_ID = MAV.MAV_COMP_ID_AUTOPILOT1  # 1: where commands and setpoints go

# PX4 main modes and AUTO sub modes
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}


def px4_custom_mode(name: str) -> int:
    """``custom_mode`` for a PX4 mode name like ``OFFBOARD`` or ``AUTO.LOITER``."""
    main, _, sub = name.partition(".")
    mode = PX4_MAIN[main] << 16
    if sub:
        mode |= PX4_AUTO_SUB[sub] << 24
    return mode


def px4_mode_name(custom_mode: int) -> str:
    """Inverse of :func:`px4_custom_mode`; unknown modes read ``UNKNOWN(n)``."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    for name, value in PX4_MAIN.items():
        if value == main:
            if name == "AUTO":
                for sname, svalue in PX4_AUTO_SUB.items():
                    if svalue == sub:
                        return f"AUTO.{sname}"
                return f"AUTO.UNKNOWN({sub})"
            return name
    return f"UNKNOWN({custom_mode})"


def quaternion_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """ZYX (yaw, pitch, roll) Euler angles -> unit quaternion (w, x, y, z)."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def euler_from_quaternion(q) -> tuple[float, float, float]:
    """Unit quaternion (w, x, y, z) -> ZYX Euler (roll, pitch, yaw) in rad."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


@dataclass(frozen=True)
class Heartbeat:
    system_id: int
    autopilot: int
    vehicle_type: int
    armed: bool
    mode: str


@dataclass(frozen=True)
class Attitude:
    time_boot_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED: position (m) and velocity (m/s) in NED."""

    time_boot_s: float
    x_m: float
    y_m: float
    z_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float


@dataclass(frozen=True)
class GpsVelocity:
    """GPS_RAW_INT ground speed and course as NED velocity (vertical unknown: 0)."""

    time_boot_s: float
    vn_mps: float
    ve_mps: float
    fix_type: int


@dataclass(frozen=True)
class TimesyncAnswer:
    """TIMESYNC with tc1 != 0: the vehicle's clock (ns) and our request's stamp echoed (ns)."""

    tc1_ns: int
    ts1_ns: int


@dataclass(frozen=True)
class SystemTime:
    """SYSTEM_TIME: the vehicle's clock (our SITL ends each lockstep batch with one)."""

    time_boot_s: float


@dataclass(frozen=True)
class AutopilotTarget:
    """ATTITUDE_TARGET: what the autopilot's attitude loop is tracking. While the autopilot flies
    (Hold, Position), that is its own attitude setpoint and its collective is its hover thrust:
    the setpoint an offboard program streams to take over without a jolt."""

    time_boot_s: float
    thrust_norm: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True)
class LandedState:
    """EXTENDED_SYS_STATE's landed state (MAV_LANDED_STATE_*)."""

    landed_state: int

    @property
    def airborne(self) -> bool:
        return self.landed_state in (MAV.MAV_LANDED_STATE_IN_AIR, MAV.MAV_LANDED_STATE_TAKEOFF,
                                     MAV.MAV_LANDED_STATE_LANDING)


@dataclass(frozen=True)
class CommandAck:
    """COMMAND_ACK: MAV_RESULT for a command, and to whom (0: to everyone)."""

    command: int
    result: int
    target_system: int
    target_component: int


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str


@dataclass(frozen=True)
class ParamValue:
    name: str
    value: float


# LOG_DATA carries at most this many bytes (its ``data`` field is uint8_t[90])
LOG_DATA_BYTES = MAV.MAVLink_log_data_message.array_lengths[MAV.MAVLink_log_data_message.fieldnames.index("data")]


@dataclass(frozen=True)
class LogEntry:
    """LOG_ENTRY: one log on the vehicle, in answer to LOG_REQUEST_LIST (``num_logs`` 0: it has none).

    ``time_utc_s``: Unix seconds (0 when the vehicle had no clock); ``last_log_num``: as sent
    (PX4 sends ``num_logs`` there, not the last id).
    """

    log_id: int
    num_logs: int
    last_log_num: int
    time_utc_s: int
    size_bytes: int


@dataclass(frozen=True)
class LogData:
    """LOG_DATA: ``data`` (its ``count`` bytes, at most :data:`LOG_DATA_BYTES`) at ``ofs`` of log ``log_id``."""

    log_id: int
    ofs: int
    data: bytes


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _text(field) -> str:
    raw = field if isinstance(field, str) else bytes(field).decode("utf-8", "replace")
    return raw.split("\x00", 1)[0].strip()


def decode(msg, vehicle_system_id: int | None = None):
    """A pymavlink message -> a typed value, or None for what the runtime does not use.

    Values with NaN or inf are dropped here (None), so no consumer ever sees them.
    """
    kind = msg.get_type()
    if vehicle_system_id is not None and msg.get_srcSystem() != vehicle_system_id:
        return None
    if kind == "HEARTBEAT":
        if msg.autopilot == MAV.MAV_AUTOPILOT_INVALID:  # a GCS or another companion, not the vehicle
            return None
        armed = bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
        return Heartbeat(msg.get_srcSystem(), msg.autopilot, msg.type, armed, px4_mode_name(msg.custom_mode))
    if kind == "ATTITUDE":
        vals = (msg.roll, msg.pitch, msg.yaw)
        return Attitude(msg.time_boot_ms / 1000.0, *vals) if _finite(*vals) else None
    if kind == "LOCAL_POSITION_NED":
        vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        return LocalPosition(msg.time_boot_ms / 1000.0, *vals) if _finite(*vals) else None
    if kind == "GPS_RAW_INT":
        if msg.vel == 65535 or msg.cog == 65535:
            return None
        speed, course = msg.vel / 100.0, math.radians(msg.cog / 100.0)
        return GpsVelocity(msg.time_usec / 1e6, speed * math.cos(course), speed * math.sin(course), msg.fix_type)
    if kind == "SYSTEM_TIME":
        return SystemTime(msg.time_boot_ms / 1000.0)
    if kind == "ATTITUDE_TARGET":
        q = tuple(msg.q)
        if not (_finite(msg.thrust, *q) and 0.0 < msg.thrust < 1.0 and abs(sum(c * c for c in q) - 1.0) < 0.01):
            return None  # no setpoint (idle on the ground: thrust 0, or a zero quaternion)
        return AutopilotTarget(msg.time_boot_ms / 1000.0, msg.thrust, *euler_from_quaternion(q))
    if kind == "TIMESYNC":
        # an answer (tc1, the vehicle's clock) to a request of ours; its own requests (tc1 = 0) are not
        return TimesyncAnswer(msg.tc1, msg.ts1) if msg.tc1 != 0 else None
    if kind == "EXTENDED_SYS_STATE":
        return LandedState(msg.landed_state)
    if kind == "COMMAND_ACK":
        return CommandAck(msg.command, msg.result, getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
    if kind == "STATUSTEXT":
        return StatusText(msg.severity, _text(msg.text))
    if kind == "PARAM_VALUE":
        return ParamValue(_text(msg.param_id), msg.param_value) if math.isfinite(msg.param_value) else None
    if kind == "LOG_ENTRY":
        return LogEntry(msg.id, msg.num_logs, msg.last_log_num, msg.time_utc, msg.size)
    if kind == "LOG_DATA":
        if msg.count > LOG_DATA_BYTES:
            return None  # a corrupt count: never trust bytes past the field
        return LogData(msg.id, msg.ofs, bytes(msg.data[:msg.count]))
    return None


class SigningMAVLink(MAV.MAVLink):
    """pymavlink's MAVLink, except that a frame with a bad signature leaves the stream's timestamp
    alone. pymavlink records a new timestamp before it compares the signature, so one forged frame
    stamped an hour ahead would make every genuine frame after it look replayed."""

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        stream = (msgbuf[-13], srcSystem, srcComponent)
        before = self.signing.stream_timestamps.get(stream)
        ok = super().check_signature(msgbuf, srcSystem, srcComponent)
        if not ok:
            if before is None:
                self.signing.stream_timestamps.pop(stream, None)
            else:
                self.signing.stream_timestamps[stream] = before
        return ok



def new_mavlink(system_id: int = DEFAULT_SYSTEM_ID, component_id: int = COMPANION_COMPONENT_ID) -> MAV.MAVLink:
    """Encoder/decoder with no file (we own the sockets) and robust parsing (signing: see
    :mod:`flightctl.mavlink.signing`)."""
    mav = SigningMAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


def frame(mav: MAV.MAVLink, msg) -> bytes:
    """``msg`` as a frame from ``mav``'s identity, then advance its sequence number.

    pymavlink's ``msg.pack(mav)`` stamps ``mav.seq`` but leaves it where it was (only
    ``mav.send`` advances it); receivers count lost frames from gaps in this number.
    """
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


def reset_parser(mav: MAV.MAVLink) -> None:
    """Drop a partial frame held by the parser (pymavlink keeps it across calls).

    Each UDP datagram carries whole frames; without this, a hostile datagram that looks like
    the start of a long frame would swallow the good datagrams after it.
    """
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = MAV.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


ATTITUDE_TYPE_MASK = (MAV.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                      | MAV.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                      | MAV.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)  # quaternion + thrust, as MAVSDK's set_attitude

# SET_POSITION_TARGET_LOCAL_NED: horizontal velocity and yaw (vz 0), or with an altitude to hold
_IGNORE = {name: getattr(MAV, f"POSITION_TARGET_TYPEMASK_{name}_IGNORE")
           for name in ("X", "Y", "Z", "VX", "VY", "VZ", "AX", "AY", "AZ", "YAW_RATE")}
VELOCITY_TYPE_MASK = sum(_IGNORE[n] for n in ("X", "Y", "Z", "AX", "AY", "AZ", "YAW_RATE"))
VELOCITY_ALTITUDE_TYPE_MASK = sum(_IGNORE[n] for n in ("X", "Y", "VZ", "AX", "AY", "AZ", "YAW_RATE"))


def attitude_target(time_boot_ms: int, target_system: int, roll_rad: float, pitch_rad: float,
                    yaw_rad: float, thrust_norm: float):
    """SET_ATTITUDE_TARGET: attitude quaternion and normalized collective thrust 0..1."""
    q = quaternion_from_euler(roll_rad, pitch_rad, yaw_rad)
    return MAV.MAVLink_set_attitude_target_message(int(time_boot_ms) & 0xFFFFFFFF, target_system,
                                                   AUTOPILOT_COMPONENT_ID, ATTITUDE_TYPE_MASK, list(q),
                                                   0.0, 0.0, 0.0, float(thrust_norm))


def velocity_target(time_boot_ms: int, target_system: int, vn_mps: float, ve_mps: float, vd_mps: float,
                    yaw_rad: float, z_m: float | None = None):
    """SET_POSITION_TARGET_LOCAL_NED with velocity and yaw only (PX4's own velocity loop).

    With ``z_m``: horizontal velocity plus an altitude (NED z) to hold, vertical velocity ignored;
    PX4 then holds altitude with its own position loop, as it does for flightctl's attitude
    setpoints' altitude hold (a velocity-only vz = 0 lets the altitude drift).
    """
    mask, z = (VELOCITY_TYPE_MASK, 0.0) if z_m is None else (VELOCITY_ALTITUDE_TYPE_MASK, float(z_m))
    return MAV.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, AUTOPILOT_COMPONENT_ID, MAV.MAV_FRAME_LOCAL_NED, mask,
        0.0, 0.0, z, vn_mps, ve_mps, vd_mps, 0.0, 0.0, 0.0, yaw_rad, 0.0)


def timesync_request(time_boot_ms: int):
    """TIMESYNC request (tc1 = 0) stamped ``ts1`` = ``time_boot_ms`` in ns: every PX4 answers it and
    none acts on it. In lockstep with the in-repo SITL (sitl/README.md) it is how a tick that
    streams no setpoint (before OFFBOARD, after the hand-back) releases the next step."""
    return MAV.MAVLink_timesync_message(0, int(time_boot_ms) * 1_000_000)


def timesync_request_ns(ts1_ns: int):
    """TIMESYNC request (tc1 = 0) stamped ``ts1`` = ``ts1_ns``: the answer echoes it (the round trip)."""
    return MAV.MAVLink_timesync_message(0, int(ts1_ns))


def command_long(target_system: int, command: int, *params: float, confirmation: int = 0):
    p = [float(v) for v in params] + [0.0] * (7 - len(params))
    return MAV.MAVLink_command_long_message(target_system, AUTOPILOT_COMPONENT_ID, command, confirmation, *p)


def set_mode_command(target_system: int, mode: str, confirmation: int = 0):
    """MAV_CMD_DO_SET_MODE with a PX4 custom mode (what QGC and MAVSDK send)."""
    custom = px4_custom_mode(mode)
    return command_long(target_system, MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        (custom >> 16) & 0xFF, (custom >> 24) & 0xFF, confirmation=confirmation)


def heartbeat(system_status: int = MAV.MAV_STATE_ACTIVE):
    """The companion computer's HEARTBEAT (type onboard controller, no autopilot); its last one says
    ``MAV_STATE_POWEROFF`` (this component is going away: a lockstep SITL free-runs at once)."""
    return MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID, 0, 0,
                                         system_status, 3)


def gcs_heartbeat():
    """A ground station's HEARTBEAT (what QGroundControl sends)."""
    return MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, MAV.MAV_STATE_ACTIVE, 3)


def message_interval(target_system: int, message_id: int, rate_hz: float):
    """MAV_CMD_SET_MESSAGE_INTERVAL; ``rate_hz <= 0`` stops the stream (interval -1)."""
    return command_long(target_system, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, message_id,
                        1e6 / rate_hz if rate_hz > 0 else -1.0)


def param_request_read(target_system: int, name: str):
    return MAV.MAVLink_param_request_read_message(target_system, AUTOPILOT_COMPONENT_ID, name.encode(), -1)


def log_request_list(target_system: int, start: int = 0, end: int = 0xFFFF):
    """LOG_REQUEST_LIST for logs ``start``..``end`` (0xFFFF: to the last, as the spec says)."""
    return MAV.MAVLink_log_request_list_message(target_system, AUTOPILOT_COMPONENT_ID, start, end)


def log_request_data(target_system: int, log_id: int, ofs: int, count: int):
    """LOG_REQUEST_DATA: ``count`` bytes of log ``log_id`` from ``ofs`` (answered by LOG_DATA)."""
    return MAV.MAVLink_log_request_data_message(target_system, AUTOPILOT_COMPONENT_ID, log_id, ofs, count)


def log_request_end(target_system: int):
    """LOG_REQUEST_END: the transfer is over (the vehicle may stop sending and close the file)."""
    return MAV.MAVLink_log_request_end_message(target_system, AUTOPILOT_COMPONENT_ID)


def param_set(target_system: int, name: str, value: float):
    return MAV.MAVLink_param_set_message(target_system, AUTOPILOT_COMPONENT_ID, name.encode(), float(value),
                                         MAV.MAV_PARAM_TYPE_REAL32)
