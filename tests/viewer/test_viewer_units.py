"""The operator's view without a flight: the topics hold every record column, their messages are
JSON whatever a cell holds, ``--foxglove`` parses, the hub counts what it drops, and a
``flight.mcap`` cut anywhere gives whole rows only (the rows of the whole file, as far as it goes)."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time

import pytest

from flightctl.runtime.record import COLUMNS, FlightRecord
from flightctl.viewer import topics
from flightctl.viewer.hub import CHUNK_ROWS, ViewHub
from flightctl.viewer.listen import ListenError, parse_listen
from flightctl.viewer.mcap_record import McapRecordError, read_mcap, record_text

from ..conftest import REPO


def _row(i: int) -> dict:
    row = {c: (i + 1) * 0.1 + k * 1e-3 for k, c in enumerate(COLUMNS)}
    row.update(t_s=f"{i * 0.02:.4f}", vehicle_time_s=f"{5 + i * 0.02:.3f}", mode="OFFBOARD", state="mission",
               velocity_source="local", sent=1, overruns=0, latency_s="", sigma_fwd=math.nan, u_eq_fwd_rad=math.inf)
    return row


def test_every_record_column_is_on_a_topic_with_a_schema():
    fields = {f for fs in topics.TOPICS.values() for f in fs}
    assert set(COLUMNS) <= fields
    for topic, fs in topics.TOPICS.items():
        schema = topics.schema(topic)
        assert schema["type"] == "object" and set(schema["required"]) == {"tick", *fs}
        assert topic.startswith("/flightctl/") and schema["title"].startswith("flightctl.")


def test_messages_are_json_with_the_cells_values():
    cells = ["" for _ in COLUMNS]
    put = dict(zip(COLUMNS, range(len(COLUMNS))))
    cells[put["t_s"]] = "12.3400"
    cells[put["v_fwd_mps"]] = "-1.2345678901234567e-05"
    cells[put["target_fwd_mps"]] = "nan"
    cells[put["ref_fwd_v_mps"]] = "inf"
    cells[put["mode"]] = 'OFF"BOARD, \\ odd'
    cells[put["overruns"]] = "3"
    cells[put["sigma_fwd"]] = "True"  # not a JSON number: null
    msgs = dict(topics.messages(7, cells))
    assert set(msgs) == set(topics.TOPICS)
    docs = {t: json.loads(m) for t, m in msgs.items()}
    fwd = docs[topics.VELOCITY_TOPIC]
    assert fwd == {"tick": 7, "t_s": 12.34, "v_fwd_mps": -1.2345678901234567e-05, "target_fwd_mps": None,
                   "ref_fwd_v_mps": None}
    assert docs["/flightctl/state"]["mode"] == 'OFF"BOARD, \\ odd' and docs["/flightctl/state"]["state"] is None
    assert docs["/flightctl/loop"]["overruns"] == 3 and docs["/flightctl/sliding"]["sigma_fwd"] is None
    assert topics.log_time_ns(cells) == round(12.34 * 1e9)  # no vehicle time: the tick's


@pytest.mark.parametrize("text,expected", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:8765", ("0.0.0.0", 8765)),
                                           ("[::1]:0", ("::1", 0)), ("localhost:9000", ("localhost", 9000))])
def test_listen_addresses(text, expected):
    assert parse_listen(text) == expected


@pytest.mark.parametrize("text", ["", "http", ":", "host:", "1.2.3.4:70000", "-1", "a b:80", "ws://h:80"])
def test_bad_listen_addresses_are_one_line(text):
    with pytest.raises(ListenError) as err:
        parse_listen(text)
    assert "\n" not in str(err.value) and "--foxglove" in str(err.value)


def test_an_inline_hub_publishes_each_row_as_it_is_put_on_the_callers_thread(tmp_path):
    """Lockstep's hub: no thread of its own; a row is in flight.mcap's chunk when put returns, and a
    row it cannot make messages of is counted, never raised into the tick."""
    import threading

    before = {t.name for t in threading.enumerate()}
    hub = ViewHub(inline=True, name="inline-viewer")
    assert "inline-viewer" not in {t.name for t in threading.enumerate()} - before
    hub.open_record(tmp_path / "flight.mcap")
    record = FlightRecord(tmp_path / "flight.csv", view=hub)
    for i in range(CHUNK_ROWS + 3):
        record.write(_row(i), time.monotonic())
        assert hub.rows_published == i + 1 and hub.max_queue_rows == 0  # nothing ever waits
    assert hub.stats["mcap"]["chunks"] == 1
    assert hub.put(99, "") and hub.errors == 1 and "viewer:" in hub.last_error  # no cells: counted
    record.close()
    assert hub.close_record()
    hub.close()
    assert not hub.put(100, "x") and hub.rows_dropped == 1
    got = read_mcap(tmp_path / "flight.mcap")
    assert got.finished and len(got.rows) == CHUNK_ROWS + 3 and hub.stats["mcap"]["chunks"] == 2


def test_the_hub_drops_and_counts_past_its_bound_and_after_close():
    hub = ViewHub(max_rows=0)
    assert not hub.put(0, "x") and hub.rows_dropped == 1
    hub.close()
    full = ViewHub()
    full.close()
    assert not full.put(0, "x") and full.rows_dropped == 1 and full.rows_queued == 0


@pytest.mark.parametrize("inline", [False, True])
def test_flight_mcap_is_synced_to_disk_about_once_a_second_and_at_its_end(tmp_path, monkeypatch, inline):
    """As the CSV: what a power loss may take is bounded by the sync interval, not by the OS."""
    import os

    synced: list[int] = []
    real = os.fdatasync
    monkeypatch.setattr(os, "fdatasync", lambda fd: (synced.append(os.fstat(fd).st_ino), real(fd))[1])
    hub = ViewHub(sync_interval_s=0.0, inline=inline)  # (every chunk)
    hub.open_record(tmp_path / "flight.mcap")
    record = FlightRecord(tmp_path / "flight.csv", view=hub)
    for i in range(3 * CHUNK_ROWS):
        record.write(_row(i), time.monotonic())
    record.close()
    assert hub.close_record()
    hub.close()
    mcap_inode = (tmp_path / "flight.mcap").stat().st_ino
    assert synced.count(mcap_inode) == hub.stats["mcap"]["syncs"] == 4  # three chunks and the end
    lazy = ViewHub()  # the default interval (1 s): a short flight is synced at its end at least
    lazy.open_record(tmp_path / "lazy.mcap")
    lazy.close_record()
    lazy.close()
    assert lazy.stats["mcap"]["syncs"] >= 1 and (tmp_path / "lazy.mcap").stat().st_ino in synced


@pytest.mark.parametrize("inline", [False, True])
def test_a_cut_flight_mcap_gives_whole_rows_of_the_whole_file(tmp_path, inline):
    hub = ViewHub(inline=inline)
    hub.open_record(tmp_path / "flight.mcap")
    record = FlightRecord(tmp_path / "flight.csv", view=hub)
    n = 7 * CHUNK_ROWS + 13
    for i in range(n):
        record.write(_row(i), time.monotonic())
    record.close()
    assert hub.close_record()
    hub.close()
    assert hub.stats["rows_dropped"] == 0 and hub.stats["mcap"]["chunks"] == 8
    whole = read_mcap(tmp_path / "flight.mcap")
    assert whole.finished and not whole.truncated and len(whole.rows) == n
    # the rows flight.mcap holds are flight.csv's, cell for cell (numbers as numbers)
    csv_lines = (tmp_path / "flight.csv").read_text().splitlines()
    assert record_text(tmp_path / "flight.mcap").splitlines()[0] == csv_lines[0]
    data = (tmp_path / "flight.mcap").read_bytes()
    early = []
    for cut in sorted({len(data) * k // 11 for k in range(1, 11)} | {len(data) - 1, 40}):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        try:
            got = read_mcap(tmp_path / "cut.mcap")
        except McapRecordError as exc:  # cut inside the first chunk: nothing whole yet, said in one line
            assert "no complete chunk" in str(exc)
            early.append(cut)
            continue
        # whole chunks (a cut in the summary section, after the last chunk, keeps every row)
        assert got.truncated and (cut >= len(data) - 8 or not got.finished) and (len(got.rows) % CHUNK_ROWS == 0 or len(got.rows) == n), cut
        assert got.rows == whole.rows[:len(got.rows)], cut
    assert 40 in early and max(early) < len(data) // 4  # only inside the first of 8 chunks
    assert len(read_mcap(tmp_path / "cut.mcap").rows) >= 7 * CHUNK_ROWS  # cut at the very end: all but the last
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)))
    with pytest.raises(McapRecordError):
        read_mcap(tmp_path / "junk.mcap")


def test_fly_refuses_a_bad_or_busy_foxglove_address_in_one_line(tmp_path):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    link = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    link.bind(("127.0.0.1", 0))
    link_port = link.getsockname()[1]
    link.close()  # a free port for the vehicle link (nothing flies: the server fails first)
    try:
        for arg, words in (("127.0.0.1:http", "the port must be a number"),
                           (f"127.0.0.1:{busy.getsockname()[1]}", "cannot listen")):
            out = tmp_path / arg.replace(":", "_")
            r = subprocess.run([sys.executable, "-m", "flightctl", "fly", "--connect", f"udpin:127.0.0.1:{link_port}",
                                "--foxglove", arg, "--out", str(out), "--json"], capture_output=True, text=True,
                               cwd=REPO, timeout=60)
            lines = r.stderr.strip().splitlines()
            assert r.returncode == 2 and len(lines) == 1 and words in lines[0], r.stderr
            assert r.stdout == "" and (not out.exists() or not any(out.iterdir()))
    finally:
        busy.close()


def test_the_shipped_foxglove_layout_is_the_panels_and_names_real_fields():
    import importlib.util

    spec = importlib.util.spec_from_file_location("foxglove_panels", REPO / "scripts" / "foxglove_panels.py")
    panels = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(panels)
    shipped = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    assert shipped == panels.layout()  # regenerate: python scripts/foxglove_panels.py --layout docs/foxglove-layout.json
    paths = [p["value"] for cfg in shipped["configById"].values() for p in cfg["paths"]]
    assert len(paths) >= 25
    for path in paths:
        topic, field = path.rsplit(".", 1)
        assert field in topics.TOPICS[topic], path

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(shipped["layout"])) == sorted(shipped["configById"])  # every panel placed once
