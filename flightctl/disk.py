"""The files of a run folder written by one thread, so nothing on the 50 Hz path waits on a disk.

The event loop hands whole chunks of bytes (one CSV row, one tlog frame, one traceback) to a
:class:`DiskSink`; :meth:`DiskSink.write` only appends to the file's in-memory queue and returns
(the queues of a writer hold at most ``max_chunks`` together; past that a chunk is dropped and
counted: it never blocks). One daemon thread per :class:`DiskWriter` wakes every
``wake_interval_s`` (or when asked), writes each file's queued chunks in one ``os.write`` loop,
and calls ``os.fdatasync`` on a file about once every ``sync_interval_s`` while it has new data
(and once more at close). The thread runs little Python (it pops and joins bytes) between
syscalls that release the GIL, so it does not hold the interpreter long enough to delay a tick.

What survives what: a ``kill -9`` loses what was still queued (at most about ``wake_interval_s``
of data on a healthy disk); a power loss what was written since the last sync (about
``sync_interval_s``). A file only ever holds whole chunks, but for the very end after a kill or a
failed write (disk full: the file is then closed to writes, so a torn chunk can never sit
between whole ones). Files are created exclusively (``O_EXCL``): a run never overwrites or
appends to an earlier one. :meth:`DiskWriter.close` writes everything queued before it returns.

Threads: one producer (the event loop) calls :meth:`DiskSink.write`, :meth:`DiskSink.close`,
:meth:`DiskWriter.open` and :meth:`DiskWriter.close`; each counter is written by one thread only.
"""

from __future__ import annotations

import atexit
import collections
import os
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

DEFAULT_MAX_CHUNKS = 16384  # ~25 s of a flight (50 rows/s and ~600 tlog frames/s) behind a stalled disk
DEFAULT_WAKE_INTERVAL_S = 0.25  # how stale the file may be after a kill -9
DEFAULT_SYNC_INTERVAL_S = 1.0  # how much a power loss may take
BATCH_CHUNKS = 512  # chunks per os.write: bounds how long the thread holds the GIL between syscalls


@dataclass(frozen=True)
class DiskStats:
    """What a :class:`DiskWriter` did, over all its files."""

    bytes_written: int
    chunks_written: int
    chunks_dropped: int  # refused (queue full, file closed) or lost with a failed file
    max_queue_chunks: int  # the deepest the queue ever was
    max_write_s: float  # the slowest os.write loop (one file's batch)
    max_sync_s: float  # the slowest os.fdatasync
    syncs: int
    errors: int  # failed opens, writes and syncs
    last_error: str


class DiskSink:
    """One file of a :class:`DiskWriter` (from :meth:`DiskWriter.open`): ``write(bytes)`` queues a
    whole chunk; ``close()`` ends the file once what was queued before is written."""

    def __init__(self, writer: "DiskWriter", path: Path, fd: int | None):
        self.path = path
        self._writer = writer
        self._fd = fd  # None: created on the first chunk, by the writer thread
        self._queue: collections.deque = collections.deque()  # append (producer), popleft (writer): atomic
        # producer side
        self.chunks_queued = 0
        self.dropped_full = 0  # refused: queue full, or the sink or writer already closed
        self.closed = False
        # writer side
        self.bytes_written = 0
        self.chunks_written = 0
        self.dropped_failed = 0  # lost because the file could not be created or written
        self.error = ""
        self._done = False  # closed or failed: no more writes to its file
        self._dirty = False
        self._last_sync_s = time.monotonic()

    @property
    def dropped(self) -> int:
        return self.dropped_full + self.dropped_failed

    def write(self, data: bytes) -> bool:
        """Queue ``data`` (one whole chunk) and return at once; False if it was dropped."""
        return self._writer._put(self, data)

    def write_text(self, text: str) -> bool:
        """:meth:`write` for text (error.log: one traceback a chunk), UTF-8."""
        return self._writer._put(self, text.encode("utf-8"))

    def close(self) -> None:
        """No more chunks: the thread writes the queued ones, syncs and closes the file."""
        if not self.closed:
            self.closed = True
            self._writer.wake()


class DiskWriter:
    """One daemon thread writing every file of a run folder (flight.csv, flight.tlog, error.log).

    ``max_chunks``: queue bound (chunks, all files together); ``wake_interval_s``: how often the
    thread writes what is queued (s); ``sync_interval_s``: how often a file with new data is
    ``fdatasync``-ed (s).
    """

    def __init__(self, max_chunks: int = DEFAULT_MAX_CHUNKS, wake_interval_s: float = DEFAULT_WAKE_INTERVAL_S,
                 sync_interval_s: float = DEFAULT_SYNC_INTERVAL_S, name: str = "disk-writer"):
        self.max_chunks = max_chunks
        self.wake_interval_s = wake_interval_s
        self.sync_interval_s = sync_interval_s
        self._wake = threading.Event()
        self._closing = False
        self._sinks: list[DiskSink] = []  # every sink ever opened (stats)
        self._open: list[DiskSink] = []  # the writer thread's open files
        # producer side
        self._puts = 0
        self._max_depth = 0
        # writer side
        self._takes = 0  # queued chunks = _puts - _takes (each counter has one writer: no lock)
        self._max_write_s = 0.0
        self._max_sync_s = 0.0
        self._syncs = 0
        self._errors = 0
        self._last_error = ""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        _LIVE.add(self)

    # -- the event loop's side ---------------------------------------------------------------
    def open(self, path: Path, lazy: bool = False) -> DiskSink:
        """A new file at ``path``, created now with ``O_EXCL`` (FileExistsError if it exists), or
        with ``lazy`` by the thread on its first chunk (error.log: only if something goes wrong)."""
        if self._closing:
            raise ValueError("DiskWriter is closed")
        path = Path(path)
        fd = None if lazy else _create(path)
        sink = DiskSink(self, path, fd)
        self._sinks.append(sink)
        self._open.append(sink)
        return sink

    def _put(self, sink: DiskSink, data: bytes) -> bool:
        depth = self._puts - self._takes
        if depth >= self.max_chunks or sink.closed or self._closing:
            sink.dropped_full += 1
            return False
        sink._queue.append(data)
        sink.chunks_queued += 1
        self._puts += 1
        if depth >= self._max_depth:
            self._max_depth = depth + 1
        return True

    def wake(self) -> None:
        """Write what is queued now rather than at the next wake interval (never blocks)."""
        self._wake.set()

    def close(self, timeout_s: float | None = None) -> bool:
        """Write everything queued, sync and close every file, end the thread; True once it ended.
        Blocks until then (``timeout_s``: at most that long; 0 only asks): call it after the flight."""
        self._closing = True
        self._wake.set()
        if threading.current_thread() is not self._thread and timeout_s != 0:
            self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def stats(self) -> DiskStats:
        sinks = list(self._sinks)
        return DiskStats(bytes_written=sum(s.bytes_written for s in sinks),
                         chunks_written=sum(s.chunks_written for s in sinks),
                         chunks_dropped=sum(s.dropped for s in sinks), max_queue_chunks=self._max_depth,
                         max_write_s=self._max_write_s, max_sync_s=self._max_sync_s, syncs=self._syncs,
                         errors=self._errors, last_error=self._last_error)

    # -- the thread ------------------------------------------------------------------------
    def _run(self) -> None:
        closing = False
        while not closing:
            self._wake.wait(self.wake_interval_s)
            self._wake.clear()
            closing = self._closing  # read before draining: all that close() must write is queued by now
            self._guard(self._drain)
            self._guard(self._sync_due)
        self._guard(self._drain)  # a producer that raced close(): nothing queued is left behind
        for sink in list(self._open):
            self._guard(self._finish, sink)

    def _guard(self, step, *args) -> None:
        """The thread never dies (every later chunk would be lost): an unforeseen error is kept."""
        try:
            step(*args)
        except Exception as exc:  # noqa: BLE001 - counted and kept in last_error
            self._errors += 1
            self._last_error = f"disk writer: {exc.__class__.__name__}: {exc}"

    def _drain(self) -> None:
        for sink in list(self._open):
            closed = sink.closed  # read first: every chunk queued before close() is in the queue now
            queue = sink._queue
            while queue:
                chunks = [queue.popleft() for _ in range(min(len(queue), BATCH_CHUNKS))]
                self._takes += len(chunks)
                self._write(sink, chunks)
            if closed:
                self._finish(sink)

    def _write(self, sink: DiskSink, chunks: list[bytes]) -> None:
        if not chunks:
            return
        if sink._fd is None and not sink._done:
            try:
                sink._fd = _create(sink.path)
            except OSError as exc:
                self._fail(sink, f"cannot create {sink.path}: {exc}")
        if sink._fd is None:
            sink.dropped_failed += len(chunks)
            return
        data = b"".join(chunks)
        view = memoryview(data)
        t0 = time.monotonic()
        try:
            while view:  # a short write (a signal, a nearly full disk) continues where it stopped
                view = view[os.write(sink._fd, view):]
        except OSError as exc:
            self._fail(sink, f"cannot write {sink.path}: {exc}")
            sink.dropped_failed += len(chunks)
            return
        self._max_write_s = max(self._max_write_s, time.monotonic() - t0)
        sink.bytes_written += len(data)
        sink.chunks_written += len(chunks)
        sink._dirty = True

    def _sync_due(self) -> None:
        now = time.monotonic()
        for sink in list(self._open):
            if sink._dirty and sink._fd is not None and now - sink._last_sync_s >= self.sync_interval_s:
                self._sync(sink)

    def _sync(self, sink: DiskSink) -> None:
        t0 = time.monotonic()
        try:
            datasync(sink._fd)
        except OSError as exc:
            self._errors += 1
            self._last_error = f"cannot sync {sink.path}: {exc}"
        t1 = time.monotonic()
        self._max_sync_s = max(self._max_sync_s, t1 - t0)
        self._syncs += 1
        sink._dirty = False
        sink._last_sync_s = t1

    def _finish(self, sink: DiskSink) -> None:
        if sink._fd is not None and sink._dirty:
            self._sync(sink)
        self._close_fd(sink)
        sink._done = True  # a lazy sink closed unused is never created
        if sink in self._open:
            self._open.remove(sink)

    def _fail(self, sink: DiskSink, text: str) -> None:
        """A file that failed takes no more writes: a torn chunk can then only be its last."""
        self._errors += 1
        self._last_error = sink.error = text
        sink._done = True
        self._close_fd(sink)

    def _close_fd(self, sink: DiskSink) -> None:
        fd, sink._fd = sink._fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError as exc:  # EIO: the data may not all be there; say so
                self._errors += 1
                self._last_error = f"cannot close {sink.path}: {exc}"


def _create(path: Path) -> int:
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)


def datasync(fd: int) -> None:
    """fdatasync where there is one (Linux), else fsync (macOS); looked up per call."""
    (getattr(os, "fdatasync", None) or os.fsync)(fd)


_LIVE: "weakref.WeakSet[DiskWriter]" = weakref.WeakSet()


@atexit.register
def _close_live_writers() -> None:
    """A writer nobody closed still writes its queue at a clean exit (daemon threads run during atexit)."""
    for writer in list(_LIVE):
        writer.close(timeout_s=5.0)
