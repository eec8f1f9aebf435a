"""Listing and downloading the vehicle's logs over MAVLink, speaking as the vehicle's companion
(the protocol and what PX4 does with it: :mod:`flightctl.mavlink.log_protocol`).

:class:`LogClient` drives the protocol's pure parts over a ``send`` function and the
:class:`~flightctl.mavlink.telemetry.TelemetryReader`'s ``on_log`` hook; :class:`LogSession` is a
link of its own for ``flightctl logs``; :func:`fetch_flight_ulog` fetches the flight's log after
``fly --fetch-ulog``'s hand-back over the flight's own link (every frame of the transfer then also
goes into ``flight.tlog``, which records every frame on that link).
"""

from __future__ import annotations

import asyncio
import errno
import itertools
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from flightctl.mavlink import codec
from flightctl.mavlink.codec import LogData, LogEntry
from flightctl.waits import wait_set

LOG = logging.getLogger("flightctl.logs")

from flightctl.mavlink.log_protocol import (  # noqa: F401 (the protocol's names, for the commands and tests)
    AFTER_FLIGHT_BASE_S, AFTER_FLIGHT_MIN_RATE_B_S, DEFAULT_CHUNK_BYTES, DISARM_WAIT_S, GAP_TIMEOUT_S, LIST_ATTEMPTS,
    LIST_TIMEOUT_S, MAX_CHUNK_BYTES, MIN_CHUNK_BYTES, REPLY_TIMEOUT_S, RETRIES, SETTLE_LISTINGS, SETTLE_PAUSE_S,
    ChunkSizer, FetchResult, Listing, LogError, NoAnswer, Reassembly, entry_doc, log_file_name, newest, utc_text)
# -- the driver ----------------------------------------------------------------------------------
@dataclass
class _Request:
    log_id: int
    end: int  # log offset one past the last byte asked for
    chunk: Reassembly
    sent_s: float
    last_rx_s: float | None = None  # its newest LOG_DATA
    done: bool = False  # its last byte arrived (the burst is over, with or without holes)


class LogClient:
    """Lists and downloads logs over ``send(msg)`` (a link's send); :meth:`on_log` is the
    TelemetryReader's ``on_log`` hook (what arrives from the vehicle's autopilot).

    ``target()``: the vehicle's system id. Nothing here sleeps on the wall clock: each wait ends
    when the answer is complete or when nothing has arrived for the time-out (``reply_timeout_s``
    before a request's first LOG_DATA, ``gap_timeout_s`` after it).
    """

    def __init__(self, send: Callable[[object], object], target: Callable[[], int],
                 reply_timeout_s: float = REPLY_TIMEOUT_S, gap_timeout_s: float = GAP_TIMEOUT_S,
                 retries: int = RETRIES, list_timeout_s: float = LIST_TIMEOUT_S, list_attempts: int = LIST_ATTEMPTS,
                 sizer: ChunkSizer | None = None, clock: Callable[[], float] = time.monotonic):
        self.send = send
        self.target = target
        self.reply_timeout_s = reply_timeout_s
        self.gap_timeout_s = gap_timeout_s
        self.retries = retries
        self.list_timeout_s = list_timeout_s
        self.list_attempts = list_attempts
        self.sizer = sizer or ChunkSizer()
        self.clock = clock
        self._listing: Listing | None = None
        self._list_rx_s = 0.0
        self._request: _Request | None = None
        self._wake = asyncio.Event()
        self.listed = False  # PX4 ignores LOG_REQUEST_DATA until it has handled a LOG_REQUEST_LIST

    # -- what arrives (in the event loop, from the link's callback) --------------------------
    def on_log(self, value, arrival_s: float) -> None:
        if isinstance(value, LogEntry):
            if self._listing is not None:
                self._listing.add(value)
                self._list_rx_s = self.clock()
                if self._listing.complete:
                    self._wake.set()
        elif isinstance(value, LogData):
            req = self._request
            if req is None or value.log_id != req.log_id:
                return  # a late answer to an earlier download, or another client's
            req.chunk.add(value.ofs, value.data)
            first, req.last_rx_s = req.last_rx_s is None, self.clock()
            if value.ofs < req.end <= value.ofs + len(value.data) or req.chunk.complete:  # the burst's last piece
                req.done = True
                self._wake.set()
            elif first:
                self._wake.set()  # the waiter moves from the reply time-out to the (shorter) gap time-out

    async def _wait(self, finished: Callable[[], bool], quiet_until: Callable[[], float]) -> bool:
        """Until ``finished()`` (True), or the clock passes ``quiet_until()`` (False): the time-out
        after the newest answer, moved on by every answer that comes."""
        while not finished():
            left = quiet_until() - self.clock()
            if left <= 0:
                return False
            self._wake.clear()
            await wait_set(self._wake, left)  # answers may have come meanwhile: quiet_until() decides
        return True

    # -- listing ---------------------------------------------------------------------------
    async def list_logs(self) -> list[LogEntry]:
        """Every log on the vehicle, by id (LOG_REQUEST_LIST, sent again while answers are missing)."""
        listing = self._listing = Listing()
        try:
            for _ in range(self.list_attempts):
                self.send(codec.log_request_list(self.target()))
                self._list_rx_s = self.clock()
                if await self._wait(lambda: listing.complete, lambda: self._list_rx_s + self.list_timeout_s):
                    self.listed = True
                    return listing.logs
        finally:
            self._listing = None
        if listing.num_logs is not None:
            raise LogError(f"only {len(listing.entries)} of {listing.num_logs} LOG_ENTRY arrived "
                           f"after {self.list_attempts} LOG_REQUEST_LIST")
        raise NoAnswer(f"no LOG_ENTRY from system {self.target()} after {self.list_attempts} LOG_REQUEST_LIST "
                       f"({self.list_timeout_s:g} s each): it does not answer the log protocol on this link, "
                       "or it is a PX4 with no logs (PX4 then sends nothing)")

    async def settled(self, entry: LogEntry, pause_s: float = SETTLE_PAUSE_S,
                      listings: int = SETTLE_LISTINGS) -> LogEntry:
        """``entry`` once two listings agree on its size (a logger that just closed it may still be
        writing its last buffer); the last one seen if they never agree."""
        for _ in range(listings):
            await asyncio.sleep(pause_s)  # no event says the logger is done: compare two listings apart
            again = next((e for e in await self.list_logs() if e.log_id == entry.log_id
                          and e.time_utc_s >= entry.time_utc_s), None)
            if again is None:
                raise LogError(f"log {entry.log_id} is gone from the vehicle's listing")
            if again.size_bytes == entry.size_bytes:
                return again
            entry = again
        return entry

    # -- downloading -----------------------------------------------------------------------
    async def fetch(self, entry: LogEntry, dest: Path, timeout_s: float | None = None,
                    progress: Callable[[int, int], None] | None = None) -> FetchResult:
        """Download ``entry`` into ``dest`` (which must not exist): written to ``.<name>.part`` beside
        it (created exclusively), checked against LOG_ENTRY's size, then linked to ``dest`` (which
        never replaces a file) and the part removed. Any failure removes the part: ``dest`` is
        whole or absent. ``timeout_s``: the whole download's bound (None: only the retries')."""
        if not self.listed:
            await self.list_logs()  # PX4 answers no LOG_REQUEST_DATA before a listing
        if dest.exists():
            raise FileExistsError(errno.EEXIST, "exists already (a download never replaces a file)", str(dest))
        part = dest.with_name(f".{dest.name}.part")
        fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        t0 = self.clock()
        deadline = None if timeout_s is None else t0 + timeout_s
        result = FetchResult(entry.log_id, dest, entry.size_bytes, 0.0, time_utc_s=entry.time_utc_s)
        try:
            try:
                ofs = 0
                while ofs < entry.size_bytes:
                    end = min(entry.size_bytes, ofs + self.sizer.bytes)
                    chunk = Reassembly(ofs, end)
                    await self._fill(entry, chunk, deadline, result)
                    os.pwrite(fd, chunk.data(), ofs)
                    ofs = end
                    if progress is not None:
                        progress(ofs, entry.size_bytes)
                os.fsync(fd)
            finally:
                os.close(fd)
                self._request = None
                self.send(codec.log_request_end(self.target()))
            written = os.stat(part).st_size
            if written != entry.size_bytes:
                raise LogError(f"log {entry.log_id}: {written} bytes written, LOG_ENTRY says {entry.size_bytes}")
            os.link(part, dest)  # exclusive: fails, rather than replace, if dest appeared meanwhile
        except BaseException:
            part.unlink(missing_ok=True)
            raise
        part.unlink()
        result.seconds = self.clock() - t0
        result.chunk_bytes = self.sizer.bytes
        return result

    async def _fill(self, entry: LogEntry, chunk: Reassembly, deadline: float | None, result: FetchResult) -> None:
        """Request ``chunk`` until it is whole: its holes again after each burst (the first hole
        each time: PX4 serves one request at a time). Fails after ``retries`` requests in a row
        that bring nothing new, or past ``deadline``. The first request's outcome sizes the next
        chunk: whole, larger; with holes, smaller (nothing at all is a lost request, not a full
        buffer: no change)."""
        silent = 0
        for attempt in itertools.count():
            if chunk.complete:
                break
            if deadline is not None and self.clock() > deadline:
                raise LogError(f"log {entry.log_id}: timed out at byte {chunk.missing()[0][0]} of {entry.size_bytes} "
                               f"(the time allowed for {entry.size_bytes / 1e6:.1f} MB ran out)")
            a, b = chunk.missing()[0]
            req = self._request = _Request(entry.log_id, b, chunk, sent_s=self.clock())
            before = chunk.received_bytes
            self.send(codec.log_request_data(self.target(), entry.log_id, a, b - a))
            result.requests += 1
            result.rerequests += attempt > 0
            await self._wait(lambda: req.done, lambda: (req.sent_s + self.reply_timeout_s if req.last_rx_s is None
                                                        else req.last_rx_s + self.gap_timeout_s))
            if chunk.received_bytes == before:
                silent += 1
                if silent > self.retries:
                    raise NoAnswer(f"log {entry.log_id}: no LOG_DATA at byte {a} of {entry.size_bytes} after "
                                   f"{silent} requests ({self.reply_timeout_s:g} s each)")
                continue
            silent = 0
            if attempt == 0:
                (self.sizer.clean if chunk.complete else self.sizer.lossy)()
        result.duplicate_bytes += chunk.duplicate_bytes


# -- a link of our own (flightctl logs) ------------------------------------------------------------
class LogSession:
    """``async with LogSession(url) as s``: the link, the telemetry and a :class:`LogClient`, as the
    vehicle's companion (its system id, component 191 unless told), a HEARTBEAT a second, and the
    vehicle's first HEARTBEAT waited for (:class:`NoAnswer` after ``connect_timeout_s``)."""

    def __init__(self, url: str, connect_timeout_s: float = 10.0, system_id: int | None = None,
                 component_id: int = codec.COMPANION_COMPONENT_ID, target_system: int | None = None,
                 baud: int | None = None, signing_key: bytes | None = None, **client_options):
        from flightctl.mavlink.link import MavlinkLink
        from flightctl.mavlink.offboard import Offboard
        from flightctl.mavlink.telemetry import Telemetry, TelemetryReader

        self.url = url
        self.connect_timeout_s = connect_timeout_s
        self.tm = Telemetry()
        self.link = MavlinkLink(url, system_id=system_id, component_id=component_id, baud=baud,
                                signing_key=signing_key)
        self.client = LogClient(self.link.send, self._vehicle, **client_options)
        self.reader = TelemetryReader(self.tm, lambda: (self.link.system_id, self.link.component_id), target_system,
                                      on_vehicle=self.link.follow_vehicle, on_log=self.client.on_log)
        self.offboard = Offboard(self.link.send, self.tm, self._vehicle)
        self._heartbeat: asyncio.Task | None = None

    def _vehicle(self) -> int:
        return self.tm.system_id or codec.DEFAULT_SYSTEM_ID

    async def _heartbeats(self) -> None:
        while True:
            self.link.send(codec.heartbeat())
            await asyncio.sleep(1.0)

    async def __aenter__(self) -> "LogSession":
        from flightctl.mavlink.offboard import CommandRefused

        await self.link.open(self.reader.on_message)
        self._heartbeat = asyncio.create_task(self._heartbeats(), name="log-session-heartbeat")
        try:
            await self.offboard.wait_for(lambda: self.tm.heartbeat is not None, self.connect_timeout_s,
                                         f"a HEARTBEAT on {self.url}")
        except CommandRefused as exc:
            await self.__aexit__(None, None, None)
            raise NoAnswer(f"no vehicle: {exc}") from None
        return self

    async def __aexit__(self, *exc) -> None:
        if self._heartbeat is not None:
            self._heartbeat.cancel()
            await asyncio.gather(self._heartbeat, return_exceptions=True)
        self.link.close()

    @property
    def armed(self) -> bool:
        return bool(self.tm.armed)


# -- after a flight (fly --fetch-ulog) ---------------------------------------------------------------
async def fetch_flight_ulog(send: Callable[[object], object], tm, reader, offboard, dest: Path,
                            say: Callable[[str], None] = lambda text: None,
                            disarm_wait_s: float = DISARM_WAIT_S, **client_options) -> dict:
    """The flight's ULog (the vehicle's newest log) into ``dest``, over the flight's own link.

    ``send``, ``tm``, ``reader``, ``offboard``: the flight's link send, Telemetry, TelemetryReader
    (its ``on_log`` hook is taken for the download) and Offboard; ``client_options``: the
    :class:`LogClient`'s time-outs and retries. Waits up to ``disarm_wait_s``
    for a landed vehicle to disarm (PX4 closes the log at disarm); the download is bounded by
    ``AFTER_FLIGHT_BASE_S + size / AFTER_FLIGHT_MIN_RATE_B_S``. Never raises (but cancellation):
    the answer is ``{"fetched": True, "path", "size_bytes", ...}`` or ``{"fetched": False,
    "reason": one line}``, for the flight's summary.
    """
    from flightctl.mavlink.offboard import CommandRefused

    client = LogClient(send, lambda: tm.system_id or codec.DEFAULT_SYSTEM_ID, **client_options)
    reader.on_log = client.on_log
    try:
        if tm.heartbeat is None:
            return {"fetched": False, "reason": "no vehicle"}
        if tm.armed:
            if tm.landed_state_known and tm.airborne:
                return {"fetched": False, "reason": "the vehicle is still armed and airborne (PX4 closes the ULog "
                                                    "at disarm)"}
            try:
                await offboard.wait_for(lambda: not tm.armed, disarm_wait_s, "the vehicle to disarm")
            except CommandRefused:
                return {"fetched": False, "reason": f"the vehicle is still armed {disarm_wait_s:g} s after the "
                                                    "hand-back (PX4 closes the ULog at disarm)"}
        logs = await client.list_logs()
        if not logs:
            return {"fetched": False, "reason": "the vehicle has no logs"}
        entry = await client.settled(newest(logs))
        timeout_s = AFTER_FLIGHT_BASE_S + entry.size_bytes / AFTER_FLIGHT_MIN_RATE_B_S
        say(f"fetching log {entry.log_id} ({entry.size_bytes / 1e6:.1f} MB) into {dest}")
        result = await client.fetch(entry, dest, timeout_s=timeout_s)
        say(f"fetched {dest.name}: {result.size_bytes / 1e6:.1f} MB in {result.seconds:.1f} s "
            f"({result.throughput_kB_s:.0f} kB/s)")
        return {"fetched": True, **result.doc()}
    except LogError as exc:
        return {"fetched": False, "reason": str(exc)}
    except OSError as exc:
        return {"fetched": False, "reason": f"{dest}: {exc.strerror or exc}"}
    except Exception as exc:  # noqa: BLE001 - a failure to fetch is a note in the summary, never the flight's end
        LOG.exception("fetching the flight's ULog failed")
        return {"fetched": False, "reason": f"internal error: {exc.__class__.__name__}: {exc}"}
    finally:
        reader.on_log = None


__all__ = ["ChunkSizer", "FetchResult", "Listing", "LogClient", "LogError", "LogSession", "NoAnswer", "Reassembly",
           "entry_doc", "fetch_flight_ulog", "log_file_name", "newest", "utc_text"]
