"""A minimal ground station on PX4's GCS link (pymavlink, real UDP): watch the mode, send commands.

PX4's GCS link of instance N listens on UDP 18570+N; we send to it from an ephemeral port
(a HEARTBEAT every 0.5 s) and PX4 answers to that sender, so several instances never fight
over UDP 14550. A reader thread keeps up with PX4's streams, so the mode is always current
and every mode change is kept in :attr:`modes_seen`.
"""

from __future__ import annotations

import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

GCS_SYSTEM_ID = 255
# message ids silenced on our GCS link: the 50 Hz and 10-20 Hz streams of px4-rc.mavlink
QUIET = (85, 32, 33, 30, 31, 83, 36, 65, 100, 105, 331, 141, 132, 74, 87, 24, 26, 27, 29, 116, 129, 230, 241, 147)


class Gcs:
    def __init__(self, url: str, system_id: int, timeout_s: float = 20.0):
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.target = system_id
        self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSTEM_ID, dialect="common")
        self.last_heartbeat = None
        self.modes_seen: list[str] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="gcs-reader", daemon=True)
        self._thread.start()
        t_end = time.monotonic() + timeout_s
        while self.last_heartbeat is None:
            if time.monotonic() > t_end:
                self.close()
                raise TimeoutError(f"no HEARTBEAT from PX4 system {system_id} on {url} in {timeout_s:g} s")
            time.sleep(0.05)
        # PX4's GCS link streams ~400 messages/s of vehicle time; a mode watcher needs only the
        # HEARTBEAT, and parsing the rest in Python at speed factor 5 starves the controller
        for msg_id in QUIET:
            with self._lock:
                self.conn.mav.command_long_send(self.target, 1, 511, 0, msg_id, -1, 0, 0, 0, 0, 0)

    def _run(self) -> None:
        from flightctl.mavlink.codec import px4_mode_name

        m = self.mavutil.mavlink
        last_sent = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_sent >= 0.5:
                last_sent = now
                with self._lock:
                    self.conn.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE)
            try:
                msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
            except OSError:
                if self._stop.is_set():
                    return
                continue
            if msg is not None and msg.get_srcSystem() == self.target and msg.get_srcComponent() == 1:
                self.last_heartbeat = msg
                mode = px4_mode_name(msg.custom_mode)
                if not self.modes_seen or self.modes_seen[-1] != mode:
                    self.modes_seen.append(mode)

    @property
    def mode(self) -> str:
        from flightctl.mavlink.codec import px4_mode_name

        return px4_mode_name(self.last_heartbeat.custom_mode) if self.last_heartbeat else ""

    @property
    def armed(self) -> bool:
        return bool(self.last_heartbeat and self.last_heartbeat.base_mode & 128)

    def wait_until(self, pred, timeout_s: float, what: str) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if pred(self):
                return
            time.sleep(0.02)
        raise AssertionError(f"GCS: timed out after {timeout_s:g} s waiting for {what} (modes seen {self.modes_seen})")

    def set_mode(self, mode: str) -> None:
        from flightctl.mavlink.codec import px4_custom_mode

        c = px4_custom_mode(mode)
        with self._lock:
            self.conn.mav.command_long_send(self.target, 1, 176, 0, 1, (c >> 16) & 0xFF, (c >> 24) & 0xFF, 0, 0, 0, 0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()
