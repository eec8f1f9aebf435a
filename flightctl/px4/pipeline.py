"""The paper's pipeline on the real PX4: excitation flight -> PX4's ULog -> identify -> design -> gains.

1. Fly :data:`flightctl.px4.missions.EXCITATION` (velocity doublets on each axis, flown by
   flightctl in OFFBOARD over SET_ATTITUDE_TARGET), land, wait for PX4 to disarm (which closes
   its ULog; this build logs from boot to disarm).
2. ``flightctl identify ULOG --gains BASE --mass M --out NEW --json`` on the log PX4 wrote
   (attitude setpoint -> attitude, attitude -> EKF velocity).
3. ``flightctl design``: if the switching authority ``c/|S B_s|`` does not cover what u_eq
   misses at top speed over the payload range, raise ``c`` to the design's suggested value
   (rounded up to 0.1).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from flightctl.px4 import missions
from flightctl.px4.sitl import Px4Sitl


def wait_disarmed(px4: Px4Sitl, timeout_s: float = 60.0) -> bool:
    from flightctl.mavlink.gcs import GroundStation

    gcs = GroundStation(px4.gcs_url, px4.system_id, quiet=True)
    try:
        gcs.wait_until(lambda g: not g.armed, timeout_s, "disarm after landing")
    finally:
        gcs.close()
    return True


def fly_excitation(px4: Px4Sitl, out_dir: Path, gains: Path, console=None) -> tuple[Path, dict]:
    """Fly the excitation on a running PX4; returns (a copy of PX4's ULog, the run summary)."""
    from flightctl.runs import RunSpec, fly_run

    out_dir.mkdir(parents=True, exist_ok=True)
    run = RunSpec(missions.mission(missions.EXCITATION), gains, out_dir / "excitation", controller="rmismc",
                  connect=px4.offboard_url, sitl=None, clock="vehicle", takeoff_alt_m=5.0, label="excitation")
    summary = fly_run(run, console=console)
    if summary["exit_code"] != 0:
        raise RuntimeError(f"excitation flight failed: {summary['exit_reason']}")
    wait_disarmed(px4)
    logs = px4.ulogs()  # this build logs from boot until disarm (logger mode=all): the newest is the flight
    if not logs:
        raise RuntimeError(f"PX4 wrote no ULog under {px4.run_dir}/rootfs/log")
    log = logs[-1]
    size = -1
    for _ in range(50):  # the logger closes the file after disarm
        if log.stat().st_size == size:
            break
        size = log.stat().st_size
        time.sleep(0.1)
    dst = out_dir / "excitation.ulg"
    shutil.copy(log, dst)
    return dst, summary


def identify(ulog: Path, base_gains: Path, out_gains: Path, mass_kg: float, plot: Path | None = None) -> dict:
    """Run ``flightctl identify`` (the CLI, as a user would) and return its JSON."""
    cmd = [sys.executable, "-m", "flightctl", "identify", str(ulog), "--gains", str(base_gains), "--mass", f"{mass_kg:g}",
           "--out", str(out_gains), "--json"]
    if plot is not None:
        cmd += ["--plot", str(plot)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"flightctl identify failed ({proc.returncode}): {proc.stderr.strip()[-1500:]}")
    doc = json.loads(proc.stdout)
    doc["stderr"] = proc.stderr
    return doc


def raise_c_for_authority(gains_path: Path) -> dict:
    """Design from the file; if the authority check fails, raise [ismc] c to the suggested value (in place)."""
    from flightctl.design import design
    from flightctl.gains import load_gains

    d = design(load_gains(gains_path))
    chk = d.authority
    info = {"c_before": d.surface.c, "authority_before_rad": chk.authority_rad,
            "u_eq_miss_rad": list(chk.miss_rad), "masses_kg": list(chk.masses_kg),
            "suggested_c": chk.suggested_c, "ok_before": chk.ok, "warnings": list(d.warnings)}
    c = d.surface.c
    if not chk.ok or chk.suggested_c > c:
        c = math.ceil(chk.suggested_c * 10) / 10
        text = gains_path.read_text(encoding="utf-8")
        text, n = re.subn(r"(?m)^(c\s*=\s*)[0-9.eE+-]+", lambda m: f"{m.group(1)}{c:g}", text, count=1)
        if n != 1:
            raise RuntimeError(f"{gains_path}: no [ismc] c line to raise")
        gains_path.write_text(text, encoding="utf-8")
    d2 = design(load_gains(gains_path))
    info.update(c_after=d2.surface.c, authority_after_rad=d2.authority.authority_rad, ok_after=d2.authority.ok,
                warnings_after=list(d2.warnings))
    return info
