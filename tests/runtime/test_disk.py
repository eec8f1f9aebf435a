"""The run folder's disk-writer thread (flightctl/disk.py) and the flight record on it.

Behaviour, not speed: a write from the event loop never waits on a sync that is stuck (a gate
holds fdatasync shut while 500 rows are written), a full queue drops and counts, close writes
everything, files are created exclusively, syncs are per interval and not per write, and a
``kill -9`` of a process writing rows leaves a file of whole rows (but for a torn final line).
"""

from __future__ import annotations

import csv
import io
import os
import signal
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightctl.disk import DiskWriter
from flightctl.runtime.record import COLUMNS, FlightRecord, format_row

from .conftest import REPO


class GatedSync:
    """os.fdatasync that blocks until the test opens the gate (the slow SD card of a vehicle)."""

    def __init__(self, monkeypatch):
        self.entered = threading.Event()
        self.gate = threading.Event()
        self.calls = 0
        real = os.fdatasync

        def fdatasync(fd):
            self.calls += 1
            self.entered.set()
            assert self.gate.wait(30), "the test never opened the gate"
            real(fd)

        monkeypatch.setattr(os, "fdatasync", fdatasync)


def _row(k: int) -> dict:
    return {"t_s": f"{k * 0.02:.4f}", "roll_rad": k * 1e-3, "mode": "OFFBOARD", "state": "mission", "sent": 1,
            "overruns": 0, "velocity_source": "local, rtk"}  # a comma: the CSV quotes it


def _records(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_rows_never_wait_on_a_stuck_sync(tmp_path, monkeypatch):
    sync = GatedSync(monkeypatch)
    writer = DiskWriter(sync_interval_s=0.0)  # sync after every pass: the first one blocks at once
    rec = FlightRecord(tmp_path / "flight.csv", writer=writer)
    rec.write(_row(0), now_s=0.0)  # the first row wakes the writer
    assert sync.entered.wait(10), "the writer thread never synced"
    for k in range(1, 501):  # all while the thread sits in the stuck fdatasync
        rec.write(_row(k), now_s=k * 0.02)
    assert not sync.gate.is_set() and rec.rows == 501 and rec.dropped_rows == 0
    assert writer.stats.max_queue_chunks >= 500  # they were queued behind the sync, not written by the caller
    sync.gate.set()
    rec.close()
    assert writer.close(timeout_s=30)
    rows = _records(tmp_path / "flight.csv")
    assert [r["t_s"] for r in rows] == [f"{k * 0.02:.4f}" for k in range(501)]
    assert all(list(r) == list(COLUMNS) and None not in r.values() for r in rows)  # whole rows
    assert rows[7]["velocity_source"] == "local, rtk" and rows[7]["roll_rad"] == repr(7e-3)
    stats = writer.stats
    assert stats.chunks_written == 502 and stats.chunks_dropped == 0 and stats.max_sync_s > 0.0


def test_a_full_queue_drops_and_counts_and_never_blocks(tmp_path, monkeypatch):
    sync = GatedSync(monkeypatch)
    writer = DiskWriter(max_chunks=10, sync_interval_s=0.0)
    sink = writer.open(tmp_path / "flight.tlog")
    assert sink.write(b"first\n")
    writer.wake()
    assert sync.entered.wait(10)
    accepted = [sink.write(b"chunk %d\n" % k) for k in range(50)]
    assert accepted == [True] * 10 + [False] * 40
    assert sink.dropped == 40 and writer.stats.chunks_dropped == 40 and writer.stats.max_queue_chunks == 10
    sync.gate.set()
    assert writer.close(timeout_s=30)
    assert (tmp_path / "flight.tlog").read_bytes() == b"first\n" + b"".join(b"chunk %d\n" % k for k in range(10))
    assert not sink.write(b"after close") and sink.dropped == 41


def test_close_writes_everything_and_syncs_per_interval_not_per_write(tmp_path, monkeypatch):
    calls = []
    real = os.fdatasync
    monkeypatch.setattr(os, "fdatasync", lambda fd: (calls.append(fd), real(fd)))
    writer = DiskWriter(wake_interval_s=3600.0, sync_interval_s=3600.0)
    csv_sink, tlog_sink = writer.open(tmp_path / "a.csv"), writer.open(tmp_path / "b.tlog")
    for k in range(5000):
        csv_sink.write(b"%d,row\r\n" % k)
        tlog_sink.write(b"<frame %d>" % k)
        if k % 500 == 0:
            writer.wake()  # many passes of the thread: still no sync before its interval
    assert writer.close()  # nothing queued is left behind
    assert (tmp_path / "a.csv").read_bytes() == b"".join(b"%d,row\r\n" % k for k in range(5000))
    assert (tmp_path / "b.tlog").read_bytes() == b"".join(b"<frame %d>" % k for k in range(5000))
    assert len(calls) == 2 and writer.stats.syncs == 2  # once per file, at close
    assert writer.stats.chunks_written == 10000 and writer.stats.bytes_written == sum(
        p.stat().st_size for p in (tmp_path / "a.csv", tmp_path / "b.tlog"))


def test_files_are_created_exclusively(tmp_path):
    (tmp_path / "flight.csv").write_text("an earlier flight\n")
    with pytest.raises(FileExistsError):
        FlightRecord(tmp_path / "flight.csv")
    writer = DiskWriter()
    with pytest.raises(FileExistsError):
        writer.open(tmp_path / "flight.csv")
    # a lazy file is created by the thread on its first chunk: refused there, and counted
    (tmp_path / "error.log").write_text("old\n")
    late = writer.open(tmp_path / "error.log", lazy=True)
    unused = writer.open(tmp_path / "never.log", lazy=True)
    assert late.write(b"traceback\n")
    assert writer.close()
    assert (tmp_path / "error.log").read_text() == "old\n" and (tmp_path / "flight.csv").read_text() == \
        "an earlier flight\n"
    assert late.dropped == 1 and "cannot create" in late.error and writer.stats.errors == 1
    assert not (tmp_path / "never.log").exists() and unused.dropped == 0


def test_one_writer_for_the_run_folder(tmp_path):
    """The record, the tlog and error.log share one thread; the record closes only its file."""
    writer = DiskWriter()
    rec = FlightRecord(tmp_path / "flight.csv", writer=writer)
    errors = writer.open(tmp_path / "error.log", lazy=True)
    rec.write(_row(0), now_s=0.0)
    rec.close()
    assert writer._thread.is_alive()  # the run's writer outlives its record
    errors.write_text("Traceback (most recent call last):\n  ...\nValueError: boom \u2192 hold\n")
    assert writer.close(timeout_s=30) and not writer._thread.is_alive()
    assert len(_records(tmp_path / "flight.csv")) == 1
    assert (tmp_path / "error.log").read_text(encoding="utf-8").endswith("ValueError: boom \u2192 hold\n")


def test_record_rows_are_what_csv_dictwriter_wrote(tmp_path):
    """The tick's formatting is today's, byte for byte (extra keys ignored, missing ones empty)."""
    rows = [_row(k) | {"not_a_column": 5, "airborne": True, "x_m": -0.0, "y_m": 1e300}
            | ({"z_m": None} if k % 2 else {}) for k in range(20)]      # (None: the csv writer's case)
    rec = FlightRecord(tmp_path / "flight.csv")
    for k, row in enumerate(rows):
        rec.write(row, now_s=k * 0.02)
    rec.close()
    expected = io.StringIO()
    w = csv.DictWriter(expected, fieldnames=COLUMNS, extrasaction="ignore", restval="", lineterminator="\r\n")
    w.writeheader()
    w.writerows(rows)
    assert (tmp_path / "flight.csv").read_bytes() == expected.getvalue().encode()


_CELL = st.one_of(st.floats(), st.integers(), st.booleans(), st.none(), st.text(max_size=8),
                  st.sampled_from(["", "OFFBOARD", "rtk", "a,b", 'say "x"', "two\nlines", "cr\r", "nan"]))


@settings(max_examples=400, deadline=None)
@given(st.lists(_CELL, min_size=1, max_size=70))
def test_a_row_is_formatted_exactly_as_the_csv_writer_does(cells):
    lines: list[str] = []
    writer = csv.writer(SimpleNamespace(write=lines.append), lineterminator="\r\n")
    expected = io.StringIO()
    csv.writer(expected, lineterminator="\r\n").writerow(cells)
    text, parts = format_row(list(cells), writer, lines)
    assert text == expected.getvalue() and lines == []
    assert parts is None or parts == next(csv.reader((text,)))     # the cells a reader gets back


CHILD = """
import sys, time
from flightctl.runtime.record import COLUMNS, FlightRecord
rec = FlightRecord(sys.argv[1])
k = 0
while True:
    rec.write({c: f"{k}.{i}" for i, c in enumerate(COLUMNS)}, now_s=time.monotonic())
    k += 1
    if k % 20 == 0:
        time.sleep(0.002)  # a few thousand rows a second
"""


def test_a_kill_9_leaves_whole_rows(tmp_path):
    path = tmp_path / "flight.csv"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], cwd=REPO)
    try:
        deadline = time.monotonic() + 60
        while not (path.exists() and path.stat().st_size > 300_000):
            assert child.poll() is None, "the writer process died"
            assert time.monotonic() < deadline, "the rows never reached the file"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait(30)
    lines = path.read_bytes().split(b"\r\n")
    header, rows, tail = lines[0], lines[1:-1], lines[-1]
    assert header.decode().split(",") == list(COLUMNS)
    assert len(rows) > 300
    for k, line in enumerate(rows):  # every row, in order, none missing, none torn
        assert line.decode().split(",") == [f"{k}.{i}" for i in range(len(COLUMNS))], k
    expected_next = ",".join(f"{len(rows)}.{i}" for i in range(len(COLUMNS))).encode()
    assert (expected_next + b"\r").startswith(tail)  # empty, or torn by the kill at the very end
    assert len(list(csv.reader(io.StringIO(b"\r\n".join(lines[:-1]).decode())))) == len(rows) + 1
