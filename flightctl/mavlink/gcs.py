"""A minimal ground station: flightctl's own link, telemetry reader and offboard protocol in a
background thread, with a blocking API for tests, scripts and the PX4 pipeline.

It speaks as system 255, component MAV_COMP_ID_MISSIONPLANNER (what QGroundControl uses), sends
a GCS HEARTBEAT twice a second, follows one vehicle's HEARTBEAT (every mode change kept in
:attr:`GroundStation.modes_seen`) and commands modes with :class:`~flightctl.mavlink.offboard.Offboard`.

    with GroundStation("udpout://127.0.0.1:18574") as gcs:   # PX4's GCS link of instance 4
        gcs.wait_until(lambda g: g.mode == "OFFBOARD", 30, "OFFBOARD")
        gcs.set_mode("AUTO.LOITER")
"""

from __future__ import annotations

import asyncio
import threading
import time

from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.link import MavlinkLink
from flightctl.mavlink.offboard import Offboard
from flightctl.mavlink.telemetry import Telemetry, TelemetryReader

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = MAV.MAV_COMP_ID_MISSIONPLANNER
# streams a mode watcher does not need (PX4's GCS link sends ~400 messages/s of vehicle time; parsing
# them in Python at a speed factor of 5 starves the controller next to it)
QUIET_STREAMS = tuple(getattr(MAV, f"MAVLINK_MSG_ID_{name}") for name in (
    "POSITION_TARGET_LOCAL_NED", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION",
    "ATTITUDE_TARGET", "SERVO_OUTPUT_RAW", "RC_CHANNELS", "OPTICAL_FLOW", "HIGHRES_IMU", "ODOMETRY", "ALTITUDE",
    "DISTANCE_SENSOR", "VFR_HUD", "POSITION_TARGET_GLOBAL_INT", "GPS_RAW_INT", "SCALED_IMU", "RAW_IMU",
    "SCALED_PRESSURE", "SCALED_IMU2", "SCALED_IMU3", "ESTIMATOR_STATUS", "VIBRATION", "BATTERY_STATUS"))


class GroundStation:
    """``url``: any link URL; ``system_id``: the vehicle to follow (None: the first autopilot);
    ``quiet``: ask the vehicle to stop the streams listed in :data:`QUIET_STREAMS` on this link."""

    def __init__(self, url: str, system_id: int | None = None, timeout_s: float = 20.0, quiet: bool = False,
                 signing_key: bytes | None = None):
        self.tm = Telemetry()
        self.modes_seen: list[str] = []
        self.heard: set[tuple[int, int, str]] = set()  # (system, component, message type) of everything received
        self._reader = TelemetryReader(self.tm, lambda: (GCS_SYSTEM_ID, GCS_COMPONENT_ID), system_id)
        self._loop = asyncio.new_event_loop()
        self.link = MavlinkLink(url, self._on_message, system_id=GCS_SYSTEM_ID, component_id=GCS_COMPONENT_ID,
                                signing_key=signing_key)
        self.offboard = Offboard(self.link.send, self.tm, lambda: self.tm.system_id or 1)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="gcs", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise self._error
        try:
            self.wait_until(lambda g: g.tm.heartbeat is not None, timeout_s,
                            f"a HEARTBEAT from {'system ' + str(system_id) if system_id else 'a vehicle'} on {url}")
        except AssertionError as exc:
            self.close()
            raise TimeoutError(str(exc)) from None
        if quiet:
            for msg_id in QUIET_STREAMS:
                self._call(self.link.send, codec.message_interval(self.tm.system_id, msg_id, 0.0))

    # -- the background loop ----------------------------------------------------------------
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self.link.open())
        except BaseException as exc:  # a port in use, a bad device: raised in the caller's thread
            self._error = exc
            self._ready.set()
            return
        self._heartbeat_task = self._loop.create_task(self._heartbeats())
        self._ready.set()
        self._loop.run_forever()

    async def _heartbeats(self) -> None:
        while True:
            self.link.send(codec.gcs_heartbeat())
            await asyncio.sleep(0.5)

    def _on_message(self, msg, arrival_s: float) -> None:
        self.heard.add((msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type()))
        before = self.tm.heartbeats
        self._reader.on_message(msg, arrival_s)
        if self.tm.heartbeats != before:
            if not self.modes_seen or self.modes_seen[-1] != self.tm.heartbeat.mode:
                self.modes_seen.append(self.tm.heartbeat.mode)

    def _call(self, fn, *args):
        self._loop.call_soon_threadsafe(fn, *args)

    # -- what a test or script uses ---------------------------------------------------------
    @property
    def system_id(self) -> int | None:
        return self.tm.system_id

    @property
    def mode(self) -> str:
        return self.tm.heartbeat.mode if self.tm.heartbeat else ""

    @property
    def armed(self) -> bool:
        return bool(self.tm.heartbeat and self.tm.heartbeat.armed)

    def wait_until(self, pred, timeout_s: float, what: str) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if pred(self):
                return
            time.sleep(0.02)
        raise AssertionError(f"GCS: timed out after {timeout_s:g} s waiting for {what} (modes seen {self.modes_seen})")

    def set_mode(self, mode: str, timeout_s: float = 3.0) -> bool:
        """Ask for a PX4 mode (MAV_CMD_DO_SET_MODE with retries); True once the vehicle accepted it."""
        fut = asyncio.run_coroutine_threadsafe(self.offboard.set_mode(mode, timeout_s, trust_ack=True), self._loop)
        return fut.result(timeout_s + 2.0)

    def arm(self, timeout_s: float = 20.0) -> None:
        """Arm as a pilot would from the ground station (PX4's refusals right after boot retried)."""
        asyncio.run_coroutine_threadsafe(self.offboard.arm(timeout_s), self._loop).result(timeout_s + 5.0)

    def take_off(self, altitude_m: float, timeout_s: float = 20.0) -> None:
        """MIS_TAKEOFF_ALT, then MAV_CMD_NAV_TAKEOFF, refusals retried for ``timeout_s`` (raises
        CommandRefused after)."""
        self._call(self.link.send, codec.param_set(self.tm.system_id, "MIS_TAKEOFF_ALT", altitude_m))
        asyncio.run_coroutine_threadsafe(self.offboard.take_off(timeout_s), self._loop).result(timeout_s + 5.0)

    def send(self, msg) -> None:
        """Send any message as the ground station (from its own thread)."""
        self._call(self.link.send, msg)

    async def _shutdown(self) -> None:
        self._heartbeat_task.cancel()
        await asyncio.gather(self._heartbeat_task, return_exceptions=True)
        self.link.close()

    def close(self) -> None:
        if self._loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop).result(3.0)
            finally:
                self._loop.call_soon_threadsafe(self._loop.stop)
                self._thread.join(timeout=3)
        else:
            self.link.close()
        if not self._loop.is_running() and not self._loop.is_closed():
            self._loop.close()

    def __enter__(self) -> "GroundStation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
