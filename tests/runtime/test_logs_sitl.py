"""``flightctl logs`` and ``fly --fetch-ulog`` against the in-repo SITL, which keeps no logs: it answers
LOG_REQUEST_LIST with one LOG_ENTRY of num_logs 0, so the client says "no logs" at once instead of
timing out (the real downloads are tested on PX4 SIH, tests/px4/test_logs_px4.py)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from .conftest import REPO

pytestmark = pytest.mark.sitl


def _logs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flightctl", "logs", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=60)


def test_logs_list_on_the_sitl_says_no_logs(sitl_factory):
    sitl = sitl_factory(lockstep=False, speed=1.0, gcs=False)  # free-running: it answers without being stepped
    url = f"udpin:127.0.0.1:{sitl.client_port}"
    r = _logs("list", "--connect", url, "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)  # exactly one JSON document
    assert doc["logs"] == [] and doc["num_logs"] == 0 and doc["vehicle_system_id"] == sitl.system_id
    assert "no logs" in r.stderr
    r = _logs("list", "--connect", url)
    assert r.returncode == 0 and r.stdout == "" and "no logs on system" in r.stderr


def test_logs_fetch_last_on_the_sitl_fails_in_one_line_and_leaves_no_folder(sitl_factory, tmp_path):
    sitl = sitl_factory(lockstep=False, speed=1.0, gcs=False)
    r = _logs("fetch", "--last", "--connect", f"udpin:127.0.0.1:{sitl.client_port}", "--out", str(tmp_path / "o"))
    assert r.returncode == 4, r.stderr
    assert r.stderr.strip().splitlines() == [f"flightctl: error: system {sitl.system_id} has no logs"]
    assert not (tmp_path / "o").exists()


def test_fly_fetch_ulog_on_the_sitl_notes_that_there_is_no_log(sitl_factory, fly, tmp_path):
    sitl = sitl_factory(gcs=False)
    f = fly(sitl, tmp_path / "run", "--takeoff", "3", "--velocity", "1,0", "--duration", "2", "--fetch-ulog")
    assert f.wait() == 0, f.stderr[-2000:]
    assert f.summary["exit_status"] == "MISSION_COMPLETE"
    assert f.summary["ulog"] == {"fetched": False, "reason": "the vehicle has no logs"}, f.summary["ulog"]
    assert not (tmp_path / "run" / "autopilot.ulg").exists()
