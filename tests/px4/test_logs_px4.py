"""The vehicle's ULog over MAVLink's log protocol on the real PX4 (SIH), from the companion's link.

One PX4, one flight: take off, 5 s at 2 m/s north, land (flightctl's default), PX4 disarms and closes
its ULog (logged from arming, SDLOG_MODE 0, as on a vehicle); ``fly --fetch-ulog`` downloads it into the run
folder. Then, on the same PX4, ``logs list`` shows that log and ``logs fetch --last`` downloads it
again. Each file is PX4's own, byte for byte, and pyulog reads it. Throughput is printed, not asserted.
"""

from __future__ import annotations

import json
import subprocess
import sys

from pyulog import ULog

from .conftest import REPO, fly_to_the_end


def _flightctl(*args: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flightctl", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s)


# PX4 SITL logs from boot (SDLOG_MODE 1: 9.9 MB for this flight, fetched twice); a vehicle's default is
# from arming to disarm (SDLOG_MODE 0: 7.7 MB, the same flight in it)
ULOG_PARAMS = {"SDLOG_MODE": 0}


def test_fly_fetch_ulog_then_logs_list_and_fetch_last(px4_factory, fly, tmp_path):
    px4, flight, code = fly_to_the_end(lambda: px4_factory(params=ULOG_PARAMS), fly, tmp_path / "run", "--velocity",
                                       "2,0", "--duration", "5", "--fetch-ulog", "--json", timeout_s=400)
    assert code == 0, flight.stderr[-3000:]
    summary = json.loads(flight.stdout)
    assert summary["exit_status"] == "MISSION_COMPLETE"
    states = [r["state"] for r in flight.rows()]
    assert "landing" in states and states[-1] == "done"  # it landed (and PX4 disarmed: the log is closed)

    # fly --fetch-ulog: the flight's log in the run folder, PX4's file byte for byte
    ulog = summary["ulog"]
    assert ulog["fetched"] is True, ulog
    print(f"fly --fetch-ulog: {ulog['size_bytes'] / 1e6:.2f} MB in {ulog['seconds']:.1f} s = "
          f"{ulog['throughput_kB_s']:.0f} kB/s ({ulog['requests']} requests, {ulog['rerequests']} for lost datagrams, "
          f"request size {ulog['chunk_bytes']} B)")
    fetched = tmp_path / "run" / "autopilot.ulg"
    assert ulog["path"] == str(fetched) and fetched.stat().st_size == ulog["size_bytes"]
    on_px4 = px4.ulogs()
    assert on_px4, "PX4 wrote no ULog"
    assert fetched.read_bytes() == on_px4[-1].read_bytes()
    parsed = ULog(str(fetched))
    assert {"vehicle_attitude", "vehicle_local_position"} <= {d.name for d in parsed.data_list}
    assert not list((tmp_path / "run").glob(".*.part"))

    # identify reads the file as it is and finds the flight in it (whether 5 s at 2 m/s excite enough
    # for a good fit is another matter: it fitted, with a warning about the y axis)
    ident = _flightctl("identify", str(fetched), "--json", timeout_s=120)
    for unreadable in ("cannot read", "not a readable ULog", "not a PX4 ULog", "no flight in this log"):
        assert unreadable not in ident.stderr, ident.stderr
    print("identify on the fetched ULog:", ident.returncode, ident.stderr.strip().splitlines()[-1:])

    # logs list: the flight's log is there, with the size fetched
    listed = _flightctl("logs", "list", "--connect", px4.offboard_url, "--json", timeout_s=60)
    assert listed.returncode == 0, listed.stderr
    logs = json.loads(listed.stdout)["logs"]
    assert ulog["id"] in [e["id"] for e in logs]
    entry = next(e for e in logs if e["id"] == ulog["id"])
    assert entry["size_bytes"] == ulog["size_bytes"] and entry["time_utc"] is not None
    assert max(logs, key=lambda e: (e["time_utc_s"], e["id"]))["id"] == ulog["id"]  # the newest

    # logs fetch --last: the same log again, under its id and time, of the listed size
    out = tmp_path / "logs"
    got = _flightctl("logs", "fetch", "--last", "--connect", px4.offboard_url, "--out", str(out), "--json")
    assert got.returncode == 0, got.stderr
    doc = json.loads(got.stdout)
    print(f"logs fetch --last: {doc['size_bytes'] / 1e6:.2f} MB in {doc['seconds']:.1f} s = "
          f"{doc['throughput_kB_s']:.0f} kB/s ({doc['requests']} requests, {doc['rerequests']} for lost datagrams)")
    path = out / f"{doc['id']}-{entry['time_utc'][:10].replace('-', '')}-{entry['time_utc'][11:19].replace(':', '')}.ulg"
    assert doc["path"] == str(path) and sorted(p.name for p in out.iterdir()) == [path.name]
    assert doc["size_bytes"] == entry["size_bytes"] == path.stat().st_size
    assert path.read_bytes() == fetched.read_bytes()
    assert ULog(str(path)).data_list
    assert "kB/s" in got.stderr  # the human summary says the speed too
