"""flightctl.mavlink.datagram against pymavlink's own parser, over the whole common dialect.

The one-pass decoder must build exactly the messages pymavlink builds from a datagram of plain
frames, and hand everything else (MAVLink 1, signed, unknown ids, bad CRCs, torn or padded frames)
back to pymavlink by returning None.
"""

from __future__ import annotations

import random
import struct

import pytest

from flightctl.mavlink.codec import MAV, new_mavlink, reset_parser
from flightctl.mavlink.datagram import decode_datagram
from flightctl.mavlink import link as link_module
from flightctl.mavlink.link import MavlinkLink

INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1),
              "int16_t": (-2**15, 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
              "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1), "uint8_t_mavlink_version": (0, 255)}


def _value(rng: random.Random, ftype: str, zero: bool):
    if ftype in ("float", "double"):
        v = 0.0 if zero else rng.uniform(-1e4, 1e4)
        return struct.unpack("<f", struct.pack("<f", v))[0] if ftype == "float" else v
    lo, hi = INT_RANGES[ftype]
    return 0 if zero else rng.randint(lo, hi)


def _random_message(rng: random.Random, cls, zero_tail: bool):
    """An instance of ``cls`` with random field values; ``zero_tail``: its last wire fields zero, so
    MAVLink 2 trims the payload and the decoder must pad it."""
    args = []
    n = len(cls.fieldnames)
    counts = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # (array lengths are in wire order)
    for k, (name, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes)):
        count = counts[name]
        zero = zero_tail and k >= n // 2
        if ftype == "char":
            size = count or 1
            text = bytes(rng.choice(b"abcXYZ019_ ") for _ in range(rng.randint(0, size)))
            args.append(b"" if zero else text)
        elif count:
            args.append([_value(rng, ftype, zero) for _ in range(count)])
        else:
            args.append(_value(rng, ftype, zero))
    return cls(*args)


def _pymavlink(data: bytes) -> list:
    mav = new_mavlink()
    msgs = mav.parse_buffer(data) or []
    reset_parser(mav)
    return msgs


def _attributes(msg) -> dict:
    """Every attribute of a message (fields, raw strings, frame), its header compared apart."""
    return {k: v for k, v in vars(msg).items() if k != "_header"}


def _same(a, b) -> None:
    assert type(a) is type(b)
    assert a.to_dict() == b.to_dict()
    assert _attributes(a) == _attributes(b)
    assert a.get_msgbuf() == b.get_msgbuf() and type(a.get_msgbuf()) is type(b.get_msgbuf())
    assert vars(a.get_header()) == vars(b.get_header())
    assert a.get_payload() == b.get_payload()
    assert a.get_crc() == b.get_crc()
    assert a.get_signed() == b.get_signed()
    assert a.get_srcSystem() == b.get_srcSystem() and a.get_seq() == b.get_seq()


def _frame(rng: random.Random, cls, zero_tail: bool = False) -> bytes:
    tx = MAV.MAVLink(None, srcSystem=rng.randint(1, 255), srcComponent=rng.randint(0, 255))
    tx.seq = rng.randint(0, 255)
    return _random_message(rng, cls, zero_tail).pack(tx)


@pytest.mark.parametrize("zero_tail", [False, True])
def test_every_message_of_the_dialect_decodes_as_pymavlink_decodes_it(zero_tail):
    rng = random.Random(7 + zero_tail)
    classes = sorted(MAV.mavlink_map.values(), key=lambda c: c.id)
    assert len(classes) > 200
    for cls in classes:
        data = _frame(rng, cls, zero_tail)
        ours, theirs = decode_datagram(data), _pymavlink(data)
        assert ours is not None, cls.msgname
        assert len(ours) == len(theirs) == 1
        _same(ours[0], theirs[0])


def test_a_datagram_of_several_frames_gives_every_message_in_order():
    rng = random.Random(3)
    kinds = [MAV.MAVLink_attitude_message, MAV.MAVLink_attitude_quaternion_message,
             MAV.MAVLink_global_position_int_message, MAV.MAVLink_statustext_message,
             MAV.MAVLink_local_position_ned_message, MAV.MAVLink_system_time_message]
    data = b"".join(_frame(rng, cls) for cls in kinds)
    ours, theirs = decode_datagram(data), _pymavlink(data)
    assert [m.get_type() for m in ours] == ["ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT",
                                             "STATUSTEXT", "LOCAL_POSITION_NED", "SYSTEM_TIME"]
    for a, b in zip(ours, theirs, strict=True):
        _same(a, b)


def _attitude(seq: int = 0) -> bytes:
    tx = MAV.MAVLink(None, srcSystem=1, srcComponent=1)
    tx.seq = seq
    return tx.attitude_encode(1000, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03).pack(tx)


def test_what_needs_judgement_goes_back_to_pymavlink():
    good = _attitude()
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0x01
    signed = MAV.MAVLink(None, srcSystem=1, srcComponent=1)
    signed.signing.secret_key = bytes(32)
    signed.signing.sign_outgoing = True
    signed_frame = signed.attitude_encode(1000, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(signed)
    v1 = MAV.MAVLink(None, srcSystem=1, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    unknown = bytearray(good)
    unknown[7:10] = (0xFF, 0xFF, 0x7F)  # an id no dialect has, with a CRC to match nothing
    too_long = bytearray(good)
    too_long[1] += 1
    cases = {"bad CRC": bytes(bad_crc), "signed": signed_frame, "unknown id": bytes(unknown),
             "torn": good[:-3], "trailing garbage": good + b"\x00\x01", "leading garbage": b"\x55" + good,
             "longer than it says": bytes(too_long), "a good frame then a bad CRC": good + bytes(bad_crc),
             "empty header": good[:5]}
    assert decode_datagram(good) is not None
    for name, data in cases.items():
        assert decode_datagram(data) is None, name


def test_a_payload_longer_than_the_dialect_knows_goes_back_to_pymavlink():
    """A newer dialect's extension fields: pymavlink truncates them, and that judgement is its own."""
    frame = bytearray(_attitude())
    payload = frame[10:-2] + b"\x07\x07"
    header = bytes([0xFD, len(payload)]) + bytes(frame[2:10])
    from fastcrc.crc16 import mcrf4xx
    crc = mcrf4xx(bytes([MAV.MAVLink_attitude_message.crc_extra]), mcrf4xx(header[1:] + payload))
    longer = header + payload + struct.pack("<H", crc)
    assert _pymavlink(longer)[0].get_type() == "ATTITUDE"
    assert decode_datagram(longer) is None


def test_mutated_datagrams_decode_as_pymavlink_or_go_back_to_it():
    rng = random.Random(11)
    kinds = list(MAV.mavlink_map.values())
    decoded = 0
    for _ in range(3000):
        data = bytearray(b"".join(_frame(rng, rng.choice(kinds)) for _ in range(rng.randint(1, 3))))
        for _ in range(rng.randint(1, 3)):
            how = rng.random()
            if how < 0.6:
                data[rng.randrange(len(data))] = rng.randrange(256)
            elif how < 0.8 and len(data) > 1:
                del data[rng.randrange(1, len(data)):]
            else:
                data.insert(rng.randrange(len(data) + 1), rng.randrange(256))
        ours = decode_datagram(bytes(data))
        if ours is None:
            continue
        decoded += 1
        theirs = _pymavlink(bytes(data))
        for a, b in zip(ours, theirs, strict=True):
            _same(a, b)
    assert decoded < 300  # nearly every mutation breaks a CRC or a length


def test_a_link_fed_datagrams_counts_and_dispatches_the_same_either_way(monkeypatch):
    """The same datagrams through MavlinkLink.feed, with the one-pass decoder and with pymavlink alone."""
    rng = random.Random(5)
    kinds = [MAV.MAVLink_attitude_message, MAV.MAVLink_heartbeat_message, MAV.MAVLink_system_time_message]
    datagrams = [b"".join(_frame(rng, rng.choice(kinds)) for _ in range(rng.randint(1, 4))) for _ in range(50)]
    bad = bytearray(datagrams[7])
    bad[-1] ^= 0xFF
    datagrams[7] = bytes(bad)
    datagrams.insert(20, b"\xfd\x09garbage")
    runs = {}
    for fast in (True, False):
        if not fast:
            monkeypatch.setattr(link_module, "decode_datagram", lambda data: None)
        seen = []
        link = MavlinkLink("udpin://127.0.0.1:14550", on_message=lambda m, t, seen=seen: seen.append(m))
        for data in datagrams:
            link.feed(data, datagram=True)
        runs[fast] = (seen, link.counters)
    (ours, ours_counted), (theirs, theirs_counted) = runs[True], runs[False]
    assert theirs_counted.rx_bad == 2 and len(theirs) > 60
    assert (ours_counted.rx_bad, ours_counted.rx_messages, ours_counted.rx_bytes) == \
        (theirs_counted.rx_bad, theirs_counted.rx_messages, theirs_counted.rx_bytes)
    for a, b in zip(ours, theirs, strict=True):
        _same(a, b)
