"""The operator's view on a real flight: ``flightctl fly --foxglove`` on the SITL (real UDP,
lockstep), a Foxglove WebSocket client speaking ``foxglove.websocket.v1`` (tests/viewer/
foxglove_client.py) and a misbehaving one beside it, ``flight.mcap`` read with the ``mcap``
package's reader, ``identify`` and ``report`` from ``flight.mcap`` alone, and a ``kill -9``.

One flight serves the WebSocket, MCAP, identify and report checks (module fixture); the kill -9
is a second, shorter one. "At the loop rate" on a lockstep SITL is one message per control tick
(50 Hz of vehicle time): messages are counted against the record's rows, never wall time.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flightctl.viewer.topics import TOPICS, VELOCITY_TOPIC

from ..conftest import REPO, SITL_GAINS, Flight, csv_rows
from . import foxglove_client

pytestmark = pytest.mark.sitl
MISSION = Path(__file__).with_name("steps_short.toml")
CHUNK_ROWS = 50  # flightctl.viewer.hub.CHUNK_ROWS: the file's chunks, each whole after a kill -9


def _free_port() -> int:
    from sitl.runner import free_tcp_port

    return free_tcp_port()


def _num(cell: str) -> float | None:
    return float(cell) if cell not in ("", "nan") else None


class _Viewers(threading.Thread):
    """The good client (velocity topic) and the misbehaving one, on their own event loop."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url = url
        self.got = None
        self.misbehaved: list[str] = []
        self.error: BaseException | None = None

    def run(self) -> None:
        async def both():
            good = asyncio.create_task(foxglove_client.watch(self.url, [VELOCITY_TOPIC], timeout_s=240))
            await asyncio.sleep(0.5)  # the misbehaving viewer comes while the good one is subscribed
            self.misbehaved = await foxglove_client.misbehave(self.url)
            self.got = await good

        try:
            asyncio.run(both())
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """One SITL flight of ``steps_short`` with ``--foxglove``, watched by both viewers."""
    from sitl.runner import SitlProcess

    out = tmp_path_factory.mktemp("foxglove") / "run"
    port = _free_port()
    with SitlProcess(speed="max", lockstep=True, gcs=False, lockstep_timeout_s=3.0) as sitl:
        viewers = _Viewers(f"ws://127.0.0.1:{port}")
        f = Flight(sitl, out, "--takeoff", "3", "--mission", str(MISSION), "--foxglove", f"127.0.0.1:{port}")
        viewers.start()
        code = f.wait(timeout_s=240)
        viewers.join(60)
    assert code == 0, f.stderr[-3000:]
    assert viewers.error is None, repr(viewers.error)
    return {"out": out, "summary": f.summary, "stderr": f.stderr, "viewers": viewers,
            "rows": csv_rows(out / "flight.csv")}


def test_foxglove_client_gets_every_tick_of_the_velocity_topic(flight):
    got, rows, summary = flight["viewers"].got, flight["rows"], flight["summary"]
    assert got is not None and got.server_info["name"] == "flightctl"
    assert got.subprotocol in foxglove_client.SUBPROTOCOLS  # foxglove-sdk 0.30 picks foxglove.sdk.v1
    # the advertisement: every topic, each with its JSON schema
    assert set(TOPICS) <= set(got.channels), sorted(got.channels)
    for topic in TOPICS:
        ch = got.channels[topic]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema", ch
        schema = json.loads(ch["schema"])
        assert set(TOPICS[topic]) | {"tick"} == set(schema["properties"]), topic
    # one message per control tick, from the subscription to the record's last row, none lost or repeated
    msgs = got.messages[VELOCITY_TOPIC]
    ticks = [doc["tick"] for _, doc in msgs]
    first = ticks[0]
    assert ticks == list(range(first, len(rows))), (first, len(ticks), len(rows))
    states = [rows[t]["state"] for t in ticks]
    assert "takeoff" in states and "mission" in states  # subscribed before the mission, to the end
    # the messages are the record's values, at the vehicle's time
    for (log_ns, doc), tick in zip(msgs, ticks):
        row = rows[tick]
        assert doc["t_s"] == pytest.approx(float(row["t_s"]), abs=1e-9)
        for field in ("v_fwd_mps", "target_fwd_mps", "ref_fwd_v_mps"):
            assert doc[field] == _num(row[field]), (tick, field)
        assert log_ns == round(float(row["vehicle_time_s"]) * 1e9)
    mission = [(ns, doc) for ns, doc in msgs if rows[doc["tick"]]["state"] == "mission"]
    steps_ms = sorted((b[0] - a[0]) / 1e6 for a, b in zip(mission, mission[1:]))
    assert steps_ms[len(steps_ms) // 2] == pytest.approx(20.0, abs=0.5)  # 50 Hz of the vehicle's time
    assert max(abs(doc["target_fwd_mps"]) for _, doc in mission) == pytest.approx(3.0, abs=0.01)
    viewer = summary["viewer"]
    assert viewer["rows_dropped"] == 0 and viewer["errors"] == 0, viewer
    assert viewer["rows_published"] == len(rows) and viewer["foxglove_server"]["subscriptions"] >= 1


def test_a_misbehaving_viewer_leaves_the_flight_alone(flight):
    log = flight["viewers"].misbehaved
    assert log[:2] == ["garbage sent", "dropped"] and log[-1] == "5 quick connections", log
    summary = flight["summary"]
    assert summary["exit_status"] == "MISSION_COMPLETE" and summary["exit_reason"] == "mission complete", summary["exit_reason"]
    assert summary["overruns"] == 0 and summary["viewer"]["errors"] == 0
    assert "Foxglove: ws://127.0.0.1:" in flight["stderr"]


def test_flight_mcap_opens_with_the_mcap_reader(flight):
    from mcap.reader import make_reader

    rows = flight["rows"]
    with open(flight["out"] / "flight.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert set(topics) == set(TOPICS)
        assert all(s.encoding == "jsonschema" and json.loads(s.data)["type"] == "object" for s in topics.values())
        counts = {t: 0 for t in TOPICS}
        velocity = []
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] += 1
            if channel.topic == VELOCITY_TOPIC:
                velocity.append(json.loads(message.data))
    # every topic has every tick: as many velocity messages as the record has rows
    assert counts == {t: len(rows) for t in TOPICS}, counts
    assert [d["tick"] for d in velocity] == list(range(len(rows)))
    assert all(d["v_fwd_mps"] == _num(r["v_fwd_mps"]) for d, r in zip(velocity, rows))
    assert summary.statistics.message_count == len(TOPICS) * len(rows)
    assert len(summary.chunk_indexes) == -(-len(rows) // CHUNK_ROWS)
    assert flight["summary"]["mcap"] == str(flight["out"] / "flight.mcap")


def test_report_and_identify_read_flight_mcap_alone(flight, tmp_path):
    src = flight["out"]
    only = tmp_path / "mcap-only"
    only.mkdir()
    shutil.copy(src / "flight.mcap", only / "flight.mcap")
    meta = json.loads((src / "run.json").read_text())
    del meta["metrics"]  # report computes them again, from flight.mcap
    (only / "run.json").write_text(json.dumps(meta))

    def start(*args: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "flightctl", *args, "--json"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=REPO)

    def result(proc: subprocess.Popen) -> dict:
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err[-2000:]
        return json.loads(out)

    # the three commands side by side (each is mostly its imports)
    runs = [start("identify", str(src / "flight.csv"), "--gains", str(SITL_GAINS)),
            start("identify", str(only / "flight.mcap"), "--gains", str(SITL_GAINS)),
            start("report", str(only), "--out", str(tmp_path / "report"))]
    from_csv, from_mcap, report = (result(p) for p in runs)
    assert from_mcap["log"] == str(only / "flight.mcap")
    assert {**from_mcap, "log": None} == {**from_csv, "log": None}  # the same fit, to the last digit
    assert from_csv["model"]["k_att"] > 0
    metrics = report["runs"][0]["metrics"]
    assert metrics == json.loads((src / "run.json").read_text())["metrics"]  # fly computed them from the CSV
    assert metrics["ticks"] > 0 and (tmp_path / "report" / "report.md").exists()


def test_flight_mcap_after_kill_9_keeps_every_whole_chunk(tmp_path):
    from sitl.runner import SitlProcess

    from flightctl.viewer.mcap_record import read_mcap

    out = tmp_path / "run"
    with SitlProcess(speed="max", lockstep=True, gcs=False, lockstep_timeout_s=3.0) as sitl:
        f = Flight(sitl, out, "--takeoff", "3", "--velocity", "2,0", "--duration", "60")
        try:
            f.wait_for_state("mission", timeout_s=120)
            t_end = time.monotonic() + 60
            while len(csv_rows(out / "flight.csv")) < 700 and time.monotonic() < t_end:  # ~5 s into the mission
                time.sleep(0.05)
            f.proc.send_signal(signal.SIGKILL)
            f.proc.communicate(timeout=30)
        finally:
            with contextlib.suppress(ProcessLookupError):
                f.proc.kill()
    assert f.proc.returncode == -signal.SIGKILL
    rows = csv_rows(out / "flight.csv")
    with open(out / "flight.mcap", "rb") as fh:
        data = fh.read()
    assert data[-8:] != b"\x89MCAP0\r\n"  # no footer: the writer never finished
    got = read_mcap(out / "flight.mcap")
    assert not got.finished
    # every complete chunk: whole chunks of 50 rows, the record's rows exactly, up to the last one
    n = len(got.rows)
    # (killed past 700 rows; a loaded machine's viewer thread may lag the loop, so half of them)
    assert n >= 350 and n % CHUNK_ROWS == 0, (n, got.truncated)
    whole = rows[:-1]  # the CSV's last row may be torn by the kill
    # two threads write the files, so either may be ahead at the kill (a loaded machine once had the
    # mcap 53 rows past the CSV's): compared where both have the rows, 350 of them at least
    assert min(n, len(whole)) >= 350, (n, len(whole))
    for a, b in zip(got.rows, whole):
        assert all(_num(a[c]) == _num(b[c]) if c not in ("mode", "state", "velocity_source") else a[c] == b[c]
                   for c in b), a["t_s"]
    # the mcap package's own stream reader takes the file as far as it is whole
    from mcap.stream_reader import StreamReader
    from mcap.records import Message

    count = 0
    with open(out / "flight.mcap", "rb") as fh, contextlib.suppress(Exception):
        for rec in StreamReader(fh, validate_crcs=True).records:
            count += isinstance(rec, Message)
    assert count >= n * len(TOPICS)
