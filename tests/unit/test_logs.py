"""The MAVLink log protocol (flightctl/mavlink/logs.py) against a fake vehicle that answers like PX4:
reassembly in any order, lost and duplicated LOG_DATA, a short final piece, a vehicle that never
answers, and the file that is whole or absent."""

from __future__ import annotations

import asyncio
import random
import subprocess
import sys
from pathlib import Path

import pytest

from flightctl.mavlink import codec
from flightctl.mavlink.codec import LOG_DATA_BYTES, MAV, LogData, LogEntry
from flightctl.mavlink.logs import (ChunkSizer, Listing, LogClient, LogError, NoAnswer, Reassembly, entry_doc,
                                    fetch_flight_ulog, log_file_name, newest)
from flightctl.mavlink.offboard import Offboard
from flightctl.mavlink.telemetry import Telemetry, TelemetryReader

REPO = Path(__file__).resolve().parents[2]
VEHICLE = 4
FAST = dict(reply_timeout_s=0.05, gap_timeout_s=0.02, list_timeout_s=0.05)  # a fake vehicle answers at once


class FakeVehicle:
    """Answers log requests like PX4's mavlink_log_handler: a LOG_ENTRY per log (none when it has
    none, ``last_log_num`` = ``num_logs``), LOG_DATA from ``ofs`` in 90-byte pieces until ``count``
    or the end (nothing past the end), no LOG_DATA before a listing. ``mangle(pieces, n)`` may drop,
    duplicate or reorder the pieces of the n-th request's burst (LOG_DATA values)."""

    def __init__(self, logs: dict[int, tuple[int, bytes]], mangle=None, answer_list=True, answer_data=True,
                 say_none=False):
        self.logs = logs  # id -> (time_utc_s, content)
        self.mangle = mangle or (lambda pieces, n: pieces)
        self.answer_list, self.answer_data = answer_list, answer_data
        self.say_none = say_none  # no logs: one LOG_ENTRY with num_logs 0 (the SITL), not silence (PX4)
        self.deliver = None  # (value, arrival_s): what the link would hand the reader's on_log hook
        self.listed = False
        self.requests: list[tuple[int, int, int]] = []  # (id, ofs, count) of each LOG_REQUEST_DATA
        self.ended = 0

    def send(self, msg) -> None:
        loop = asyncio.get_running_loop()
        kind = msg.get_type()
        assert msg.target_system == VEHICLE and msg.target_component == MAV.MAV_COMP_ID_AUTOPILOT1
        if kind == "LOG_REQUEST_LIST" and self.answer_list:
            self.listed = True
            if not self.logs and self.say_none:
                loop.call_soon(self.deliver, LogEntry(0, 0, 0, 0, 0), 0.0)
            for log_id, (t, data) in sorted(self.logs.items()):
                loop.call_soon(self.deliver, LogEntry(log_id, len(self.logs), len(self.logs), t, len(data)), 0.0)
        elif kind == "LOG_REQUEST_DATA":
            self.requests.append((msg.id, msg.ofs, msg.count))
            if not (self.listed and self.answer_data) or msg.id not in self.logs:
                return
            data = self.logs[msg.id][1]
            end = min(len(data), msg.ofs + msg.count)
            pieces = [LogData(msg.id, o, data[o:min(o + LOG_DATA_BYTES, end)])
                      for o in range(msg.ofs, end, LOG_DATA_BYTES)]
            for p in self.mangle(pieces, len(self.requests) - 1):
                loop.call_soon(self.deliver, p, 0.0)
        elif kind == "LOG_REQUEST_END":
            self.ended += 1


def client_for(vehicle: FakeVehicle, **kw) -> LogClient:
    client = LogClient(vehicle.send, lambda: VEHICLE, **{**FAST, **kw})
    vehicle.deliver = client.on_log
    return client


def content(n: int, seed: int = 0) -> bytes:
    return random.Random(seed).randbytes(n)


async def fetch_one(vehicle: FakeVehicle, dest: Path, log_id: int = 0, **kw):
    client = client_for(vehicle, **kw)
    logs = await client.list_logs()
    entry = next(e for e in logs if e.log_id == log_id)
    return client, await client.fetch(entry, dest)


# -- reassembly, listing, naming (pure) -------------------------------------------------------------
def test_reassembly_takes_pieces_in_any_order_with_duplicates_and_names_the_holes():
    data = content(1000)
    r = Reassembly(100, 900)
    pieces = [(o, data[o:o + 90]) for o in range(0, 1000, 90)]
    random.Random(1).shuffle(pieces)
    for o, d in pieces:
        if o != 450:  # one datagram lost
            r.add(o, d)
    assert not r.complete and r.missing() == [(450, 540)]
    assert r.add(450, data[450:540]) == 90
    assert r.add(450, data[450:540]) == 0 and r.duplicate_bytes >= 90  # a duplicate changes nothing
    assert r.complete and r.data() == data[100:900] and r.missing() == []
    assert r.outside == 3  # the pieces at 0, 900 and 990 lie wholly outside; the one at 90 straddles: clipped


def test_reassembly_refuses_to_hand_out_bytes_it_does_not_have():
    r = Reassembly(0, 180)
    r.add(90, bytes(90))
    assert r.missing() == [(0, 90)]
    with pytest.raises(LogError, match="incomplete"):
        r.data()


def test_listing_counts_entries_not_last_log_num_and_knows_no_logs():
    px4 = Listing()
    px4.add(LogEntry(1, 2, 2, 20, 100))  # PX4: last_log_num = num_logs; ids from 0, in directory order
    assert not px4.complete
    px4.add(LogEntry(0, 2, 2, 30, 200))
    assert px4.complete and [e.log_id for e in px4.logs] == [0, 1]
    assert newest(px4.logs).log_id == 0  # the newest by time, not the highest id
    ardupilot = Listing()
    for i in (1, 2, 3):  # ids from 1
        ardupilot.add(LogEntry(i, 3, 3, 0, 10))
    assert ardupilot.complete
    none = Listing()
    none.add(LogEntry(0, 0, 0, 0, 0))
    assert none.complete and none.logs == []


def test_file_names_and_documents_carry_the_id_and_utc_time():
    e = LogEntry(3, 4, 4, 1797554870, 1234)
    assert log_file_name(e) == "3-20261218-004750.ulg"
    assert log_file_name(LogEntry(2, 4, 4, 0, 1)) == "2-notime.ulg"
    assert entry_doc(e) == {"id": 3, "time_utc_s": 1797554870, "time_utc": "2026-12-18T00:47:50Z", "size_bytes": 1234}


def test_the_request_size_doubles_when_clean_and_stays_below_a_loss():
    s = ChunkSizer(start=900, low=90, high=9000)
    s.clean()
    s.clean()
    assert s.bytes == 3600
    s.lossy()
    assert s.bytes == s.high == 1800
    for _ in range(5):
        s.clean()
    assert s.bytes == 1800  # never probes past what lost datagrams once


def test_codec_decodes_log_entry_and_log_data_and_drops_a_corrupt_count():
    tx, rx = codec.new_mavlink(VEHICLE, 1), codec.new_mavlink()
    entry = MAV.MAVLink_log_entry_message(2, 3, 3, 1797554870, 4096)
    data = MAV.MAVLink_log_data_message(2, 180, 7, list(range(7)) + [0] * 83)
    bad = MAV.MAVLink_log_data_message(2, 180, 200, [1] * 90)
    got = [codec.decode(m) for m in rx.parse_buffer(codec.frame(tx, entry) + codec.frame(tx, data) + codec.frame(tx, bad))]
    assert got == [LogEntry(2, 3, 3, 1797554870, 4096), LogData(2, 180, bytes(range(7))), None]


def test_the_reader_hands_log_replies_from_the_vehicles_autopilot_only():
    tm, seen = Telemetry(), []
    reader = TelemetryReader(tm, lambda: (VEHICLE, 191), on_log=lambda v, t: seen.append(v))
    vehicle, camera = codec.new_mavlink(VEHICLE, 1), codec.new_mavlink(VEHICLE, 100)
    rx = codec.new_mavlink()
    hb = MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_HEXAROTOR, MAV.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
    entry = MAV.MAVLink_log_entry_message(0, 1, 1, 5, 10)
    for frame in (codec.frame(vehicle, entry), codec.frame(vehicle, hb), codec.frame(camera, entry),
                  codec.frame(vehicle, entry)):
        for m in rx.parse_buffer(frame):
            reader.on_message(m, 0.0)
    assert seen == [LogEntry(0, 1, 1, 5, 10)]  # not before the vehicle is known, not from its camera


# -- downloads against the fake vehicle ----------------------------------------------------------------
def test_a_clean_download_is_the_log_byte_for_byte_with_a_short_final_piece(tmp_path):
    data = content(50_000 + 37)  # not a multiple of 90: the last LOG_DATA is short
    v = FakeVehicle({0: (1797554870, data)})
    client, result = asyncio.run(fetch_one(v, tmp_path / "log.ulg"))
    assert (tmp_path / "log.ulg").read_bytes() == data
    assert result.size_bytes == len(data) and result.rerequests == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.ulg"]  # no part file left
    assert v.ended == 1  # LOG_REQUEST_END at the end


def test_lost_log_data_is_asked_for_again_and_the_request_size_shrinks(tmp_path):
    data = content(120_000, seed=2)

    def lossy(pieces, n):  # every burst of more than one loses a datagram in the middle, and its tail past 300
        return [p for i, p in enumerate(pieces) if (i != len(pieces) // 2 or len(pieces) == 1) and i < 300]

    v = FakeVehicle({5: (10, data)}, mangle=lossy)
    client, result = asyncio.run(fetch_one(v, tmp_path / "log.ulg", log_id=5,
                                           sizer=ChunkSizer(start=1000 * LOG_DATA_BYTES, high=1000 * LOG_DATA_BYTES)))
    assert (tmp_path / "log.ulg").read_bytes() == data
    assert result.rerequests > 0
    assert client.sizer.bytes < 1000 * LOG_DATA_BYTES


def test_duplicated_and_reordered_log_data_changes_nothing(tmp_path):
    data = content(30_000, seed=3)
    rng = random.Random(4)

    def shuffle_and_repeat(pieces, n):
        out = pieces + rng.sample(pieces, len(pieces) // 4)
        rng.shuffle(out)
        return out

    v = FakeVehicle({0: (10, data)}, mangle=shuffle_and_repeat)
    client, result = asyncio.run(fetch_one(v, tmp_path / "log.ulg"))
    assert (tmp_path / "log.ulg").read_bytes() == data
    assert result.duplicate_bytes > 0


def test_a_vehicle_that_stops_sending_fails_in_one_line_and_leaves_no_file(tmp_path):
    data = content(20_000)
    v = FakeVehicle({0: (10, data)}, mangle=lambda pieces, n: pieces if n == 0 else [])  # silent after one burst

    with pytest.raises(NoAnswer) as err:
        asyncio.run(fetch_one(v, tmp_path / "log.ulg", sizer=ChunkSizer(start=9000, low=9000, high=9000), retries=3))
    assert "\n" not in str(err.value) and "no LOG_DATA at byte 9000" in str(err.value)
    assert list(tmp_path.iterdir()) == []  # neither the log nor its part file
    assert len(v.requests) == 1 + 4  # the first chunk, then the second asked for 1 + retries times


def test_a_vehicle_that_never_answers_the_list_fails_in_one_line():
    v = FakeVehicle({0: (10, b"x")}, answer_list=False)
    with pytest.raises(NoAnswer) as err:
        asyncio.run(client_for(v).list_logs())
    text = str(err.value)
    assert "\n" not in text and "no LOG_ENTRY from system 4 after 3 LOG_REQUEST_LIST" in text and "PX4" in text


def test_a_vehicle_that_says_it_has_no_logs_lists_none():
    v = FakeVehicle({}, say_none=True)
    assert asyncio.run(client_for(v).list_logs()) == []


def test_a_download_lists_first_because_px4_ignores_data_requests_before_a_list(tmp_path):
    data = content(1000)
    v = FakeVehicle({0: (10, data)})
    client = client_for(v)
    asyncio.run(client.fetch(LogEntry(0, 1, 1, 10, len(data)), tmp_path / "log.ulg"))
    assert v.listed and (tmp_path / "log.ulg").read_bytes() == data


def test_a_download_never_replaces_a_file(tmp_path):
    data = content(1000)
    (tmp_path / "log.ulg").write_bytes(b"earlier")
    v = FakeVehicle({0: (10, data)})
    with pytest.raises(FileExistsError):
        asyncio.run(fetch_one(v, tmp_path / "log.ulg"))
    assert (tmp_path / "log.ulg").read_bytes() == b"earlier" and len(list(tmp_path.iterdir())) == 1


def test_a_download_past_its_time_fails_and_leaves_no_file(tmp_path):
    data = content(40_000)
    v = FakeVehicle({0: (10, data)}, mangle=lambda pieces, n: pieces[:1])  # a trickle: one datagram a request

    async def main():
        client = client_for(v)
        entry = (await client.list_logs())[0]
        await client.fetch(entry, tmp_path / "log.ulg", timeout_s=0.2)

    with pytest.raises(LogError, match="timed out at byte"):
        asyncio.run(main())
    assert list(tmp_path.iterdir()) == []


# -- after a flight (fly --fetch-ulog) ---------------------------------------------------------------
def _Offboard(tm) -> Offboard:
    return Offboard(lambda m: None, tm, lambda: VEHICLE)


def _flight_telemetry(armed: bool, landed_state: int) -> Telemetry:
    tm = Telemetry(system_id=VEHICLE, component_id=1)
    tm.heartbeat = codec.Heartbeat(VEHICLE, MAV.MAV_AUTOPILOT_PX4, MAV.MAV_TYPE_HEXAROTOR, armed, "AUTO.LOITER")
    tm.landed_state = landed_state
    return tm


def test_after_the_flight_the_newest_log_lands_in_the_run_folder(tmp_path):
    old, new = content(5000, seed=5), content(7000, seed=6)
    v = FakeVehicle({0: (2000, new), 1: (1000, old)})  # PX4: ids in directory order, the newest is 0
    tm = _flight_telemetry(False, MAV.MAV_LANDED_STATE_ON_GROUND)
    reader = TelemetryReader(tm, lambda: (VEHICLE, 191))
    v.deliver = lambda value, t: reader.on_log(value, t)  # the hook fetch_flight_ulog attaches
    got = asyncio.run(fetch_flight_ulog(v.send, tm, reader, _Offboard(tm), tmp_path / "autopilot.ulg"))
    assert got["fetched"] is True and got["id"] == 0 and got["size_bytes"] == len(new), got
    assert (tmp_path / "autopilot.ulg").read_bytes() == new
    assert reader.on_log is None  # the hook is given back


def test_after_the_flight_an_airborne_vehicle_or_a_silent_one_is_a_note_not_a_crash(tmp_path):
    tm = _flight_telemetry(True, MAV.MAV_LANDED_STATE_IN_AIR)
    reader = TelemetryReader(tm, lambda: (VEHICLE, 191))
    got = asyncio.run(fetch_flight_ulog(lambda m: None, tm, reader, _Offboard(tm), tmp_path / "autopilot.ulg"))
    assert got == {"fetched": False, "reason": "the vehicle is still armed and airborne (PX4 closes the ULog at disarm)"}
    assert asyncio.run(fetch_flight_ulog(lambda m: None, Telemetry(), reader, _Offboard(Telemetry()),
                                         tmp_path / "a.ulg")) == {"fetched": False, "reason": "no vehicle"}
    tm = _flight_telemetry(False, MAV.MAV_LANDED_STATE_ON_GROUND)
    got = asyncio.run(fetch_flight_ulog(lambda m: None, tm, reader, _Offboard(tm), tmp_path / "autopilot.ulg", **FAST))
    assert got["fetched"] is False and got["reason"].startswith("no LOG_ENTRY") and list(tmp_path.iterdir()) == []


# -- the command's options -------------------------------------------------------------------------------
def _flightctl(*args):
    return subprocess.run([sys.executable, "-m", "flightctl", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=60)


@pytest.mark.parametrize("args", [["fetch"], ["fetch", "3", "--last"], ["fetch", "--last", "--connect", "bogus"],
                                  ["list", "--connect-timeout", "0"]])
def test_bad_options_are_one_line_and_exit_2(args, tmp_path):
    r = _flightctl("logs", *args, "--out", str(tmp_path / "o")) if args[0] == "fetch" else _flightctl("logs", *args)
    assert r.returncode == 2, r.stderr
    assert r.stdout == "" and len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("flightctl: error:")
    assert not (tmp_path / "o").exists()
