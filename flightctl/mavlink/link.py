"""The MAVLink link of the companion computer: it owns the socket, nothing else does.

Bytes arrive through asyncio (a datagram protocol for UDP, a stream for TCP, a reader thread
for serial), are parsed with ``MAVLink(file=None).parse_buffer`` (never the blocking
``recv_match``) and handed to a callback with their arrival time. Malformed input is counted
and dropped. Every frame in or out can go to a ``.tlog`` (8-byte big-endian microseconds,
then the raw frame: the format MAVProxy and QGroundControl read).
"""

from __future__ import annotations

import asyncio
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from flightctl.mavlink.codec import new_mavlink, reset_parser

MessageCallback = Callable[[object, float], None]


class LinkError(ValueError):
    """A connection URL that cannot be used (one line)."""


@dataclass(frozen=True)
class Endpoint:
    kind: str  # udpin, udpout, tcp, serial
    host: str
    port: int
    device: str = ""
    baud: int = 0


def parse_url(url: str) -> Endpoint:
    """``udpin:0.0.0.0:14540``, ``udpin://0.0.0.0:14540``, ``udpout:host:port``, ``udp:`` (= udpin),
    ``tcp:host:port``, ``serial:/dev/ttyUSB0:921600`` (pymavlink and MAVSDK forms)."""
    scheme, sep, rest = url.partition(":")
    if not sep:
        raise LinkError(f"bad connection URL {url!r}: expected e.g. udpin:0.0.0.0:14540")
    rest = rest[2:] if rest.startswith("//") else rest
    scheme = {"udp": "udpin"}.get(scheme, scheme)
    if scheme in ("udpin", "udpout", "tcp"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise LinkError(f"bad connection URL {url!r}: expected {scheme}:HOST:PORT")
        return Endpoint(scheme, host, int(port))
    if scheme == "serial":
        device, _, baud = rest.rpartition(":")
        if not device or not baud.isdigit():
            raise LinkError(f"bad connection URL {url!r}: expected serial:/dev/ttyXXX:BAUD")
        return Endpoint("serial", "", 0, device, int(baud))
    raise LinkError(f"bad connection URL {url!r}: scheme must be udpin, udpout, tcp or serial")


@dataclass
class LinkCounters:
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    tx_messages: int = 0
    tx_errors: int = 0
    last_rx_s: float = field(default=0.0)


class TlogWriter:
    """Raw MAVLink log: ``>Q`` microseconds since the epoch, then the frame. Flushed on request."""

    def __init__(self, path: Path):
        self._f = open(path, "ab", buffering=64 * 1024)

    def write(self, frame: bytes) -> None:
        self._f.write(struct.pack(">Q", int(time.time() * 1e6)) + frame)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class MavlinkLink:
    """One MAVLink connection; ``on_message(msg, arrival_monotonic_s)`` runs in the event loop."""

    def __init__(self, url: str, on_message: MessageCallback, tlog: Path | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.endpoint = parse_url(url)
        self.on_message = on_message
        self.counters = LinkCounters()
        self._clock = clock
        self._parser = new_mavlink()
        self._tlog = TlogWriter(tlog) if tlog else None
        self._transport = None
        self._writer = None
        self._serial = None
        self._remote: tuple | None = None
        self._tasks: list[asyncio.Task] = []

    # -- receiving -------------------------------------------------------------------------
    def feed(self, data: bytes, datagram: bool = False) -> None:
        """Parse bytes from the wire and dispatch every good message.

        ``datagram``: ``data`` is one whole UDP datagram, so no frame continues past it.
        """
        now = self._clock()
        self.counters.rx_bytes += len(data)
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed headers: drop the datagram
            self.counters.rx_bad += 1
            self._parser = new_mavlink()
            return
        if datagram:
            if len(self._parser.buf) > self._parser.buf_index:
                self.counters.rx_bad += 1  # a torn or fake frame
            reset_parser(self._parser)
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.counters.rx_bad += 1
                continue
            self.counters.rx_messages += 1
            self.counters.last_rx_s = now
            if self._tlog:
                self._tlog.write(msg.get_msgbuf())
            try:
                self.on_message(msg, now)
            except Exception:  # a consumer bug must not kill the link; count it
                self.counters.rx_bad += 1

    # -- sending ---------------------------------------------------------------------------
    def send(self, frame: bytes) -> bool:
        """Queue one frame without blocking; False if there is nowhere to send it yet."""
        try:
            if self._transport is not None:
                if self.endpoint.kind == "udpin":
                    if self._remote is None:
                        return False
                    self._transport.sendto(frame, self._remote)
                else:
                    self._transport.sendto(frame)
            elif self._writer is not None:
                self._writer.write(frame)
            elif self._serial is not None:
                self._serial.write(frame)
            else:
                return False
        except OSError:
            self.counters.tx_errors += 1
            return False
        self.counters.tx_messages += 1
        if self._tlog:
            self._tlog.write(frame)
        return True

    @property
    def mav(self):
        """The encoder for frames sent on this link."""
        return self._parser

    # -- lifecycle -------------------------------------------------------------------------
    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.kind in ("udpin", "udpout"):
            link = self

            class _Proto(asyncio.DatagramProtocol):
                def datagram_received(self, data, addr):
                    if ep.kind == "udpin":
                        link._remote = addr  # reply to whoever talks to us, as PX4 does
                    link.feed(data, datagram=True)

                def error_received(self, exc):
                    link.counters.tx_errors += 1

            if ep.kind == "udpin":
                self._transport, _ = await loop.create_datagram_endpoint(_Proto, local_addr=(ep.host, ep.port))
            else:
                self._transport, _ = await loop.create_datagram_endpoint(_Proto, remote_addr=(ep.host, ep.port))
        elif ep.kind == "tcp":
            reader, self._writer = await asyncio.open_connection(ep.host, ep.port)
            self._tasks.append(asyncio.create_task(self._read_stream(reader)))
        else:
            self._open_serial(loop)

    async def _read_stream(self, reader: asyncio.StreamReader) -> None:
        while data := await reader.read(4096):
            self.feed(data)

    def _open_serial(self, loop: asyncio.AbstractEventLoop) -> None:
        try:
            import serial  # pyserial, which pymavlink uses for serial ports
        except ImportError:
            raise LinkError("serial links need pyserial: pip install pyserial") from None
        try:
            self._serial = serial.Serial(self.endpoint.device, self.endpoint.baud, timeout=0.05)
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open {self.endpoint.device}: {exc}") from None
        port = self._serial

        def reader():
            while port.is_open:
                try:
                    data = port.read(4096)
                except (OSError, TypeError):
                    return
                if data:
                    loop.call_soon_threadsafe(self.feed, data)

        threading.Thread(target=reader, name="mavlink-serial", daemon=True).start()

    def flush_log(self) -> None:
        if self._tlog:
            self._tlog.flush()

    def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        if self._transport is not None:
            self._transport.close()
        if self._writer is not None:
            self._writer.close()
        if self._serial is not None:
            self._serial.close()
        if self._tlog:
            self._tlog.close()
            self._tlog = None
