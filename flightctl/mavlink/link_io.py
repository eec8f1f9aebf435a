"""The MAVLink link's blocking I/O, run off the event loop (used by :mod:`flightctl.mavlink.link`).

* :class:`TlogWriter`: the raw ``.tlog`` through a :class:`~flightctl.disk.DiskWriter`.
* :class:`SerialSender`: a serial port's writer thread with a bounded queue.
"""

from __future__ import annotations

import asyncio
import os
import queue
import struct
import threading
import time
from pathlib import Path
from typing import Callable, Protocol

from flightctl.disk import DiskWriter

_TLOG_STAMP = struct.Struct(">Q")


class ChunkSink(Protocol):
    """Where whole chunks of bytes go without blocking (:class:`~flightctl.disk.DiskSink`)."""

    def write(self, data: bytes) -> bool: ...


class TlogWriter:
    """Raw MAVLink log: ``>Q`` microseconds since the epoch, then the frame, one chunk per frame
    (the file never holds a torn frame but at the very end after a kill).

    ``target``: a path (a disk writer of its own, the file created with O_EXCL, closed by
    :meth:`close`), or a sink of the run's :class:`DiskWriter` (closed by the writer's owner).
    """

    def __init__(self, target: Path | ChunkSink):
        self._own: DiskWriter | None = None
        if isinstance(target, (str, os.PathLike)):
            self._own = DiskWriter(name="tlog-writer")
            try:
                target = self._own.open(Path(target))
            except BaseException:
                self._own.close()
                raise
        self.sink = target

    def write(self, data: bytes) -> None:
        """Stamp and queue one frame (the stamp is taken now: when it arrived or left)."""
        self.sink.write(_TLOG_STAMP.pack(int(time.time() * 1e6)) + data)

    def flush(self) -> None:
        """Ask its own writer to write now (returns at once; a shared writer paces itself)."""
        if self._own is not None:
            self._own.wake()

    def close(self) -> None:
        if self._own is not None:
            self._own.close()  # waits until every queued frame is written and synced


class SerialSender:
    """A serial port's writer thread: frames from a bounded queue, so a port that does not drain
    (a full kernel buffer, flow control, a write timeout) blocks this thread, never the loop.

    ``write``: the port's blocking write; ``max_frames``: queue bound (a full queue refuses the
    frame: :meth:`put` returns False, and the caller counts it); ``on_error(exc)``: a failed write,
    called in ``loop`` (the counters are the event loop's); ``port_open()``: False ends the thread
    after an error (the port was closed).
    """

    def __init__(self, write: Callable[[bytes], object], loop: asyncio.AbstractEventLoop, max_frames: int,
                 on_error: Callable[[BaseException], None], port_open: Callable[[], bool] = lambda: True):
        self._write, self._loop, self.max_frames = write, loop, max_frames
        self._on_error, self._port_open = on_error, port_open
        self._queue: queue.SimpleQueue = queue.SimpleQueue()  # put() never blocks; get() wakes the thread
        self._thread = threading.Thread(target=self._run, name="mavlink-serial-tx", daemon=True)
        self._thread.start()

    def put(self, data: bytes) -> bool:
        """Queue one frame and return at once; False (not queued) when ``max_frames`` wait already."""
        if self._queue.qsize() >= self.max_frames:
            return False
        self._queue.put(data)
        return True

    def _run(self) -> None:
        failed: BaseException | None = None  # the write failure this streak began with
        while (data := self._queue.get()) is not None:
            try:
                self._write(data)
                failed = None
            except Exception as exc:  # SerialTimeoutException, OSError, a port closed under us
                if not self._port_open():
                    # the loop closed the port under this write (the device was lost; pyserial then
                    # raises TypeError on its fd): the reason is the first failure's, or the loss
                    exc = failed or ConnectionError("serial port closed: the device was lost")
                failed = exc
                try:
                    self._loop.call_soon_threadsafe(self._on_error, exc)
                except RuntimeError:  # the loop closed
                    return
                if not self._port_open():
                    self._count_left_unwritten(exc)
                    return

    def _count_left_unwritten(self, exc: BaseException) -> None:
        """The port is gone: each frame still queued is a failed write too (never lost uncounted)."""
        while True:
            try:
                data = self._queue.get_nowait()
            except queue.Empty:
                return
            if data is None:
                return
            try:
                self._loop.call_soon_threadsafe(self._on_error, exc)
            except RuntimeError:  # the loop closed
                return

    def close(self, drain_s: float) -> None:
        """Let it write what is queued (a last hand-back command) for up to ``drain_s``, then stop."""
        self._queue.put(None)
        self._thread.join(drain_s)
