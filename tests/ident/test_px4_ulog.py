"""Fly the real PX4 SITL (SIH hexacopter) with attitude doublets and identify the ULog it wrote.

Offboard attitude control over MAVLink with pymavlink: arm, take off, switch to OFFBOARD while
streaming SET_ATTITUDE_TARGET at 50 Hz of vehicle time (doublets on pitch, then roll, a small
altitude and velocity hold so the vehicle stays put), land, wait for disarm (which closes the
log, SDLOG_MODE 1), then run the identification on the log.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20.common import MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF

from .conftest import REPO_ROOT

PX4_DIR = REPO_ROOT.parent / "shared" / "px4-sih"
START, STOP = PX4_DIR / "start", PX4_DIR / "stop"
SPEED_FACTOR = 4  # lockstep: the vehicle clock runs this much faster than the wall clock
# an instance of our own: other tests may fly PX4 on instance 0 at the same time (ports shift by N)
INSTANCE = int(os.environ.get("FLIGHTCTL_IDENT_PX4_INSTANCE", "6"))
HOVER_THRUST = 0.5  # MPC_THR_HOVER of the SIH vehicle
ALT_M = 5.0
DOUBLET_RAD = 0.12
OFFBOARD_MAIN_MODE = 6
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128

pytestmark = pytest.mark.px4


def euler_to_quat_wxyz(roll: float, pitch: float, yaw: float) -> list[float]:
    """Hamilton quaternion (w, x, y, z) of Z-Y-X Euler angles (FRD body in NED)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def doublet_schedule_rad(t_s: float) -> tuple[float, float]:
    """(roll_sp, pitch_sp) excitation at ``t_s`` into the offboard phase: pitch doublets, then roll.

    Each doublet: +A for 1 s, -A for 1 s, level for 1.5 s; widths 0.6, 1.0 and 1.6 s for
    a spread of frequencies around the attitude loop's bandwidth.
    """
    seq = []
    for axis in ("pitch", "roll"):
        for width, sign in ((0.6, 1), (1.0, -1), (1.6, 1), (0.8, -1)):
            seq.append((axis, width, sign))
    t = t_s
    for axis, width, sign in seq:
        period = 2 * width + 1.5
        if t < period:
            a = sign * DOUBLET_RAD * (1.0 if t < width else -1.0 if t < 2 * width else 0.0)
            return (a, 0.0) if axis == "roll" else (0.0, a)
        t -= period
    return 0.0, 0.0


def doublet_duration_s() -> float:
    return 2 * sum(2 * w + 1.5 for w in (0.6, 1.0, 1.6, 0.8))


class Vehicle:
    """Minimal pymavlink client for the PX4 offboard link (udpin 14540 + instance)."""

    def __init__(self, instance: int) -> None:
        from pymavlink import mavutil

        port = 14540 + instance
        self.m = mavutil.mavlink_connection(f"udpin:0.0.0.0:{port}", source_system=245)
        if self.m.wait_heartbeat(timeout=20) is None:
            raise RuntimeError(f"no HEARTBEAT from PX4 on udp {port}")
        self.boot_ms = 0
        self.armed = False
        self.custom_mode = 0
        self.z_m = self.vz_mps = self.vx_mps = self.vy_mps = 0.0
        self.yaw_rad = 0.0
        self.landed_state = 0

    def poll(self) -> None:
        while True:
            msg = self.m.recv_match(blocking=False)
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                self.custom_mode = msg.custom_mode
            elif kind == "ATTITUDE":
                self.boot_ms = max(self.boot_ms, msg.time_boot_ms)
                self.yaw_rad = msg.yaw
            elif kind == "LOCAL_POSITION_NED":
                self.z_m, self.vz_mps, self.vx_mps, self.vy_mps = msg.z, msg.vz, msg.vx, msg.vy
            elif kind == "EXTENDED_SYS_STATE":
                self.landed_state = msg.landed_state

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(self.m.target_system, self.m.target_component, cmd, 0, *p)

    def wait_vehicle_s(self, seconds: float, until=None, timeout_wall_s: float = 60.0, every=None) -> bool:
        """Poll for ``seconds`` of vehicle time (or until ``until()``); ``every(t)`` each 20 ms of vehicle time."""
        self.poll()
        t0 = self.boot_ms
        last = t0
        wall_end = time.monotonic() + timeout_wall_s
        while time.monotonic() < wall_end:
            self.poll()
            if until is not None and until():
                return True
            if self.boot_ms - t0 >= seconds * 1000:
                return until is None
            if every is not None and self.boot_ms - last >= 20:
                last = self.boot_ms
                every((self.boot_ms - t0) / 1000.0)
            time.sleep(0.001)
        return False

    def send_attitude(self, roll: float, pitch: float, yaw: float, thrust: float) -> None:
        # type_mask 7: ignore body rates, use the quaternion and normalised thrust
        self.m.mav.set_attitude_target_send(
            self.boot_ms, self.m.target_system, self.m.target_component, 7, euler_to_quat_wxyz(roll, pitch, yaw), 0, 0, 0, thrust
        )


def fly_excitation(run_dir: Path, instance: int) -> Path:
    """Arm, take off, fly the doublets in OFFBOARD, land; returns the ULog path."""
    mav = Vehicle(instance)
    mav.m.mav.request_data_stream_send(mav.m.target_system, mav.m.target_component, 0, 50, 1)
    armed = mav.wait_vehicle_s(0, until=lambda: mav.armed, timeout_wall_s=0.1)
    for _ in range(60):  # "heading estimate not stable" for the first seconds
        mav.command(400, 1.0)
        if mav.wait_vehicle_s(1.0, until=lambda: mav.armed, timeout_wall_s=5):
            armed = True
            break
    assert armed, "PX4 refused to arm"
    # PX4 may deny a take-off for a moment after arming (and disarm if none comes): retried as
    # flightctl's own take-off is (flightctl.mavlink.offboard.Offboard.take_off), seen once on a fresh clone
    climbing = False
    for _ in range(15):
        if not mav.armed:
            mav.command(MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            mav.wait_vehicle_s(1.0, until=lambda: mav.armed, timeout_wall_s=5)
        mav.command(MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
        if mav.wait_vehicle_s(2.0, until=lambda: mav.z_m < -0.3, timeout_wall_s=10):
            climbing = True
            break
    assert climbing, "PX4 refused to take off"
    assert mav.wait_vehicle_s(30, until=lambda: mav.z_m < -(ALT_M - 0.5), timeout_wall_s=60), "no takeoff"
    mav.wait_vehicle_s(2.0)
    yaw0 = mav.yaw_rad
    z_ref = mav.z_m

    def hold(roll_x: float, pitch_x: float) -> None:
        # velocity damping in the heading frame keeps the vehicle near its spot between doublets
        c, s = math.cos(yaw0), math.sin(yaw0)
        v_fwd = mav.vx_mps * c + mav.vy_mps * s
        v_right = -mav.vx_mps * s + mav.vy_mps * c
        pitch = pitch_x + 0.04 * v_fwd
        roll = roll_x - 0.04 * v_right
        thrust = HOVER_THRUST + 0.08 * (mav.z_m - z_ref) + 0.12 * mav.vz_mps
        thrust /= max(math.cos(roll) * math.cos(pitch), 0.7)
        mav.send_attitude(roll, pitch, yaw0, min(max(thrust, 0.2), 0.9))

    mav.wait_vehicle_s(1.0, every=lambda t: hold(0.0, 0.0))  # stream before switching
    mav.command(176, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, OFFBOARD_MAIN_MODE)
    in_offboard = mav.wait_vehicle_s(
        3.0, until=lambda: (mav.custom_mode >> 16) & 0xFF == OFFBOARD_MAIN_MODE, every=lambda t: hold(0.0, 0.0)
    )
    assert in_offboard, "PX4 did not switch to OFFBOARD"
    mav.wait_vehicle_s(doublet_duration_s() + 1.0, every=lambda t: hold(*doublet_schedule_rad(t)), timeout_wall_s=120)
    mav.command(21, *([math.nan] * 7))  # land
    assert mav.wait_vehicle_s(60, until=lambda: not mav.armed, timeout_wall_s=90), "no disarm after landing"
    time.sleep(1.0)  # let the logger close the file
    logs = sorted((run_dir / "rootfs" / "log").rglob("*.ulg"), key=lambda p: p.stat().st_mtime)
    assert logs, f"no ULog under {run_dir}/rootfs/log"
    return logs[-1]


@pytest.fixture(scope="module")
def px4_ulog(tmp_path_factory) -> Path:
    if not START.exists():
        pytest.skip(f"PX4 SITL start script not found at {START}")
    pytest.importorskip("pymavlink", reason="pymavlink not installed")
    run_dir = tmp_path_factory.mktemp("px4sih")
    env = dict(
        os.environ, PX4_SIM_SPEED_FACTOR=str(SPEED_FACTOR), PX4_PARAM_MIS_TAKEOFF_ALT=str(ALT_M), PX4_INSTANCE=str(INSTANCE)
    )
    proc = subprocess.run([str(START), str(run_dir)], env=env, capture_output=True, text=True, timeout=90)
    if proc.returncode != 0:
        pytest.skip(f"PX4 SITL did not start: {proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else proc.returncode}")
    try:
        log = fly_excitation(run_dir, INSTANCE)
        keep = Path(os.environ.get("FLIGHTCTL_PX4_ULOG_COPY", "")) if os.environ.get("FLIGHTCTL_PX4_ULOG_COPY") else None
        if keep:
            shutil.copy(log, keep)
        yield log
    finally:
        subprocess.run([str(STOP), str(run_dir)], timeout=30)


def doublet_span_s(signals) -> tuple[float, float]:
    """(from, to) in the log's time (s) around one axis's doublets: from 2.5 s before the first
    excursion of the setpoint (identify trims 1 s of it) to 4 s after the last (the velocity's
    decay, 1/D = 1 s): 19 s, one window."""
    t = signals.t_s
    hit = t[np.abs(np.nan_to_num(signals.theta_sp_rad)) > 0.8 * DOUBLET_RAD]
    assert hit.size, "no doublet in the log's setpoint"
    # the last excursion of the block ends 1.5 s before its end (PX4's landing tilts later)
    block = hit[hit <= hit[0] + doublet_duration_s() / 2 - 1.5]
    return float(block[0]) - 2.5, float(block[-1]) + 4.0


def test_identify_px4_sih_hexacopter(px4_ulog):
    from flightctl.ident.identify import axis_signals, identify_axis
    from flightctl.ident.logs import read_flight

    data = read_flight(px4_ulog)
    for axis in ("x", "y"):
        # fit over this axis's doublets (as `identify --from --to` would): identify cuts a long
        # flight into even windows of at most 20 s from take-off, and where the doublets fall
        # in them varies with PX4's timing; a window of 9 s hover and part of the doublets fit
        # the forward velocity with R^2 0.78 (a fresh-clone CI)
        t_from, t_to = doublet_span_s(axis_signals(data, axis, gravity_mps2=9.81))
        r = identify_axis(data, axis, mass_kg=1.0, gravity_mps2=9.81, t_from_s=t_from, t_to_s=t_to)
        a, v = r.attitude, r.velocity
        assert len(r.attitude_windows) == 1 and len(r.velocity_windows) == 1
        print(
            f"PX4 SIH axis {axis}: K {a.k_att:.3f}+/-{a.k_att_ci95:.2g} T {a.t_att_s:.3f}+/-{a.t_att_ci95_s:.2g} s"
            f" R2 {a.quality.r2:.3f}; delay fit K {r.attitude_delayed.k_att:.3f} T {r.attitude_delayed.t_att_s:.3f}"
            f" tau {r.attitude_delayed.delay_s:.3f}"
            + (f"; 2Cv/m {v.drag_per_s:.3f}+/-{v.drag_ci95_per_s:.2g} 1/s t_d {v.t_d_s:.3f}+/-{v.t_d_ci95_s:.2g} s R2 {v.quality.r2:.3f}" if v else f"; {r.velocity_error}")
        )
        assert a.quality.r2 > 0.9
        assert 0.9 < a.k_att < 1.25 and 0.15 < a.t_att_s < 0.4
        # most of the lag is dead time on this vehicle: the delay variant fits much better
        assert r.attitude_delayed.quality.r2 > 0.98 and 0.05 < r.attitude_delayed.delay_s < 0.2
        assert v is not None
        # R^2 over the doublets: forward 0.918-0.973, lateral 0.832-0.884 in 7 flights (over the
        # whole flight, in even windows, 0.78-0.96 and 0.72-0.84 in 12); the lateral fit also
        # sees the end of the pitch doublets, which leak into the lateral velocity
        assert v.quality.r2 > (0.85 if axis == "x" else 0.7)
        # SIH: linear drag 1.0 N/(m/s) on a 1.0 kg vehicle, i.e. 2 C_v / m = 1.0 1/s
        assert 0.6 < v.drag_per_s < 1.5
