"""A serial device under a :class:`~flightctl.mavlink.link.MavlinkLink` (pyserial, which pymavlink
uses too): a reader thread that hands bytes to the event loop, a writer thread from a bounded
queue (:class:`~flightctl.mavlink.link_io.SerialSender`: a port that does not drain never blocks
the loop), and a device that goes away (a USB cable pulled) reopened once a second.

Everything it reports happens in the event loop: bytes (``on_bytes``), a failed write
(``on_tx_error``), the device lost and open again (``on_event``, with the counters).
"""

from __future__ import annotations

import asyncio
import logging
import threading
from typing import Callable

from flightctl.mavlink.link_io import SerialSender

FLOW_CONTROL = ("none", "rtscts")
REOPEN_EVERY_S = 1.0
READ_TIMEOUT_S = 0.05  # the reader thread checks this often whether the port was closed
WRITE_TIMEOUT_S = 0.5  # a stuck port shows as a tx_error, and the writer thread moves on


class SerialError(ValueError):
    """The device cannot be opened (one line)."""


class SerialPort:
    """``device`` at ``baud``; ``flow_control`` none | rtscts; ``tx_frames``: the writer's queue bound."""

    def __init__(self, device: str, baud: int, flow_control: str, tx_frames: int,
                 on_bytes: Callable[[bytes], None], on_tx_error: Callable[[BaseException], None],
                 on_event: Callable[[str, int], None], counters):
        if flow_control not in FLOW_CONTROL:
            raise SerialError(f"flow control must be none or rtscts (got {flow_control!r})")
        self.device, self.baud, self.flow_control, self.tx_frames = device, baud, flow_control, tx_frames
        self.on_bytes, self.on_tx_error, self.on_event, self.counters = on_bytes, on_tx_error, on_event, counters
        self._port = None
        self._tx: SerialSender | None = None
        self._reopen: asyncio.Task | None = None
        self._closed = False

    @property
    def ready(self) -> bool:
        """Open, with a writer to hand frames to."""
        return self._tx is not None

    def open(self, loop: asyncio.AbstractEventLoop, wait_for_device: bool = False) -> None:
        """Open now; a device that is not there is a :class:`SerialError`, or with ``wait_for_device``
        (a USB adapter still enumerating) waited for."""
        try:
            self._start(loop)
        except SerialError as exc:
            if not wait_for_device:
                raise
            self._lost(exc)

    def write(self, data: bytes) -> bool:
        """Queue a frame for the writer thread; False (dropped, counted by the caller) when full."""
        return self._tx is not None and self._tx.put(data)

    def close(self) -> None:
        self._closed = True
        if self._reopen is not None:
            self._reopen.cancel()
        if self._tx is not None:
            self._tx.close(drain_s=0.5)  # the last frames (a hand-back) still leave
            self._tx = None
        if self._port is not None:
            self._port.close()
            self._port = None

    # -- inside -----------------------------------------------------------------------------
    def _start(self, loop: asyncio.AbstractEventLoop) -> None:
        import serial

        try:
            port = serial.Serial(self.device, self.baud, timeout=READ_TIMEOUT_S, write_timeout=WRITE_TIMEOUT_S,
                                 rtscts=self.flow_control == "rtscts")
        except (OSError, ValueError, serial.SerialException) as exc:
            raise SerialError(f"cannot open {self.device}: {exc}") from None
        self._port = port
        # pyserial's close() drops its fd before it clears is_open: a write in between is on a closed port
        self._tx = SerialSender(port.write, loop, self.tx_frames, self.on_tx_error,
                                lambda: port.is_open and getattr(port, "fd", 0) is not None)

        def reader():
            while port.is_open:
                try:
                    # what is there, or the first byte to come (within the timeout): read(4096) alone
                    # would wait the whole timeout (50 ms) for a 4 KiB that a 50 Hz stream rarely fills
                    data = port.read(max(1, port.in_waiting))
                except (OSError, TypeError, serial.SerialException) as exc:
                    try:  # unplugged (or closed by us): the loop decides which
                        loop.call_soon_threadsafe(self._lost, exc, port)
                    except RuntimeError:
                        pass
                    return
                if data:
                    try:
                        loop.call_soon_threadsafe(self.on_bytes, data)
                    except RuntimeError:  # the loop closed under us
                        return

        threading.Thread(target=reader, name="mavlink-serial", daemon=True).start()

    def _lost(self, exc: BaseException, port=None) -> None:
        """The device went away (or was never there): close what is left and reopen it once a second."""
        if self._closed or (port is not None and port is not self._port):
            return
        if port is not None:
            self.counters.lost += 1
            self.on_event(f"serial {self.device} lost ({exc.__class__.__name__}: {exc})", logging.WARNING)
        self.counters.last_error = f"{self.device}: {exc}"
        if self._tx is not None:
            self._tx.close(drain_s=0.0)
            self._tx = None
        if self._port is not None:
            try:
                self._port.close()
            except Exception:  # a vanished device may refuse even that
                pass
            self._port = None
        self._reopen = asyncio.get_running_loop().create_task(self._reopen_loop(), name="mavlink-serial-reopen")

    async def _reopen_loop(self) -> None:
        while not self._closed:
            await asyncio.sleep(REOPEN_EVERY_S)
            try:
                self._start(asyncio.get_running_loop())
            except SerialError as exc:
                self.counters.last_error = str(exc)
                continue
            if self.counters.lost:
                self.counters.reopened += 1
            self.on_event(f"serial {self.device} open again", logging.INFO)
            return
