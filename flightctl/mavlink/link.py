"""The MAVLink link of the companion computer: it owns the socket (or serial port), nothing else does.

Bytes arrive through asyncio (a datagram protocol for UDP, streams for TCP, a reader thread
for serial), are parsed with ``MAVLink(file=None).parse_buffer`` (never the blocking
``recv_match``) and handed to a callback with their arrival time. Malformed input is counted
and dropped. Every message goes out through :meth:`MavlinkLink.send`, which frames it with the
link's identity (the vehicle's system id, component 191 by default) and advances the link's
sequence number, so the receiver can count lost frames. Every frame in or out can go to a
``.tlog`` (8-byte big-endian microseconds, then the raw frame: what MAVProxy and QGroundControl
read), written by a disk-writer thread; a tlog is created for one flight and never appended to.

Nothing here blocks the event loop: UDP and TCP writes go to the kernel or the transport's
buffer, a serial port is written by a thread of its own from a bounded queue (full: the frame is
dropped and counted in ``tx_dropped``), the tlog is queued for its writer thread (both threads in
:mod:`flightctl.mavlink.link_io`). An exception in the consumer (``on_message``) is not a bad
frame: it is counted in ``consumer_errors`` and handed to ``on_error``; the link carries on.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from flightctl.mavlink import signing
from flightctl.mavlink.codec import COMPANION_COMPONENT_ID, DEFAULT_SYSTEM_ID, new_mavlink, reset_parser
from flightctl.mavlink.datagram import decode_datagram
from flightctl.mavlink.link_io import ChunkSink, TlogWriter  # noqa: F401 (TlogWriter: re-exported)
from flightctl.mavlink.serial_port import FLOW_CONTROL, SerialError, SerialPort

LOG = logging.getLogger("flightctl.link")
MessageCallback = Callable[[object, float], None]
ErrorCallback = Callable[[BaseException, object], None]  # (the exception, the message being handled)

DEFAULT_BAUD = 115200  # pymavlink's default; USB (ttyACM) ignores it
URL_FORMS = ("udpin://HOST:PORT (udp://:14540, udpin:0.0.0.0:14540), udpout://HOST:PORT, "
             "tcpout://HOST:PORT (tcp://), tcpin://HOST:PORT, serial:///dev/ttyACM0:921600, /dev/ttyACM0")


class LinkError(ValueError):
    """A connection URL or device that cannot be used (one line)."""


@dataclass(frozen=True)
class Endpoint:
    kind: str  # udpin, udpout, tcpin, tcpout, serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial {self.device} at {self.baud} baud"
        return f"{self.kind} {self.host}:{self.port}"


# MAVSDK's and pymavlink's scheme names -> ours: udp:// and udp: listen, tcp:// and tcp: connect
_SCHEMES = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcpout", "tcpout": "tcpout",
            "tcpin": "tcpin", "serial": "serial"}


def parse_url(url: str, baud: int | None = None) -> Endpoint:
    """Every form MAVSDK and pymavlink users type.

    ``udp://:14540`` and ``udpin://0.0.0.0:14540`` (listen; an empty host is every interface),
    ``udpout://HOST:PORT``, ``tcp://HOST:PORT`` and ``tcpout:`` (connect), ``tcpin://HOST:PORT``
    (listen for one connection), ``serial:///dev/ttyACM0:921600``, ``serial:/dev/ttyACM0``, and a
    bare device ``/dev/ttyACM0`` or ``/dev/ttyACM0,921600`` (pymavlink). Each scheme also takes
    the single-colon form (``udpin:0.0.0.0:14540``). ``baud`` applies where the URL gives none.
    """
    text = url.strip()
    if text.startswith("/"):
        device, _, rate = text.partition(",")
        return Endpoint("serial", device=device, baud=_baud(url, rate, baud))
    scheme, sep, rest = text.partition(":")
    kind = _SCHEMES.get(scheme.lower())
    if not sep or kind is None:
        raise LinkError(f"bad connection URL {url!r}: expected one of {URL_FORMS}")
    rest = rest[2:] if rest.startswith("//") else rest
    if kind == "serial":
        device, rate = rest, ""
        head, colon, tail = rest.rpartition(":")
        if colon and tail.isdigit():
            device, rate = head, tail
        if not device.startswith("/") and not device.upper().startswith("COM"):
            raise LinkError(f"bad connection URL {url!r}: expected serial:///dev/ttyXXX[:BAUD]")
        return Endpoint("serial", device=device, baud=_baud(url, rate, baud))
    host, colon, port = rest.rpartition(":")
    if not colon or not port.isdigit() or not 0 < int(port) < 65536:
        raise LinkError(f"bad connection URL {url!r}: expected {kind}://HOST:PORT with a port in 1-65535")
    if not host:
        if kind in ("udpout", "tcpout"):
            raise LinkError(f"bad connection URL {url!r}: {kind} needs the host to send to")
        host = "0.0.0.0"
    return Endpoint(kind, host, int(port))


def _baud(url: str, text: str, default: int | None) -> int:
    if not text:
        return default or DEFAULT_BAUD
    if not text.isdigit() or not 50 <= int(text) <= 20_000_000:
        raise LinkError(f"bad connection URL {url!r}: baud rate {text!r} is not a number in 50-20000000")
    return int(text)


@dataclass
class LinkCounters:
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    tx_messages: int = 0  # frames handed on: to the kernel (UDP), the transport (TCP), the serial writer's queue
    tx_errors: int = 0
    tx_dropped: int = 0  # serial: the writer's queue was full (the port is not draining), the frame never left
    consumer_errors: int = 0  # exceptions raised by on_message (a bug of ours, not a bad frame)
    tx_no_peer: int = 0  # frames that had nowhere to go yet (udpin before the vehicle spoke)
    rx_unsigned: int = 0  # dropped by a signing link: no signature
    rx_bad_signature: int = 0  # dropped by a signing link: wrong key, or a replayed (old) timestamp
    last_rx_s: float = field(default=0.0)
    last_error: str = ""
    lost: int = 0  # serial: the device went away (unplugged), and the link reopens it
    reopened: int = 0


class MavlinkLink:
    """One MAVLink connection; ``on_message(msg, arrival_monotonic_s)`` runs in the event loop.

    ``system_id``: our system id; None follows the vehicle (:meth:`follow_vehicle`), starting at
    PX4's default 1. ``component_id``: MAV_COMP_ID_ONBOARD_COMPUTER unless told otherwise.
    ``signing_key``: sign what we send (signature link id ``link_id``) and drop whatever arrives
    unsigned, badly signed or replayed.
    ``tlog``: a path (a writer thread of its own) or a sink of the run's DiskWriter, or None.
    ``on_error(exc, msg)``: called (in the event loop, inside the ``except``) when ``on_message``
    raises; counted in ``consumer_errors`` either way, and the link carries on.
    ``reply_to`` (udpin): ``"vehicle"`` sends to where the vehicle (:meth:`follow_vehicle`) speaks
    from, and to whoever spoke last until it is known; ``"any"`` always to whoever spoke last on
    the port, whatever its system id (a ground station's port: QGroundControl is system 255).
    ``serial_tx_frames``: the serial writer's queue bound (frames; ~1 s of setpoints at 50 Hz).
    """

    def __init__(self, url: str, on_message: MessageCallback | None = None, tlog: Path | ChunkSink | None = None,
                 clock: Callable[[], float] = time.monotonic, system_id: int | None = None,
                 component_id: int = COMPANION_COMPONENT_ID, baud: int | None = None,
                 signing_key: bytes | None = None, link_id: int = 0, on_error: ErrorCallback | None = None,
                 reply_to: str = "vehicle", serial_tx_frames: int = 64, flow_control: str = "none",
                 wait_for_device: bool = False):
        if reply_to not in ("vehicle", "any"):
            raise ValueError(f"reply_to must be 'vehicle' or 'any', not {reply_to!r}")
        self.endpoint = parse_url(url, baud)
        self.on_message = on_message
        self.on_error = on_error
        self.reply_to = reply_to
        if flow_control not in FLOW_CONTROL:
            raise LinkError(f"flow control must be none or rtscts (got {flow_control!r})")
        self.wait_for_device = wait_for_device  # serial: a device not there yet is waited for, not an error
        self.events: list[tuple[float, str]] = []  # (monotonic s, what): lost and reopened devices, for the record
        self.counters = LinkCounters()
        self._clock = clock
        self._fixed_system_id = system_id is not None
        self.tx = new_mavlink(system_id if system_id is not None else DEFAULT_SYSTEM_ID, component_id)
        self._rx = new_mavlink()
        self.signed = signing_key is not None
        if signing_key is not None:
            signing.sign_outgoing(self.tx, signing_key, link_id)
            signing.require_signed(self._rx, signing_key)
        self._tlog = TlogWriter(tlog) if tlog is not None else None
        self._transport = None
        self._writer: asyncio.StreamWriter | None = None
        self._server: asyncio.AbstractServer | None = None
        self._serial = None if self.endpoint.kind != "serial" else SerialPort(
            self.endpoint.device, self.endpoint.baud, flow_control, serial_tx_frames, self.feed, self._tx_error,
            self._event, self.counters)
        self._remote: tuple | None = None  # udpin: where to send (the vehicle's address once known)
        self._address_of: dict[int, tuple] = {}  # udpin: system id -> the address it last spoke from
        self._vehicle: int | None = None
        self._tasks: list[asyncio.Task] = []
        self._closed = False

    # -- identity --------------------------------------------------------------------------
    @property
    def system_id(self) -> int:
        return self.tx.srcSystem

    @property
    def component_id(self) -> int:
        return self.tx.srcComponent

    def follow_vehicle(self, vehicle_system_id: int) -> None:
        """The vehicle we fly: speak as one of its components (unless a system id was given) and,
        listening on UDP, send to where it speaks from (several vehicles may share the port;
        with ``reply_to="any"`` still to whoever spoke last)."""
        self._vehicle = vehicle_system_id
        if not self._fixed_system_id:
            self.tx.srcSystem = vehicle_system_id
        if self.reply_to == "vehicle" and vehicle_system_id in self._address_of:
            self._remote = self._address_of[vehicle_system_id]

    # -- receiving -------------------------------------------------------------------------
    def feed(self, data: bytes, datagram: bool = False, sender: tuple | None = None) -> None:
        """Parse bytes from the wire and dispatch every good message.

        ``datagram``: ``data`` is one whole UDP datagram, so no frame continues past it;
        ``sender``: its address (udpin: where replies go, see ``reply_to``; only a good frame,
        signed when the link signs, can move them).
        """
        now = self._clock()
        self.counters.rx_bytes += len(data)
        # a whole datagram of plain frames needs no stream parser (the parser is empty between datagrams)
        msgs = decode_datagram(data) if datagram and not self.signed else None
        if msgs is None:
            try:
                msgs = self._rx.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some malformed headers: drop what it held
                self.counters.rx_bad += 1
                reset_parser(self._rx)
                return
            if datagram:
                if len(self._rx.buf) > self._rx.buf_index:
                    self.counters.rx_bad += 1  # a torn or fake frame
                reset_parser(self._rx)
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                if not self.signed or "signature" not in getattr(msg, "reason", ""):
                    self.counters.rx_bad += 1
                continue
            self.counters.rx_messages += 1
            self.counters.last_rx_s = now
            if sender is not None:
                system = msg.get_srcSystem()
                self._address_of[system] = sender
                if self.reply_to == "any" or self._vehicle is None or system == self._vehicle:
                    self._remote = sender  # reply to whoever talks to us, as PX4 does, until we know the vehicle
            if self._tlog:
                self._tlog.write(msg.get_msgbuf())
            try:
                self.on_message(msg, now)
            except Exception as exc:  # a bug of ours, not a bad frame: count it, report it, carry on
                self.counters.consumer_errors += 1
                if self.on_error is not None:
                    try:
                        self.on_error(exc, msg)
                    except Exception:  # noqa: BLE001 - the error path must not kill the link either
                        pass
        if self.signed:
            self.counters.rx_unsigned, self.counters.rx_bad_signature = signing.rejected(self._rx)

    # -- sending ---------------------------------------------------------------------------
    def send(self, msg) -> bool:
        """Frame ``msg`` as us and hand it on without blocking; False if there is nowhere to send
        it yet or it was dropped. The sequence number advances only for frames handed on ("sent":
        to the kernel for UDP, the transport's buffer for TCP, the writer's queue for serial; a
        serial write that then fails is a tx_error, and the receiver sees the gap as a loss)."""
        if not self._can_send():
            self.counters.tx_no_peer += 1
            return False
        if self.signed:
            signing.keep_time(self.tx)
        data = msg.pack(self.tx)
        if not self._write(data):
            return False
        self.tx.seq = (self.tx.seq + 1) % 256
        return True

    def send_raw(self, data: bytes) -> bool:
        """Forward someone else's frame verbatim (its own identity, sequence and signature)."""
        if not self._can_send():
            self.counters.tx_no_peer += 1
            return False
        return self._write(data)

    def _can_send(self) -> bool:
        if self._transport is not None:
            return self.endpoint.kind != "udpin" or self._remote is not None
        return self._writer is not None or (self._serial is not None and self._serial.ready)

    def _write(self, data: bytes) -> bool:
        try:
            if self._transport is not None:
                if self.endpoint.kind == "udpin":
                    self._transport.sendto(data, self._remote)
                else:
                    self._transport.sendto(data)
            elif self._writer is not None:
                self._writer.write(data)
            elif not self._serial.write(data):
                self.counters.tx_dropped += 1  # the port is not draining: never wait for it
                return False
        except Exception as exc:  # OSError, a closed transport
            self._tx_error(exc)
            return False
        self.counters.tx_messages += 1
        if self._tlog:
            self._tlog.write(data)
        return True

    def _tx_error(self, exc: BaseException) -> None:
        """A frame that did not leave (here, the UDP transport's report, or the serial thread's)."""
        self.counters.tx_errors += 1
        self.counters.last_error = f"{exc.__class__.__name__}: {exc}"

    @property
    def mav(self):
        """The encoder with this link's identity (for tests; send messages with :meth:`send`)."""
        return self.tx

    # -- lifecycle -------------------------------------------------------------------------
    async def open(self, on_message: MessageCallback | None = None, on_error: ErrorCallback | None = None) -> None:
        """Bind, connect or open the device; ``on_message`` and ``on_error`` (if given) are the
        consumer from now on (so a consumer built after the link, e.g. one that also writes to it,
        is wired here, once everything exists)."""
        if on_message is not None:
            self.on_message = on_message
        if on_error is not None:
            self.on_error = on_error
        if self.on_message is None:
            raise ValueError("a link needs a consumer for what it receives (on_message)")
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.kind in ("udpin", "udpout"):
            link = self

            class _Proto(asyncio.DatagramProtocol):
                def datagram_received(self, data, addr):
                    link.feed(data, datagram=True, sender=addr if ep.kind == "udpin" else None)

                def error_received(self, exc):
                    link._tx_error(exc)

            if ep.kind == "udpin":
                self._transport, _ = await loop.create_datagram_endpoint(_Proto, local_addr=(ep.host, ep.port))
            else:
                self._transport, _ = await loop.create_datagram_endpoint(_Proto, remote_addr=(ep.host, ep.port))
            sock = self._transport.get_extra_info("socket")
            try:  # room for a burst (a lockstep SITL at full speed, PX4 at a speed factor) while we compute
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            except OSError:
                pass
        elif ep.kind == "tcpin":
            self._server = await asyncio.start_server(self._serve_client, ep.host, ep.port)
        elif ep.kind == "tcpout":
            self._tasks.append(asyncio.create_task(self._keep_connected(), name="mavlink-tcp"))
        else:
            try:
                self._serial.open(loop, self.wait_for_device)
            except SerialError as exc:
                raise LinkError(str(exc)) from None

    async def _serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """tcpin: the newest connection is the link (a router or autopilot that reconnects)."""
        if self._writer is not None:
            self._writer.close()
        _no_delay(writer)
        self._writer = writer
        reset_parser(self._rx)
        try:
            await self._read_stream(reader)
        finally:
            if self._writer is writer:
                self._writer = None
            writer.close()

    async def _keep_connected(self) -> None:
        """tcpout: connect, read until the peer closes, reconnect once a second (a restarted router)."""
        ep = self.endpoint
        while not self._closed:
            try:
                reader, self._writer = await asyncio.open_connection(ep.host, ep.port)
                _no_delay(self._writer)
            except OSError as exc:
                self.counters.last_error = f"cannot connect to {ep}: {exc.strerror or exc}"
                await asyncio.sleep(1.0)
                continue
            reset_parser(self._rx)
            try:
                await self._read_stream(reader)
            except OSError as exc:
                self.counters.last_error = f"{ep}: {exc.strerror or exc}"
            finally:
                self._writer.close()
                self._writer = None
            await asyncio.sleep(1.0)

    async def _read_stream(self, reader: asyncio.StreamReader) -> None:
        while data := await reader.read(4096):
            self.feed(data)

    def _event(self, text: str, level: int = logging.WARNING) -> None:
        """A change of the link worth telling (and keeping, for the flight's summary)."""
        LOG.log(level, text)
        self.events.append((self._clock(), text))
        del self.events[:-100]

    def flush_log(self) -> None:
        """Harmless at any rate: the tlog's writer thread writes and syncs on its own."""
        if self._tlog:
            self._tlog.flush()

    def close(self) -> None:
        self._closed = True
        for t in self._tasks:
            t.cancel()
        if self._transport is not None:
            self._transport.close()
        if self._writer is not None:
            self._writer.close()
        if self._server is not None:
            self._server.close()
        if self._serial is not None:
            self._serial.close()
        if self._tlog:
            self._tlog.close()
            self._tlog = None


def _no_delay(writer: asyncio.StreamWriter) -> None:
    """TCP_NODELAY: a setpoint leaves at once (Nagle's algorithm against the peer's delayed ACK
    held each small frame up to 40 ms: a lockstep SITL behind a TCP relay ran at 1x instead of 30x)."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
