"""Hypothesis strategies for MAVLink bytes: valid frames of any message type with hostile field
values, frames with a correct CRC around a random payload, and mutations of both (truncation,
bit flips, wrong length/flag bytes, garbage around them). Shared by the flightctl link and SITL
fuzz tests."""

from __future__ import annotations

import math
import struct

from hypothesis import strategies as st

from flightctl.mavlink.codec import MAV

ALL_TYPES = sorted(MAV.mavlink_map.values(), key=lambda c: c.id)
# what flightctl's TelemetryReader and the SITL's server act on: drawn more often
TELEMETRY_TYPES = [MAV.MAVLink_heartbeat_message, MAV.MAVLink_attitude_message,
                   MAV.MAVLink_local_position_ned_message, MAV.MAVLink_gps_raw_int_message,
                   MAV.MAVLink_system_time_message, MAV.MAVLink_attitude_target_message,
                   MAV.MAVLink_extended_sys_state_message, MAV.MAVLink_command_ack_message,
                   MAV.MAVLink_statustext_message, MAV.MAVLink_param_value_message]
COMMAND_TYPES = [MAV.MAVLink_set_attitude_target_message, MAV.MAVLink_set_position_target_local_ned_message,
                 MAV.MAVLink_command_long_message, MAV.MAVLink_command_int_message,
                 MAV.MAVLink_param_request_read_message, MAV.MAVLink_param_request_list_message,
                 MAV.MAVLink_param_set_message, MAV.MAVLink_set_mode_message, MAV.MAVLink_timesync_message,
                 MAV.MAVLink_heartbeat_message]

_INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1), "uint16_t": (0, 2**16 - 1),
               "int16_t": (-(2**15), 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
               "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1)}
F32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
HOSTILE_FLOATS = [math.nan, -math.nan, math.inf, -math.inf, F32_MAX, -F32_MAX, 1e-45, -0.0, 0.0, 1e30, -1e30]
FLOAT32 = st.floats(width=32) | st.sampled_from(HOSTILE_FLOATS)
FLOAT64 = st.floats() | st.sampled_from(HOSTILE_FLOATS + [1e308, -1e308, 5e-324])


def _field_strategy(ftype: str, length: int):
    if ftype == "char":
        return st.binary(max_size=max(length, 1))
    if ftype == "float":
        one = FLOAT32
    elif ftype == "double":
        one = FLOAT64
    else:
        lo, hi = _INT_RANGES[ftype]
        # the wire's view of negative or huge values: two's complement at the field's width
        one = st.integers(lo, hi) | st.sampled_from([lo, hi, 0, (lo + hi) // 2])
    if length:
        return st.lists(one, min_size=length, max_size=length)
    return one


@st.composite
def message(draw, types=None):
    """A pymavlink message object of a random type with random (hostile) field values."""
    cls = draw(st.sampled_from(types)) if types else draw(
        st.sampled_from(TELEMETRY_TYPES) | st.sampled_from(COMMAND_TYPES) | st.sampled_from(ALL_TYPES))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    ftypes = dict(zip(cls.fieldnames, cls.fieldtypes))
    values = [draw(_field_strategy(ftypes[name], lengths.get(name, 0))) for name in cls.fieldnames]
    return cls(*values)


def raw_frame(msg_id: int, payload: bytes, seq: int = 0, system: int = 1, component: int = 1,
              incompat: int = 0, compat: int = 0, crc_extra: int | None = None, good_crc: bool = True,
              v1: bool = False) -> bytes:
    """A MAVLink 2 (or 1) frame around ``payload`` with a correct CRC (unless told otherwise)."""
    payload = bytes(payload[:255])
    if crc_extra is None:
        cls = MAV.mavlink_map.get(msg_id)
        crc_extra = cls.crc_extra if cls is not None else 0
    if v1:
        header = struct.pack("<BBBBBB", MAV.PROTOCOL_MARKER_V1, len(payload), seq, system, component, msg_id & 0xFF)
    else:
        header = struct.pack("<BBBBBBBHB", MAV.PROTOCOL_MARKER_V2, len(payload), incompat, compat, seq, system,
                             component, msg_id & 0xFFFF, (msg_id >> 16) & 0xFF)
    crc = MAV.x25crc(header[1:] + payload + bytes([crc_extra])).crc
    if not good_crc:
        crc ^= 0x5A5A
    return header + payload + struct.pack("<H", crc)


@st.composite
def raw_payload_frame(draw, system=None, component=None):
    """A frame with a correct CRC around random payload bytes: reaches the message decoder."""
    known = st.sampled_from([c.id for c in TELEMETRY_TYPES + COMMAND_TYPES + ALL_TYPES])
    msg_id = draw(known | st.integers(0, 2**24 - 1))
    cls = MAV.mavlink_map.get(msg_id)
    size = cls.unpacker.size if cls is not None else 40
    payload = draw(st.binary(max_size=min(255, size + 8)))
    return raw_frame(msg_id, payload, seq=draw(st.integers(0, 255)),
                     system=draw(st.integers(0, 255)) if system is None else system,
                     component=draw(st.integers(0, 255)) if component is None else component,
                     incompat=draw(st.sampled_from([0, 0, 0, 1, 2, 0xFF])), compat=draw(st.integers(0, 255)),
                     good_crc=draw(st.booleans() | st.just(True)), v1=draw(st.booleans()) and msg_id < 256)


@st.composite
def mutated(draw, data: bytes) -> bytes:
    """``data`` with 0-4 of: truncation, bit flips, byte overwrites, a wrong length or flag
    byte, garbage before or after, a deleted or duplicated stretch."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(["truncate", "flip", "set", "length", "flags", "before", "after",
                                   "delete", "duplicate"]))
        n = len(buf)
        if op == "truncate" and n:
            del buf[draw(st.integers(0, n - 1)):]
        elif op == "flip" and n:
            buf[draw(st.integers(0, n - 1))] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and n:
            buf[draw(st.integers(0, n - 1))] = draw(st.integers(0, 255))
        elif op == "length" and n > 1:
            buf[1] = draw(st.integers(0, 255))
        elif op == "flags" and n > 2:
            buf[2] = draw(st.integers(0, 255))
        elif op == "before":
            buf[:0] = draw(st.binary(max_size=40) | st.sampled_from([b"\xfd", b"\xfe", b"\xfd\xff", b"\xfe\xff"]))
        elif op == "after":
            buf += draw(st.binary(max_size=40) | st.sampled_from([b"\xfd", b"\xfe", b"\xfd\xff\x01", b"\xfe\xff"]))
        elif op == "delete" and n:
            i = draw(st.integers(0, n - 1))
            del buf[i:i + draw(st.integers(1, 16))]
        elif op == "duplicate" and n:
            i = draw(st.integers(0, n - 1))
            buf[i:i] = buf[i:i + draw(st.integers(1, 32))]
    return bytes(buf)


def pack(mav, msg) -> bytes:
    """``msg.pack(mav)``, advancing the sequence number (the strategies draw only values the
    wire can carry, so this never fails)."""
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data
