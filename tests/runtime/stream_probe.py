"""What the vehicle streams on a link: a bare UDP socket and pymavlink's parser, independent of
flightctl's link, counting every message type over a stretch of the vehicle's own time."""

from __future__ import annotations

import socket
import time
from collections import Counter

from pymavlink.dialects.v20 import common as mavlink2


def stream_rates(port: int, vehicle_seconds: float = 4.0, timeout_s: float = 30.0) -> dict[str, float]:
    """Listen on ``127.0.0.1:port`` (where the vehicle sends that link) for ``vehicle_seconds`` of
    the vehicle's clock (time_boot_ms) and return messages per vehicle second, by type."""
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    counts: Counter = Counter()
    first = last = None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.2)
    t_end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < t_end and (first is None or last - first < vehicle_seconds):
            try:
                data = sock.recv(65536)
            except socket.timeout:
                continue
            for msg in parser.parse_buffer(data) or []:
                kind = msg.get_type()
                if kind == "BAD_DATA":
                    continue
                stamp = getattr(msg, "time_boot_ms", None)
                if stamp is not None:
                    t = stamp / 1000.0
                    if first is None:
                        first = last = t
                        continue  # count from the first stamped message on
                    last = max(last, t)
                if first is not None:
                    counts[kind] += 1
    finally:
        sock.close()
    span = (last - first) if first is not None else 0.0
    assert span >= 0.9 * vehicle_seconds, f"heard only {span:.2f} s of the vehicle's time on port {port}"
    return {kind: n / span for kind, n in counts.items()}


# answers and news, not periodic; and the lockstep SITL's batch protocol (its terminator SYSTEM_TIME and
# the HEARTBEAT it repeats while it waits for a first client), which no SET_MESSAGE_INTERVAL changes
NOT_STREAMS = {"STATUSTEXT", "COMMAND_ACK", "PARAM_VALUE", "TIMESYNC", "SYSTEM_TIME", "HEARTBEAT"}
COMPARED_HZ = 4.0  # slower streams (HEARTBEAT, HOME_POSITION) give too few samples in a few seconds to compare


def assert_same_streams(before: dict[str, float], after: dict[str, float], tolerance: float = 0.2) -> None:
    """Every stream of ``before`` at (about) the same rate in ``after``, and nothing new."""
    before = {k: v for k, v in before.items() if k not in NOT_STREAMS}
    after = {k: v for k, v in after.items() if k not in NOT_STREAMS}
    problems = []
    for kind, hz in sorted(before.items()):
        if hz < COMPARED_HZ:
            if kind not in after:
                problems.append(f"{kind} stopped")
            continue
        got = after.get(kind, 0.0)
        if abs(got - hz) > tolerance * hz:
            problems.append(f"{kind} {got:.1f} Hz, was {hz:.1f} Hz")
    problems += [f"{kind} new at {hz:.1f} Hz" for kind, hz in after.items() if kind not in before and hz >= COMPARED_HZ]
    assert not problems, "; ".join(problems)
