"""A small lockstep MAVLink client (pymavlink codec + a UDP socket) for tests and benches.

It implements the client side of the lockstep protocol in sitl/README.md: bind the port the
SITL sends to, and after every batch terminator (SYSTEM_TIME) send exactly one setpoint stamped
with the vehicle's time_boot_ms. Commands and parameter writes go out right before that
setpoint, so the SITL applies them before the next step (deterministic timing); their
COMMAND_ACKs are collected while the setpoint stream continues.
"""

from __future__ import annotations

import math
import select
import socket
import time

from .autopilot.commander import custom_mode_of
from .mavlink import codec
from .mavlink.codec import MAV
from .physics import quat


class LockstepClient:
    def __init__(self, port: int, target_system: int = 1, wall_timeout_s: float = 10.0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.mav = codec.new_mavlink(255, 190)
        self.target = target_system
        self.remote = None
        self.wall_timeout_s = wall_timeout_s
        self.time_boot_ms = 0
        self.last: dict[str, object] = {}
        self.acks: dict[int, int] = {}
        self.statustext: list[str] = []
        self.params: dict[str, float] = {}
        self.setpoint = ("attitude", (1.0, 0.0, 0.0, 0.0), 0.0)
        self.batches = 0
        self.streaming = True
        self._pending: list = []       # commands go out just before the next setpoint

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ I/O
    def _recv(self, timeout_s: float) -> list:
        r, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        out = []
        if not r:
            return out
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            self.remote = addr
            msgs, _, _ = codec.parse_datagram(self.mav, data)
            out.extend(msgs)
        return out

    def send(self, msg) -> None:
        if self.remote is not None:
            self.sock.sendto(msg.pack(self.mav), self.remote)

    def send_raw(self, data: bytes) -> None:
        if self.remote is not None:
            self.sock.sendto(data, self.remote)

    def _on(self, m) -> bool:
        """Record a message; True if it ends a lockstep batch."""
        t = m.get_type()
        self.last[t] = m
        if hasattr(m, "time_boot_ms"):
            self.time_boot_ms = max(self.time_boot_ms, m.time_boot_ms)
        if t == "COMMAND_ACK":
            self.acks[m.command] = m.result
        elif t == "STATUSTEXT":
            self.statustext.append(m.text)
        elif t == "PARAM_VALUE":
            self.params[m.param_id] = m.param_value
        return t == "SYSTEM_TIME"

    def queue(self, msg) -> None:
        """Send msg just before the next setpoint, so the SITL applies it before the next step
        (deterministic timing in lockstep); at once when not streaming."""
        if self.streaming:
            self._pending.append(msg)
        else:
            self.send(msg)

    def _send_setpoint(self) -> None:
        if not self.streaming:
            return
        for m in self._pending:
            self.send(m)
        self._pending.clear()
        sp = self.setpoint
        ms = self.time_boot_ms
        if sp[0] == "attitude":
            _, q, thrust = sp
            self.send(self.mav.set_attitude_target_encode(ms, self.target, 1, 7, q, 0.0, 0.0,
                                                          0.0, thrust))
        elif sp[0] == "velocity":
            _, vel, yaw = sp
            mask = codec.POS_IGNORE_ALL_POS | codec.POS_IGNORE_ALL_ACC | codec.POS_IGNORE_YAW_RATE
            self.send(self.mav.set_position_target_local_ned_encode(
                ms, self.target, 1, MAV.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vel[0], vel[1],
                vel[2], 0, 0, 0, yaw, 0))

    def wait_connected(self) -> None:
        deadline = time.monotonic() + self.wall_timeout_s
        while "HEARTBEAT" not in self.last:
            if time.monotonic() > deadline:
                raise TimeoutError("no HEARTBEAT from the SITL")
            for m in self._recv(0.2):
                self._on(m)

    # ------------------------------------------------------------------ stepping
    def step(self) -> int:
        """Wait for the next batch (wall timeout), answer with the setpoint.

        Returns the batch's time_boot_ms."""
        deadline = time.monotonic() + self.wall_timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no telemetry batch from the SITL")
            ended = False
            for m in self._recv(left):
                ended |= self._on(m)
            if ended:
                self.batches += 1
                self._send_setpoint()
                return self.time_boot_ms

    def run_until_ms(self, t_ms: int, on_step=None) -> None:
        while self.time_boot_ms < t_ms:
            self.step()
            if on_step is not None:
                on_step(self)

    def run_for(self, duration_s: float, on_step=None) -> None:
        self.run_until_ms(self.time_boot_ms + int(duration_s * 1000), on_step)

    def wait_until(self, predicate, timeout_sim_s: float) -> bool:
        end = self.time_boot_ms + int(timeout_sim_s * 1000)
        while self.time_boot_ms < end:
            if predicate(self):
                return True
            self.step()
        return predicate(self)

    # ------------------------------------------------------------------ commands
    def command(self, command: int, *params: float, timeout_sim_s: float = 2.0) -> int | None:
        """COMMAND_LONG; keeps stepping until its ACK arrives; returns MAV_RESULT or None."""
        p = list(params) + [0.0] * (7 - len(params))
        self.acks.pop(command, None)
        self.queue(self.mav.command_long_encode(self.target, 1, command, 0, *p))
        self.wait_until(lambda c: command in c.acks, timeout_sim_s)
        return self.acks.get(command)

    def arm(self) -> int | None:
        return self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def set_mode(self, mode: str) -> int | None:
        cm = custom_mode_of(mode)
        return self.command(MAV.MAV_CMD_DO_SET_MODE, 1.0, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF)

    def set_param(self, name: str, value: float) -> None:
        self.queue(self.mav.param_set_encode(self.target, 1, name.encode(), value,
                                             MAV.MAV_PARAM_TYPE_REAL32))
        self.wait_until(lambda c: c.params.get(name) == value, 2.0)

    def takeoff(self) -> int | None:
        return self.command(MAV.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan,
                            math.nan, math.nan)

    # ------------------------------------------------------------------ state
    @property
    def mode(self) -> int | None:
        hb = self.last.get("HEARTBEAT")
        return None if hb is None else hb.custom_mode

    @property
    def armed(self) -> bool:
        hb = self.last.get("HEARTBEAT")
        return bool(hb and hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def position_ned_m(self) -> tuple:
        p = self.last.get("LOCAL_POSITION_NED")
        return (math.nan,) * 3 if p is None else (p.x, p.y, p.z)

    @property
    def landed_state(self) -> int | None:
        e = self.last.get("EXTENDED_SYS_STATE")
        return None if e is None else e.landed_state

    def attitude_setpoint(self, roll_rad: float, pitch_rad: float, yaw_rad: float,
                          thrust_norm: float) -> None:
        self.setpoint = ("attitude", quat.from_euler(roll_rad, pitch_rad, yaw_rad), thrust_norm)
