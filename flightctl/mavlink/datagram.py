"""One UDP datagram of plain MAVLink 2 frames decoded in one pass, or None where pymavlink must judge.

pymavlink's parser takes bytes as a stream: every frame goes through its byte buffer, its state
machine and a decoder that re-derives each message type's layout per frame. In lockstep that sits
on the critical path: the frames of the batch's last physics step (ATTITUDE, ATTITUDE_QUATERNION,
GLOBAL_POSITION_INT: 25 us in pymavlink, 9 here) and the terminator (8 us, 2 here) are parsed
between the SITL's last step and flightctl's tick. A UDP datagram holds whole frames,
so :func:`decode_datagram` splits it by the length bytes and decodes each frame with the message
type's struct from pymavlink's own dialect (``mavlink_map``: its unpacker, field order, array
lengths and CRC extra), into the same message objects pymavlink builds (same fields, ``_msgbuf``,
``_header``, ``_payload``, ``_crc``: ``tests/unit/test_datagram_decode.py`` compares them over the
whole dialect).

It decodes only what needs no judgement: unsigned MAVLink 2 frames of known message ids with a good
CRC and a payload no longer than the type's. Anything else in the datagram (a MAVLink 1 or signed
frame, an unknown id, a bad CRC, a torn frame, garbage between frames) returns None, and the
caller gives the whole datagram to pymavlink's parser, which counts and reports it as it always has.
"""

from __future__ import annotations

import struct

from fastcrc.crc16 import mcrf4xx

from .codec import MAV

_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit)
_MAGIC_V2 = MAV.PROTOCOL_MARKER_V2
_FRAME_OVERHEAD = MAV.HEADER_LEN_V2 + 2  # header and CRC: an unsigned frame is payload + 12 bytes


class _Layout:
    """How to turn one message type's payload into pymavlink's constructor arguments (from the
    dialect's own tables, as ``MAVLink.decode`` reads them)."""

    __slots__ = ("cls", "unpacker", "size", "crc_extra", "orders", "fields", "has_text")

    def __init__(self, cls):
        self.cls = cls
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        self.crc_extra = bytes((cls.crc_extra,))
        lengths = cls.lengths
        self.has_text = "s" in cls.unpacker.format  # char arrays: one bytes value, NULs stripped
        if sum(lengths) == len(lengths):  # no arrays: the constructor takes the wire fields reordered
            self.orders, self.fields = tuple(cls.orders), None
        else:  # arrays: (first wire index, length) per field in declaration order
            self.orders = None
            self.fields = tuple((sum(lengths[:o]), lengths[o]) for o in cls.orders)


_LAYOUTS: dict[int, _Layout | None] = {}


def _layout(msg_id: int) -> _Layout | None:
    try:
        return _LAYOUTS[msg_id]
    except KeyError:
        cls = MAV.mavlink_map.get(msg_id)
        layout = _LAYOUTS[msg_id] = None if cls is None else _Layout(cls)
        return layout


def decode_datagram(data: bytes) -> list | None:
    """The messages of ``data`` (one whole UDP datagram), or None if pymavlink's parser must read it."""
    out = []
    i, n = 0, len(data)
    while i < n:
        if n - i < _FRAME_OVERHEAD or data[i] != _MAGIC_V2 or data[i + 2] != 0:
            return None  # torn, MAVLink 1, signed or unknown incompat flags
        length = data[i + 1]
        end = i + _FRAME_OVERHEAD + length
        if end > n:
            return None
        _, _, _, compat, seq, system, component, id_low, id_high = _HEADER.unpack_from(data, i)
        msg_id = id_low | (id_high << 16)
        layout = _layout(msg_id)
        if layout is None or length > layout.size:
            return None  # an id this dialect does not know, or fields it does not know
        crc = data[end - 2] | (data[end - 1] << 8)
        if mcrf4xx(layout.crc_extra, mcrf4xx(data[i + 1:end - 2])) != crc:
            return None
        payload = data[i + 10:end - 2]
        if length < layout.size:
            payload += bytes(layout.size - length)  # MAVLink 2 drops trailing zeros
        wire = layout.unpacker.unpack(payload)
        if layout.orders is not None:
            args = [wire[k] for k in layout.orders]
        else:
            args = [wire[k] if count == 1 or type(wire[k]) is bytes else list(wire[k:k + count])
                    for k, count in layout.fields]
        if layout.has_text:
            args = [a.rstrip(b"\x00") if type(a) is bytes else a for a in args]
        msg = layout.cls(*args)
        frame = bytearray(data[i:end])
        msg._signed = False
        msg._msgbuf = frame
        msg._payload = frame[6:-2]  # (sic: pymavlink's own slice)
        msg._crc = crc
        msg._header = MAV.MAVLink_header(msg_id, 0, compat, length, seq, system, component)
        out.append(msg)
        i = end
    return out
