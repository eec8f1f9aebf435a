"""The MAVLink log protocol (what QGroundControl's Log Download speaks): list the vehicle's logs and
download one, speaking as the vehicle's companion.

The protocol (common.xml):

* LOG_REQUEST_LIST(start 0, end 0xFFFF) -> one LOG_ENTRY per log (id, num_logs, last_log_num,
  time_utc, size); a vehicle with no logs may answer one LOG_ENTRY with num_logs 0.
* LOG_REQUEST_DATA(id, ofs, count) -> LOG_DATA(id, ofs, count <= 90, data) from ``ofs`` on, in
  order, until ``count`` bytes are sent or the file ends. UDP loses datagrams: nothing is resent
  unless asked again.
* LOG_REQUEST_END: the download is over.

What PX4 does (src/modules/mavlink/mavlink_log_handler.cpp, the 2024 rewrite; seen on PX4 SIH of
the v1.17 line, on its onboard link 14540+N as on its GCS link):

* ids follow the order of the log folder's directory listing, not the time: the newest log is the
  one with the largest ``time_utc`` (the file's mtime), not the largest id (:func:`newest`).
* ``last_log_num`` is sent as ``num_logs`` (the spec says the last id, ``num_logs - 1``): only
  ``num_logs`` is used here.
* No logs at all: PX4 sends *no* LOG_ENTRY (its listing has no line to send), so "no answer"
  cannot be told from "no logs" (:class:`NoAnswer` says both).
* LOG_REQUEST_DATA is ignored until a LOG_REQUEST_LIST was handled: always list first.
* One request at a time: a new LOG_REQUEST_DATA replaces the one being sent.
* A request is sent in one burst, up to 256 KB per pass of its MAVLink loop, one datagram per
  LOG_DATA, without waiting for any buffer (on UDP it counts 15 kB always free), far faster than
  Python parses them (~0.1 ms each): a request larger than what our socket buffer holds loses its
  tail. Requests are therefore sized to fit, and the size adapts (:class:`ChunkSizer`). On PX4
  SIH, 46 kB requests already make the first byte's latency (~1-10 ms) negligible: larger ones
  bring no speed, only losses.
* ``ofs`` at or past the end: no LOG_DATA at all (no count-0 "end of log" message). The size
  that counts is LOG_ENTRY's, which is the file's size when it was listed: a log still being
  written (an armed vehicle) grows after, and a download gets the size listed.
* PX4 SITL logs from boot until the first disarm (SDLOG_MODE 1): the flight's log is closed, and
  complete, once the vehicle disarms after landing.

This module is the pure part (:class:`Reassembly`, :class:`Listing`, :class:`ChunkSizer`,
:func:`newest`, :func:`log_file_name`): no clock, no socket. :mod:`flightctl.mavlink.logs` drives
it over a link.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from flightctl.mavlink.codec import LOG_DATA_BYTES, LogData, LogEntry

DEFAULT_CHUNK_BYTES = 128 * LOG_DATA_BYTES  # first request: 128 datagrams fit any socket buffer
MIN_CHUNK_BYTES = 16 * LOG_DATA_BYTES
MAX_CHUNK_BYTES = 512 * LOG_DATA_BYTES  # 46 kB: as fast as larger requests on PX4 SIH (see above)
REPLY_TIMEOUT_S = 1.0  # no first LOG_DATA this long after a request: it (or its answer) was lost
GAP_TIMEOUT_S = 0.2  # silence within a burst this long: its tail was lost (a burst's datagrams come back to back)
RETRIES = 8  # requests in a row that bring no new byte before the download fails
LIST_TIMEOUT_S = 1.5  # LOG_REQUEST_LIST with no LOG_ENTRY for this long is sent again
LIST_ATTEMPTS = 3
AFTER_FLIGHT_MIN_RATE_B_S = 50_000  # fly --fetch-ulog allows size / this + AFTER_FLIGHT_BASE_S for a download
AFTER_FLIGHT_BASE_S = 15.0
DISARM_WAIT_S = 10.0  # landed but armed: PX4 disarms a landed vehicle itself (COM_DISARM_LAND, 2 s by default)
SETTLE_PAUSE_S = 0.5  # between two listings that must agree on the newest log's size (the logger closing it)
SETTLE_LISTINGS = 4



class LogError(RuntimeError):
    """A log listing or download that did not work (one line)."""


class NoAnswer(LogError):
    """The vehicle never answered (no HEARTBEAT, or no LOG_ENTRY)."""


# -- pure: what arrived --------------------------------------------------------------------------
class Reassembly:
    """The bytes ``[start, end)`` of one log as LOG_DATA brings them: in any order, duplicated,
    with holes (lost datagrams). :meth:`missing` says what to ask for again."""

    def __init__(self, start: int, end: int):
        if end < start:
            raise ValueError(f"empty range [{start}, {end})")
        self.start, self.end = start, end
        self._buf = bytearray(end - start)
        self._spans: list[list[int]] = []  # sorted, disjoint, merged [a, b) received
        self.received_bytes = 0  # distinct bytes of the range received
        self.duplicate_bytes = 0  # received again (a re-request overlapping, a duplicated datagram)
        self.outside = 0  # pieces wholly outside the range (a late answer to an earlier request)

    @property
    def complete(self) -> bool:
        return self.received_bytes == self.end - self.start

    def add(self, ofs: int, data: bytes) -> int:
        """Take ``data`` at log offset ``ofs``; the number of bytes not held before."""
        a, b = max(ofs, self.start), min(ofs + len(data), self.end)
        if a >= b:
            if data:
                self.outside += 1
            return 0
        self._buf[a - self.start:b - self.start] = data[a - ofs:b - ofs]
        in_order = not self._spans or a >= self._spans[-1][1]  # the usual case: nothing held there yet
        new = (b - a) - (0 if in_order else self._covered(a, b))
        self._merge(a, b)
        self.received_bytes += new
        self.duplicate_bytes += (b - a) - new
        return new

    def _covered(self, a: int, b: int) -> int:
        """Bytes of [a, b) already received."""
        i = max(0, bisect.bisect_right(self._spans, [a, float("inf")]) - 1)
        covered = 0
        for s, e in self._spans[i:]:
            if s >= b:
                break
            covered += max(0, min(e, b) - max(s, a))
        return covered

    def _merge(self, a: int, b: int) -> None:
        spans = self._spans
        if not spans or spans[-1][1] < a:  # the usual case: in order, past everything held
            spans.append([a, b])
            return
        if spans[-1][1] == a:
            spans[-1][1] = max(spans[-1][1], b)
            return
        i = bisect.bisect_left(spans, [a, a])
        if i > 0 and spans[i - 1][1] >= a:
            i -= 1
        j = i
        while j < len(spans) and spans[j][0] <= b:
            a, b = min(a, spans[j][0]), max(b, spans[j][1])
            j += 1
        spans[i:j] = [[a, b]]

    def missing(self) -> list[tuple[int, int]]:
        """The holes, ``[(a, b), ...]`` in log offsets, in order."""
        holes, at = [], self.start
        for s, e in self._spans:
            if s > at:
                holes.append((at, s))
            at = max(at, e)
        if at < self.end:
            holes.append((at, self.end))
        return holes

    def data(self) -> bytes:
        if not self.complete:
            raise LogError(f"bytes {self.start}-{self.end} incomplete: missing {self.missing()[:3]}")
        return bytes(self._buf)


class Listing:
    """LOG_ENTRY answers to LOG_REQUEST_LIST, gathered (several requests may be needed: UDP)."""

    def __init__(self):
        self.num_logs: int | None = None
        self.entries: dict[int, LogEntry] = {}

    def add(self, entry: LogEntry) -> None:
        self.num_logs = entry.num_logs
        if entry.num_logs > 0:  # num_logs 0: the "no logs" answer, its id means nothing
            self.entries[entry.log_id] = entry

    @property
    def complete(self) -> bool:
        # PX4 numbers from 0, ArduPilot from 1: count the entries, never trust last_log_num (PX4 sends num_logs)
        return self.num_logs is not None and len(self.entries) >= self.num_logs

    @property
    def logs(self) -> list[LogEntry]:
        return [self.entries[k] for k in sorted(self.entries)]


class ChunkSizer:
    """How many bytes to ask for at once: doubled after a chunk that came whole from one request,
    up to ``high``; halved after one that lost datagrams, and ``high`` lowered to that, for good
    (a vehicle's burst that outran our socket buffer once will again: probing past it would cost a
    time-out each time)."""

    def __init__(self, start: int = DEFAULT_CHUNK_BYTES, low: int = MIN_CHUNK_BYTES, high: int = MAX_CHUNK_BYTES):
        self.low, self.high = low, max(low, high)
        self.bytes = max(low, min(self.high, start))

    def clean(self) -> None:
        self.bytes = min(self.high, self.bytes * 2)

    def lossy(self) -> None:
        self.bytes = self.high = max(self.low, self.bytes // 2)


def newest(logs: list[LogEntry]) -> LogEntry:
    """The most recent log: by time (PX4's ids follow its directory listing, not the time), then id."""
    return max(logs, key=lambda e: (e.time_utc_s, e.log_id))


def utc_text(time_utc_s: int) -> str | None:
    """ISO 8601 UTC of a LOG_ENTRY's time, None when the vehicle had no clock (0)."""
    if time_utc_s <= 0:
        return None
    return datetime.fromtimestamp(time_utc_s, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def log_file_name(entry: LogEntry) -> str:
    """``<id>-<YYYYmmdd-HHMMSS>.ulg`` (UTC; ``<id>-notime.ulg`` when the vehicle had no clock)."""
    if entry.time_utc_s <= 0:
        return f"{entry.log_id}-notime.ulg"
    stamp = datetime.fromtimestamp(entry.time_utc_s, timezone.utc).strftime("%Y%m%d-%H%M%S")
    return f"{entry.log_id}-{stamp}.ulg"


def entry_doc(entry: LogEntry) -> dict:
    """A LOG_ENTRY as the commands print it (JSON)."""
    return {"id": entry.log_id, "time_utc_s": entry.time_utc_s, "time_utc": utc_text(entry.time_utc_s),
            "size_bytes": entry.size_bytes}


@dataclass
class FetchResult:
    """One download: where it went, how big, how long, what it took."""

    log_id: int
    path: Path
    size_bytes: int
    seconds: float
    requests: int = 0  # LOG_REQUEST_DATA sent
    rerequests: int = 0  # of which for datagrams lost (holes or tails)
    duplicate_bytes: int = 0
    chunk_bytes: int = 0  # the request size it ended at
    time_utc_s: int = 0

    @property
    def throughput_kB_s(self) -> float:
        return self.size_bytes / 1000.0 / self.seconds if self.seconds > 0 else 0.0

    def doc(self) -> dict:
        return {"id": self.log_id, "path": str(self.path), "size_bytes": self.size_bytes,
                "time_utc": utc_text(self.time_utc_s), "seconds": round(self.seconds, 3),
                "throughput_kB_s": round(self.throughput_kB_s, 1), "requests": self.requests,
                "rerequests": self.rerequests, "duplicate_bytes": self.duplicate_bytes,
                "chunk_bytes": self.chunk_bytes}


