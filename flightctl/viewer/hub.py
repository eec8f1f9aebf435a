"""The flight's topics to Foxglove (a live WebSocket server) and to ``flight.mcap``, off the 50 Hz path.

    tick -> FlightRecord formats its CSV row -> ViewHub.put(tick, row text, cells)   [the event loop: a queue put]
    viewer thread: row text -> one JSON message per topic -> foxglove-sdk channels (one Context)
        -> the MCAP writer's sink (flight.mcap, a chunk closed and flushed every ``chunk_rows``)
        -> the WebSocket server's sink (the subscribed clients; foxglove-sdk's own threads)

The tick only appends its row's text (already formatted for the CSV) to a bounded queue: past
``max_rows`` queued a row is dropped and counted, never waited for. The thread makes the messages
from that text (no float is formatted twice), hands them to the SDK (Rust: ~1-2 us a message)
and gives the interpreter back between rows, so a backlog is never one long hold of the GIL.
Whatever a viewer does (connects, subscribes, disconnects, sends garbage) happens in the SDK's
server threads; an exception in this thread is counted and kept in ``last_error``, never raised.

``flight.mcap``: chunked (zstd), one chunk per ``chunk_rows`` rows, each flushed to the kernel
when it closes, so after a ``kill -9`` the file holds every chunk closed before it (about the
last second of flight is lost, like the CSV's queue); the reader needs no summary or footer
(:mod:`flightctl.viewer.mcap_record`). A clean end writes the summary and footer. Like the CSV
(:mod:`flightctl.disk`), the file is ``fdatasync``-ed after a chunk about once every
``sync_interval_s`` and at its end, so a power loss takes about that much (on this thread: the
tick never waits for it).

One hub serves one flight (``fly``) or a whole ``serve`` process (the WebSocket server lives
across flights; each flight opens and closes its own ``flight.mcap`` on it). Threads: the event
loop calls :meth:`put`, :meth:`open_record`, :meth:`close_record` and :meth:`close`; each counter
is written by one thread only.

``inline=True`` (a flight in lockstep with a simulated vehicle, which waits for every answer): no
thread; each call does its work at once on the caller's thread (the row is published in the tick,
after its setpoint left; the chunks flushed and synced there). There no deadline is at stake, only
how fast the flight simulates, and the thread's wake-up and the interpreter's hand-offs for every
row cost more than the row itself: measured on the 2-core development VM, a steps mission simulated
~27 % slower with the thread than with no flight.mcap at all.
"""

from __future__ import annotations

import csv
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from flightctl.disk import DEFAULT_SYNC_INTERVAL_S, datasync
from flightctl.viewer import topics

DEFAULT_MAX_ROWS = 2048  # ~40 s of the loop behind a stalled viewer thread
CHUNK_ROWS = 50  # one MCAP chunk per second of a 50 Hz flight: what a kill -9 may take
ZSTD_LEVEL = 1  # the chunks' compression (see _open)
CLOSE_TIMEOUT_S = 10.0
SERVER_BACKLOG_MESSAGES = 4096


@dataclass(frozen=True)
class _Open:
    path: Path


@dataclass(frozen=True)
class _Close:
    done: threading.Event


_STOP = object()


class FoxgloveServerError(OSError):
    """The Foxglove server could not start (the port in use, an address not ours): one line."""


class _Listener:
    """The WebSocket server's callbacks (the SDK's threads): subscriptions counted, nothing else."""

    def __init__(self, stats: dict):
        self.stats = stats

    def on_subscribe(self, client, channel) -> None:
        self.stats["subscriptions"] += 1

    def on_unsubscribe(self, client, channel) -> None:
        self.stats["unsubscriptions"] += 1


class ViewHub:
    """``put(tick, row_text, cells)`` from the tick; a thread publishes the topics to the MCAP file and the
    WebSocket server. ``max_rows``: queue bound; ``chunk_rows``: rows per MCAP chunk; ``inline``: no
    thread, the caller's does the work (lockstep: see the module's docstring)."""

    def __init__(self, max_rows: int = DEFAULT_MAX_ROWS, chunk_rows: int = CHUNK_ROWS, name: str = "viewer",
                 sync_interval_s: float = DEFAULT_SYNC_INTERVAL_S, inline: bool = False):
        import foxglove

        self.max_rows = max_rows
        self.chunk_rows = chunk_rows
        self.inline = inline
        self.sync_interval_s = sync_interval_s
        self.context = foxglove.Context()
        self.channels = {t: foxglove.Channel(t, schema=topics.schema(t), context=self.context) for t in topics.TOPICS}
        self.server = None
        self.server_stats = {"subscriptions": 0, "unsubscriptions": 0}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closing = False
        # producer side
        self._puts = 0
        self.rows_queued = 0
        self.rows_dropped = 0
        self.max_queue_rows = 0
        # thread side
        self._takes = 0
        self.rows_published = 0
        self.messages = 0
        self.errors = 0
        self.last_error = ""
        self._writer = None
        self._sync_fd: int | None = None  # flight.mcap opened again to fdatasync it (the SDK holds its own)
        self._synced_wall_s = 0.0
        self.record: dict | None = None  # the open (or last) flight.mcap's figures
        self._thread = None if inline else threading.Thread(target=self._run, name=name, daemon=True)
        if not inline:
            self._thread.start()

    # -- the event loop's side ---------------------------------------------------------------
    def put(self, tick: int, row_text: str, cells: list[str] | None = None) -> bool:
        """Queue one record row (its CSV text, and its cells' text if the caller has them: what a CSV
        reader gives back from the text; an inline hub publishes it here) and return; False if it was
        dropped."""
        depth = self._puts - self._takes
        if depth >= self.max_rows or self._closing:
            self.rows_dropped += 1
            return False
        if self.inline:
            self._puts += 1
            self.rows_queued += 1
            self._takes += 1
            self._guard(self._publish, tick, row_text, cells)
            return True
        self._queue.put((tick, row_text, cells))
        self._puts += 1
        self.rows_queued += 1
        if depth >= self.max_queue_rows:
            self.max_queue_rows = depth + 1
        return True

    def start_server(self, host: str, port: int) -> int:
        """The Foxglove WebSocket server on ``host:port`` (0: any free port); the port it listens on.
        Raises OSError (in use, not allowed) for the caller to say in one line."""
        import foxglove

        try:
            # a viewer's backlog (the SDK drops its oldest past it): ~9 s of every topic at 50 Hz
            self.server = foxglove.start_server(name="flightctl", host=host, port=port, context=self.context,
                                                server_listener=_Listener(self.server_stats),
                                                message_backlog_size=SERVER_BACKLOG_MESSAGES)
        except (RuntimeError, OSError, ValueError) as exc:  # the SDK's bind errors
            raise FoxgloveServerError(f"--foxglove {host}:{port}: cannot listen ({exc})") from None
        self.server_stats.update(host=host, port=self.server.port)
        return self.server.port

    def open_record(self, path: Path) -> None:
        """Start ``flight.mcap`` at ``path`` (created by the thread, or here by an inline hub; never over
        an existing file); rows put from now on go into it."""
        if self.inline:
            self._guard(self._finish)
            self._guard(self._open, Path(path))
            return
        self._queue.put(_Open(Path(path)))

    def close_record(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Write what was put before, finish the file (summary, footer); blocks until then (call it
        off the event loop: ``asyncio.to_thread``). True once the file is finished."""
        if self.inline:
            self._guard(self._finish)
            return True
        done = threading.Event()
        self._queue.put(_Close(done))
        return done.wait(timeout_s)

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Finish an open record, stop the server and the thread (blocks: after the flight)."""
        self._closing = True
        if self.inline:
            self._guard(self._finish)
        else:
            self._queue.put(_STOP)
            self._thread.join(timeout_s)
        if self.server is not None:
            self.server.stop()

    @property
    def stats(self) -> dict:
        out = {"rows_queued": self.rows_queued, "rows_dropped": self.rows_dropped, "rows_published": self.rows_published,
               "messages": self.messages, "max_queue_rows": self.max_queue_rows, "errors": self.errors,
               "last_error": self.last_error, "mcap": dict(self.record) if self.record else None,
               "foxglove_server": None}
        if self.server is not None:
            out["foxglove_server"] = {**self.server_stats, "url": f"ws://{self.server_stats['host']}:"
                                                                  f"{self.server_stats['port']}"}
        return out

    # -- the thread ------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                self._guard(self._finish)
                return
            if isinstance(item, tuple):
                self._takes += 1
                self._guard(self._publish, *item)
                if self._puts - self._takes > 0:
                    time.sleep(0)  # a backlog: let the event loop have the interpreter between rows
            elif isinstance(item, _Open):
                self._guard(self._finish)
                self._guard(self._open, item.path)
            elif isinstance(item, _Close):
                self._guard(self._finish)
                item.done.set()

    def _guard(self, step, *args) -> None:
        """The thread never dies (every later row would be lost): an unforeseen error is kept."""
        try:
            step(*args)
        except Exception as exc:  # noqa: BLE001 - counted and kept in last_error
            self.errors += 1
            self.last_error = f"viewer: {exc.__class__.__name__}: {exc}"
            if self.record is not None:
                self.record["errors"] += 1

    def _publish(self, tick: int, row_text: str, cells: list[str] | None = None) -> None:
        if cells is None:
            cells = next(csv.reader((row_text,)))
        log_time = topics.log_time_ns(cells)
        channels = self.channels
        n = 0
        for topic, payload in topics.messages(tick, cells):
            channels[topic].log(payload, log_time=log_time)
            n += 1
        self.messages += n
        self.rows_published += 1
        rec = self.record
        if self._writer is not None and rec is not None:
            rec["rows"] += 1
            rec["messages"] += n
            if rec["rows"] % self.chunk_rows == 0:
                self._writer.flush()  # the chunk ends and reaches the kernel: a kill -9 keeps it
                rec["chunks"] += 1
                if time.monotonic() - self._synced_wall_s >= self.sync_interval_s:
                    self._datasync()

    def _open(self, path: Path) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.record = {"path": str(path), "rows": 0, "messages": 0, "chunks": 0, "errors": 0, "finished": False}
        # no size limit: a chunk ends when this thread flushes it (every chunk_rows rows)
        # zstd level 1, not the SDK's default (3): the SDK holds the interpreter while it compresses a
        # chunk, and in a lockstep steps mission a chunk's flush took 422 us instead of 851 (median of
        # 60), for a file 8 % smaller (1.62 against 1.76 MB)
        options = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_level=ZSTD_LEVEL, chunk_size=None,
                                   profile="", compression_threads=0)
        self._writer = foxglove.open_mcap(path, allow_overwrite=False, context=self.context, writer_options=options)
        self.record["syncs"] = 0
        self._sync_fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        self._synced_wall_s = time.monotonic()

    def _datasync(self) -> None:
        """The data written to the kernel so far on the disk (an fd of the same file syncs it)."""
        if self._sync_fd is not None:
            datasync(self._sync_fd)
            self._synced_wall_s = time.monotonic()
            self.record["syncs"] += 1

    def _finish(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()
            fd, self._sync_fd = self._sync_fd, None
            if fd is not None:
                try:
                    datasync(fd)
                    self.record["syncs"] += 1
                finally:
                    os.close(fd)
            if self.record is not None:
                self.record["chunks"] += 1 if self.record["rows"] % self.chunk_rows else 0
                self.record["finished"] = True
