"""Seed flight logs for the identification fuzz tests, and their mutations.

* :func:`synthetic_flight`: a short eq. (5) flight with known parameters, made like
  tests/ident's (random doublets through :func:`flightctl.ident.fit.simulate_eq5`).
* :func:`record_csv`: that flight as a flight record (flightctl.ident.record's format).
* :func:`ulog_bytes`: that flight as a PX4 ULog written here (header, formats, add-logged and
  data messages of the topics flightctl.ident.logs reads), small enough to fuzz thousands of
  times and complete enough that a mutation reaches every reader branch and the fits.
* :func:`ulog_messages`: offsets of a ULog's messages (to corrupt their size and type bytes).
* Strategies: :func:`ulog_input` (synthetic or real logs, truncated, bit-flipped, wrong message
  sizes and types) and :func:`record_input` (truncated, garbage and NaN cells, missing,
  duplicated or renamed columns, cells past the csv module's field limit, invalid UTF-8).
"""

from __future__ import annotations

import io
import math
import struct
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from flightctl.ident.fit import simulate_eq5
from flightctl.ident.record import RECORD_COLUMNS, write_record_csv

DT_S = 0.02
TRUE = {"x": (0.93, 0.27, 0.5, 0.2), "y": (1.05, 0.22, 0.7, 0.15)}  # K, T, 2Cv/m, t_d
YAW_RAD = 0.7
ULOG_MAGIC = b"ULog\x01\x12\x35"


def synthetic_flight(seconds: float = 24.0, seed: int = 3) -> dict[str, np.ndarray]:
    """Columns of a flight: on the ground 1 s at each end, excited on both axes in between."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds / DT_S))

    def excitation() -> np.ndarray:
        u, i = np.zeros(n), 0
        while i < n:
            width = int(rng.integers(20, 100))
            u[i:i + width] = rng.choice([-1.0, 1.0]) * 0.08 * rng.uniform(0.5, 1.0)
            u[i + width:i + 2 * width] = -u[i:i + width][: max(0, min(width, n - i - width))]
            i += 2 * width + int(rng.integers(0, 75))
        return u + 0.024 * np.sin(2 * np.pi * 0.05 * np.arange(n) * DT_S)

    u_x, u_y = excitation(), excitation()
    sim_x, sim_y = (simulate_eq5(u, DT_S, *TRUE[a], 9.81) for a, u in (("x", u_x), ("y", u_y)))
    v_fwd = sim_x[:, 3] + rng.normal(0, 0.02, n)
    v_right = sim_y[:, 3] + rng.normal(0, 0.02, n)
    c, s = math.cos(YAW_RAD), math.sin(YAW_RAD)
    airborne = np.ones(n, dtype=bool)
    airborne[:50] = airborne[-50:] = False
    return {
        "t_s": 100.0 + np.arange(n) * DT_S,
        "roll_rad": sim_y[:, 0] + rng.normal(0, 0.002, n),
        "pitch_rad": -(sim_x[:, 0] + rng.normal(0, 0.002, n)),
        "yaw_rad": np.full(n, YAW_RAD),
        "roll_sp_rad": u_y,
        "pitch_sp_rad": -u_x,
        "vn_mps": v_fwd * c - v_right * s,
        "ve_mps": v_fwd * s + v_right * c,
        "vd_mps": np.zeros(n),
        "airborne": airborne,
    }


def record_csv(cols: dict[str, np.ndarray], path: Path) -> str:
    write_record_csv(path, cols)
    return path.read_text(encoding="utf-8")


# ---------------------------------------------------------------------------------- ULog writer


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


_TOPICS = [  # name, fields (type, name), struct format of one sample
    ("vehicle_attitude", "uint64_t timestamp;uint64_t timestamp_sample;float[4] q;", "<QQ4f"),
    ("vehicle_attitude_setpoint", "uint64_t timestamp;float[4] q_d;", "<Q4f"),
    ("vehicle_local_position", "uint64_t timestamp;uint64_t timestamp_sample;float vx;float vy;bool v_xy_valid;",
     "<QQff?"),
    ("sensor_gps", "uint64_t timestamp;float vel_n_m_s;float vel_e_m_s;bool vel_ned_valid;uint8_t fix_type;",
     "<Qff?B"),
    ("actuator_armed", "uint64_t timestamp;bool armed;", "<Q?"),
    ("vehicle_land_detected", "uint64_t timestamp;bool landed;", "<Q?"),
    ("vehicle_status", "uint64_t timestamp;uint8_t arming_state;", "<QB"),
]


def _msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def ulog_bytes(cols: dict[str, np.ndarray]) -> bytes:
    """A ULog (version 1) of the flight: attitude and setpoint at 50 Hz, local position and GPS
    at 10 Hz, armed / landed / status when they change."""
    out = io.BytesIO()
    out.write(ULOG_MAGIC + b"\x01" + struct.pack("<Q", 0))
    out.write(_msg(b"B", bytes(40)))  # flag bits: no incompatible flags, no appended data
    for name, fields, _ in _TOPICS:
        out.write(_msg(b"F", f"{name}:{fields}".encode()))
    key = b"char[7] sys_name"
    out.write(_msg(b"I", bytes([len(key)]) + key + b"fuzzsim"))
    for msg_id, (name, _, _) in enumerate(_TOPICS):
        out.write(_msg(b"A", struct.pack("<BH", 0, msg_id) + name.encode()))
    t_us = ((cols["t_s"] - cols["t_s"][0]) * 1e6).astype(np.int64) + 1_000_000
    airborne = cols["airborne"]
    formats = [struct.Struct(f) for _, _, f in _TOPICS]

    def data(msg_id: int, *values) -> None:
        out.write(_msg(b"D", struct.pack("<H", msg_id) + formats[msg_id].pack(*values)))

    for i, t in enumerate(t_us.tolist()):
        q = _quat(cols["roll_rad"][i], cols["pitch_rad"][i], cols["yaw_rad"][i])
        data(0, t, t - 2000, *q)
        data(1, t, *_quat(cols["roll_sp_rad"][i], cols["pitch_sp_rad"][i], cols["yaw_rad"][i]))
        if i % 5 == 0:
            data(2, t, t - 1000, cols["vn_mps"][i], cols["ve_mps"][i], True)
            data(3, t, cols["vn_mps"][i], cols["ve_mps"][i], True, 6)
        if i == 0 or i % 50 == 0 or airborne[i] != airborne[i - 1]:
            data(4, t, bool(airborne[i]) or 0 < i < len(t_us) - 10)
            data(5, t, not bool(airborne[i]))
            data(6, t, 2 if airborne[i] else 1)
    return out.getvalue()


def ulog_messages(data: bytes, limit: int = 5000) -> list[int]:
    """Offsets of the first ``limit`` messages (after the 16-byte header), as a reader walks them."""
    offsets, pos = [], 16
    while pos + 3 <= len(data) and len(offsets) < limit:
        offsets.append(pos)
        size = struct.unpack_from("<H", data, pos)[0]
        pos += 3 + size
    return offsets


# ---------------------------------------------------------------------------------- strategies


@st.composite
def ulog_input(draw, seeds: dict[str, bytes], max_prefix: int = 300_000) -> bytes:
    """A seed (synthetic, or a real log cut to at most ``max_prefix`` bytes unless it is
    small), then 0-5 of: bit flips, byte overwrites, a message's size or type set wrong,
    truncation, a deleted, duplicated or inserted stretch."""
    name = draw(st.sampled_from(["synthetic"] * len(seeds) + sorted(seeds)))  # half the time the synthetic log
    data = seeds[name]
    if len(data) > max_prefix:
        data = data[: draw(st.integers(16, max_prefix))]
    buf = bytearray(data)
    offsets = ulog_messages(data)
    for _ in range(draw(st.sampled_from([0, 1, 1, 2, 2, 3, 5]))):
        op = draw(st.sampled_from(["flip", "flip", "set", "size", "size", "type", "truncate", "delete", "duplicate",
                                   "insert", "header", "fill"]))
        n = len(buf)
        if op == "flip" and n:
            buf[draw(st.integers(0, n - 1))] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and n:
            buf[draw(st.integers(0, n - 1))] = draw(st.integers(0, 255))
        elif op in ("size", "type") and offsets:
            at = draw(st.sampled_from(offsets))
            if op == "size" and at + 2 <= n:
                old = struct.unpack_from("<H", buf, at)[0]
                new = draw(st.sampled_from([0, 1, 2, 3, 0xFFFF, max(old - 1, 0), min(old + 1, 0xFFFF)])
                           | st.integers(0, 0xFFFF))
                struct.pack_into("<H", buf, at, new)
            elif op == "type" and at + 3 <= n:
                buf[at + 2] = draw(st.sampled_from(list(b"FIAD LBMQRPOSx")) | st.integers(0, 255))
        elif op == "truncate" and n:
            del buf[draw(st.integers(0, n - 1)):]
        elif op == "delete" and n:
            i = draw(st.integers(0, n - 1))
            del buf[i:i + draw(st.integers(1, 4096))]
        elif op == "duplicate" and n:
            i = draw(st.integers(0, n - 1))
            buf[i:i] = buf[i:i + draw(st.integers(1, 4096))]
        elif op == "insert" and n:
            buf[draw(st.integers(0, n)):0] = draw(st.binary(min_size=1, max_size=64))
        elif op == "fill" and n:  # a stretch of zeros or 0xff (a bad flash sector)
            i = draw(st.integers(0, n - 1))
            k = min(draw(st.integers(1, 8192)), n - i)
            buf[i:i + k] = bytes([draw(st.sampled_from([0, 0xFF]))]) * k
        elif op == "header" and n >= 16:
            buf[draw(st.integers(7, 15))] = draw(st.integers(0, 255))  # version byte and start time
    return bytes(buf)


CELLS = st.sampled_from(["", "nan", "NaN", "inf", "-inf", "1e999", "-1e999", "1e308", "-1e308", "1e-320", "0",
                         "-0", "x", "1,2", '"', "true", "TRUE", "false", " 1 ", "\u00a01", "0x10", "1_0", "١"]) \
    | st.floats().map(repr) | st.text(max_size=8)


@st.composite
def record_input(draw, text: str) -> bytes:
    """A flight record's CSV with 0-5 damages (and sometimes as bytes that are not UTF-8)."""
    lines = text.splitlines()
    header, rows = lines[0].split(","), [r.split(",") for r in lines[1:]]
    if draw(st.integers(0, 2)) == 0:  # a shorter flight (too short to fit, often)
        rows = rows[: draw(st.integers(0, len(rows)))]
    for _ in range(draw(st.sampled_from([0, 1, 1, 1, 2, 2, 3, 5]))):
        op = draw(st.sampled_from(["cell", "cell", "cells", "column", "dupcol", "rename", "swap", "extra", "rows",
                                   "time", "blank", "bigcell", "ragged", "airborne"]))
        if op == "cell" and rows:
            r = draw(st.integers(0, len(rows) - 1))
            row = rows[r]
            if row:
                row[draw(st.integers(0, len(row) - 1))] = draw(CELLS)
        elif op == "cells" and rows:  # a whole stretch of a column
            j = draw(st.integers(0, len(header) - 1))
            a = draw(st.integers(0, len(rows) - 1))
            value = draw(CELLS)
            for row in rows[a:a + draw(st.integers(1, 400))]:
                if j < len(row):
                    row[j] = value
        elif op == "column":
            j = draw(st.integers(0, len(header) - 1))
            header = header[:j] + header[j + 1:]
            rows = [r[:j] + r[j + 1:] for r in rows]
        elif op == "dupcol":
            header = header + [draw(st.sampled_from(header))]
            rows = [r + [draw(CELLS) if draw(st.booleans()) else "0"] for r in rows[:1]] + [r + ["0"] for r in rows[1:]]
        elif op == "rename":
            j = draw(st.integers(0, len(header) - 1))
            header[j] = draw(st.sampled_from([" t_s", "T_S", "", "t_s", "airborne", "\ufefft_s"] + list(RECORD_COLUMNS)))
        elif op == "swap" and len(header) > 1:
            i, j = draw(st.integers(0, len(header) - 1)), draw(st.integers(0, len(header) - 1))
            header[i], header[j] = header[j], header[i]
        elif op == "extra":
            header = header + ["extra"]
            rows = [r + ["1"] for r in rows]
        elif op == "rows" and rows:
            a = draw(st.integers(0, len(rows) - 1))
            b = draw(st.integers(a, len(rows)))
            if draw(st.booleans()):
                del rows[a:b]  # a hole in time
            else:
                rows[a:a] = [list(r) for r in rows[a:b]]  # repeated rows: time goes back
        elif op == "time" and rows:
            r = draw(st.integers(0, len(rows) - 1))
            if rows[r]:
                rows[r][0] = draw(st.sampled_from(["0", "-1e9", "1e300", "nan", ""]) | st.floats().map(repr))
        elif op == "blank" and rows:
            rows.insert(draw(st.integers(0, len(rows))), [])
        elif op == "bigcell" and rows:  # the csv module refuses fields over 131072 characters
            rows[draw(st.integers(0, len(rows) - 1))][0:1] = ["9" * draw(st.sampled_from([1000, 131073, 200_000]))]
        elif op == "ragged" and rows:
            r = draw(st.integers(0, len(rows) - 1))
            rows[r] = rows[r][: draw(st.integers(0, len(rows[r])))]
        elif op == "airborne" and rows and "airborne" in header:
            j = header.index("airborne")
            value = draw(st.sampled_from(["0", "1", "true", "False", "2", "-1", "nan", ""]))
            for row in rows:
                if j < len(row):
                    row[j] = value
    out = "\n".join([",".join(header)] + [",".join(r) for r in rows]) + "\n"
    if draw(st.integers(0, 9)) == 0:
        out = out.replace("\n", "\r\n")
    data = out.encode("utf-8", "surrogatepass")
    if draw(st.integers(0, 14)) == 0 and data:
        cut = draw(st.integers(0, len(data) - 1))
        data = data[:cut] + b"\xff\xfe" + data[cut:]
    return data
