"""The PX4 launcher's two sources, and what a real PX4 does right after boot.

* ``FLIGHTCTL_PX4_SITL`` pointing at something unusable is refused with a one-line reason.
* A PX4 build dir (the layout `make px4_sitl sihsim_hex` leaves in build/px4_sitl_default:
  bin/px4, its command links, etc/), here assembled from the shared PX4's own files, is started
  by our launcher, not by a script; and flown straight after boot at real time, before PX4 says
  "Ready for takeoff": PX4 refuses to arm until its estimator settles, flightctl retries with back-off.
"""

from __future__ import annotations

import os
import shutil

import pytest

from flightctl.px4 import missions
from flightctl.mavlink.gcs import GroundStation
from flightctl.px4.sitl import DEFAULT_START, ENV_VAR, Px4Sitl, Px4Source, locate

from .conftest import _RUNNING, SPEED, _guard, pick_instance


def test_override_that_is_not_px4_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV_VAR, str(tmp_path))
    source, why = locate()
    assert source is None and ENV_VAR in why and "\n" not in why


def _build_dir_from(script_source: Px4Source, dst):
    """A PX4 SITL build-dir layout (bin/px4 + command links, etc/) from the start script's files."""
    here = script_source.path.parent
    if not (here / "bin" / "links.txt").exists():
        pytest.skip(f"{here} has no bin/links.txt to build a PX4 build-dir layout from")
    (dst / "bin").mkdir(parents=True)
    shutil.copy(here / "bin" / "px4", dst / "bin" / "px4")
    shutil.copy(here / "bin" / "px4-alias.sh", dst / "bin" / "px4-alias.sh")
    for name in (here / "bin" / "links.txt").read_text().split():
        os.symlink("px4", dst / "bin" / name)
    os.symlink(here / "etc", dst / "etc")
    return dst


def test_build_dir_px4_arms_after_refusals(px4_source, fly, tmp_path, monkeypatch):
    if px4_source.kind != "script":
        pytest.skip("this test assembles a build dir from a start script's files")
    build = _build_dir_from(px4_source, tmp_path / "build" / "px4_sitl_default")
    monkeypatch.setenv(ENV_VAR, str(tmp_path))  # the PX4-Autopilot tree: build/px4_sitl_default inside
    source, why = locate()
    assert source == Px4Source("build", build), why
    # real time (speed factor 1): flightctl connects while PX4's estimator is still settling
    sitl = Px4Sitl(instance=pick_instance(), speed_factor=1, source=source, run_dir=tmp_path / "run", wait_ready=False)
    _guard()
    _RUNNING.append(sitl)
    try:
        sitl.start()
        mission = missions.write({"name": "hover", "segment": [{"kind": "hold", "duration_s": 1.0}]},
                                 tmp_path / "hover.toml")
        flight = fly(sitl, tmp_path / "rec", "--mission", str(mission), "--no-land", takeoff=2.5)
        code = flight.wait(timeout_s=120)
        assert code == 0, flight.stdout + flight.stderr[-2000:]
        refusals = [line for line in flight.stderr.splitlines() if "arming refused" in line]
        print("\n".join(refusals))
        # measured: PX4 answers MAV_RESULT_TEMPORARILY_REJECTED 2-3 times in the first seconds
        assert refusals, "PX4 armed at once: the refusal/back-off path was not exercised"
        assert all("COMMAND_ACK MAV_RESULT_" in line and "retrying" in line for line in refusals), refusals
        assert " s" in flight.stderr.split("retrying", 1)[1][:20]  # "retrying in 0.5 s" (the console may wrap)
        gcs = GroundStation(sitl.gcs_url, sitl.system_id, quiet=True)
        try:
            assert gcs.armed and gcs.mode == "AUTO.LOITER", (gcs.mode, gcs.armed)  # --no-land: PX4 holds
        finally:
            gcs.close()
        assert "Ready for takeoff" in sitl.log_path.read_text(errors="replace")
    finally:
        sitl.stop()
    assert not sitl.alive()
