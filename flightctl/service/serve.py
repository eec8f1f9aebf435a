"""``flightctl serve``: the long-lived companion process, a flight at a time.

    connect -> wait for the pilot -> fly -> hand back -> (a new run folder) wait again ...

Each *session* is one :class:`~flightctl.runtime.app.FlightApp` with ``engage = pilot`` (or, for
the first session only, ``auto``): it connects (a serial device that is not there yet is waited
for), streams bumpless setpoints, flies from the pilot's selection of OFFBOARD, and ends when the
pilot takes over, the mission completes or a failsafe hands back; then the next session waits
again. A session in which flightctl never took the vehicle leaves no run folder; one in which it
did leaves its own, and the oldest beyond ``[runs] keep`` are deleted. The vehicle gone silent
while waiting ends the session too, so the next one reconnects and asks for its streams anew (a
rebooted autopilot forgot them).

Beside the sessions, for the whole process: the MQTT side (status, telemetry, live commands to
whichever flight is on, through :class:`SessionPort`), the operator's view (one
:class:`~flightctl.viewer.hub.ViewHub`: the Foxglove WebSocket server of ``[foxglove] listen``
stays up across flights, each flight writes its own ``flight.mcap``), and systemd's notify
protocol (READY once the vehicle answers, STATUS lines, WATCHDOG from the control loop's ticks).
SIGTERM hands back and exits 0.
"""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import signal
import time
from dataclasses import replace
from pathlib import Path

from flightctl import eventlog
from flightctl.exits import ExitCode, ExitStatus
from flightctl.jsonio import dumps
from flightctl.run_dirs import finished_runs, make_run_dir, prune
from flightctl.runtime.port import FlightSnapshot
from flightctl.service.config import ConfigError, ServeConfig, read_secret
from flightctl.service.sdnotify import SystemdNotifier
from flightctl.waits import wait_set

LOG = eventlog.get("serve")
CONNECT_PATIENCE_S = 365 * 24 * 3600.0  # a service waits for its vehicle as long as it runs
RETRY_S = 2.0  # after a session that found no vehicle or lost it: a pause before the next


class SessionPort:
    """The :class:`~flightctl.runtime.port.FlightPort` of whichever flight is on (MQTT lives longer
    than a flight); between flights a snapshot that says so, and requests go nowhere."""

    def __init__(self, controller: str, engage: str):
        self.current = None  # the flight's AppPort
        self._idle = FlightSnapshot(t_s=0.0, state="connecting", mode="", armed=False, engage=engage,
                                    controller=controller, vn_mps=None, ve_mps=None, z_m=None, target_vn_mps=None,
                                    target_ve_mps=None, tilt_rad=None, hovering=False, offset_ne_m=None,
                                    loop_ticks=0, loop_overruns=0, lateness_p99_ms=None)

    def snapshot(self) -> FlightSnapshot:
        return self.current.snapshot() if self.current is not None else self._idle

    def request_controller(self, name: str) -> None:
        if self.current is not None:
            self.current.request_controller(name)

    def apply_command(self, cmd) -> None:
        if self.current is not None:
            self.current.apply_command(cmd)

    def say(self, text: str) -> None:
        LOG.info(text)


class Service:
    def __init__(self, cfg: ServeConfig, notifier: SystemdNotifier | None = None, clock=time.monotonic):
        from flightctl.design import design
        from flightctl.gains import load_gains

        self.cfg = cfg
        self.notifier = notifier or SystemdNotifier()
        self.clock = clock
        v = cfg.vehicle
        self.gains = load_gains(v.gains)
        self.design = design(self.gains)
        self.max_tilt_rad = v.max_tilt_rad if v.max_tilt_rad is not None else self.gains.ismc.u_max_rad
        self.mission = _mission(v.mission) if v.mission else None
        self.runs_dir = Path(cfg.runs.dir)
        self.signing_key = _signing_key(v.signing_key_file) if v.signing_key_file else None
        self.port = SessionPort(v.controller, v.engage)
        self.live = self._live_service() if cfg.mqtt is not None else None
        self.view = None  # the ViewHub, with its server bound now: a port in use fails before anything flies
        self._open_view()
        self.stopping = asyncio.Event()
        self.app = None  # the session's FlightApp
        self.sessions = 0
        self.flights: list[dict] = []
        self.ready = False
        self._engage = v.engage
        self._status = ""

    # -- what a session flies ---------------------------------------------------------------
    def _live_service(self):
        from flightctl.service.commands import CommandChecker, Envelope, load_command_key
        from flightctl.service.live import LiveService
        from flightctl.service.mqtt import parse_mqtt_url

        m = self.cfg.mqtt
        url = parse_mqtt_url(m.url)
        if m.password_file:
            url = replace(url, password=read_secret(m.password_file, "[mqtt] password_file", strip=True).decode(
                "utf-8", "replace"))
        key = load_command_key(m.command_key_file) if m.command_key_file else None
        checker = CommandChecker(Envelope.from_gains(self.gains, self.max_tilt_rad), key=key, vehicle_id=m.vehicle_id)
        return LiveService(self.port, url, m.vehicle_id, checker, self.gains.name, m.telemetry_hz, m.tls_ca_file)

    def _targets(self):
        from flightctl.runtime.targets import LiveTargets, MissionTargets

        if self.mission is not None and self.live is None:
            return MissionTargets(self.mission)
        return LiveTargets(MissionTargets(self.mission) if self.mission is not None else None)

    def _options(self, record_dir: Path):
        from flightctl.runtime.flight_control import Limits
        from flightctl.runtime.options import FlyOptions

        v = self.cfg.vehicle
        auto = self._engage == "auto"
        return FlyOptions(url=v.connect, controller=v.controller, engage=self._engage,
                          takeoff_alt_m=v.takeoff_alt_m if auto else None, clock=v.clock, record_dir=record_dir,
                          limits=Limits(max_tilt_rad=self.max_tilt_rad), baud=v.baud, flow_control=v.flow_control,
                          wait_for_device=True, system_id=v.system_id, component_id=v.component_id,
                          target_system=v.target_system, gcs_url=v.gcs, signing_key=self.signing_key,
                          realtime_priority=v.realtime_priority, connect_timeout_s=CONNECT_PATIENCE_S,
                          silence_s=v.silence_s, live=False, fetch_ulog=v.fetch_ulog, mcap=self.cfg.runs.mcap,
                          last_heartbeat_poweroff=False)  # the service stays on the link between flights

    # -- the process ------------------------------------------------------------------------
    async def run(self) -> ExitCode:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.stop)
            except (NotImplementedError, RuntimeError):  # not the main thread (tests)
                pass
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self._clean_leftovers()
        LOG.info(f"serving {self.cfg.vehicle.connect} with {self.gains.name} ({self.cfg.vehicle.controller}), "
                 f"engage {self._engage}, runs in {self.runs_dir} (keep {self.cfg.runs.keep}); "
                 + (f"MQTT {self.cfg.mqtt.url} as {self.cfg.mqtt.vehicle_id}" if self.cfg.mqtt else
                    f"mission {self.mission.name!r}"))
        side = [asyncio.create_task(self._health(), name="health")]
        if self.live is not None:
            side.append(asyncio.create_task(self.live.run(), name="mqtt"))
        try:
            while not self.stopping.is_set():
                summary = await self._session()
                if self.stopping.is_set():
                    break
                if not summary.get("engaged"):
                    await self._pause(RETRY_S)
        finally:
            self.notifier.stopping("stopping: handed back")
            if self.live is not None:
                await self.live.close()
            await asyncio.wait(side, timeout=2.0)
            for t in side:
                t.cancel()
            await asyncio.gather(*side, return_exceptions=True)
            if self.view is not None:
                await asyncio.to_thread(self.view.close)
            self.notifier.close()
        LOG.info(f"stopped after {len(self.flights)} flights")
        return ExitCode.OK

    def _open_view(self) -> None:
        """The hub every flight's rows go to: flight.mcap per flight, the Foxglove server for the process."""
        if not self.cfg.runs.mcap and self.cfg.foxglove is None:
            return
        from flightctl.viewer.hub import ViewHub
        from flightctl.viewer.listen import parse_listen

        self.view = ViewHub()
        if self.cfg.foxglove is not None:
            try:
                self.view.start_server(*parse_listen(self.cfg.foxglove.listen))
            except OSError:
                self.view.close()
                self.view = None
                raise
            LOG.info(f"Foxglove: {self.view.stats['foxglove_server']['url']}")

    def stop(self) -> None:
        """SIGTERM/SIGINT: the flight on (if any) hands back, then the service exits."""
        if not self.stopping.is_set():
            LOG.info("signal: handing back and stopping")
        self.stopping.set()
        if self.app is not None:
            self.app.request_stop()

    async def _pause(self, seconds: float) -> None:
        await wait_set(self.stopping, seconds)

    async def _session(self) -> dict:
        from flightctl.runs import flight_summary
        from flightctl.runtime.app import FlightApp

        record_dir = make_run_dir(self.runs_dir, "serve")
        if record_dir is None:
            raise OSError(f"cannot make a run folder in {self.runs_dir}")
        self.sessions += 1
        app = FlightApp(self.design, self._targets(), self._options(record_dir), console=True,
                        on_engaged=lambda: self._engaged(record_dir), view=self.view)
        self.app, self.port.current = app, app.port()
        try:
            await app.run(signals=False)
        finally:
            self.app, self.port.current = None, None
        summary = flight_summary(app)
        summary.update(session=self.sessions, gains=self.gains.name, controller=self.cfg.vehicle.controller)
        if app.supervisor.engaged:
            (record_dir / "run.json").write_text(dumps(summary), encoding="utf-8")
            self.flights.append({"out": str(record_dir), "exit_status": summary["exit_status"]})
            LOG.info(f"flight {len(self.flights)} ended: {summary['exit_reason']} (run folder {record_dir})")
            for old in prune(self.runs_dir, self.cfg.runs.keep, in_use=record_dir):
                LOG.info(f"deleted the old run {old.name} (keep {self.cfg.runs.keep})")
            if summary["exit_status"] == ExitStatus.TAKEN_OVER.name and self._engage == "auto":
                self._engage = "pilot"  # taken over: never again without the pilot's new selection
                LOG.info("taken over: from now on flightctl waits for the pilot to select OFFBOARD")
        else:
            shutil.rmtree(record_dir, ignore_errors=True)  # nothing was flown: nothing to keep
            if not self.stopping.is_set():
                LOG.info(f"no flight: {summary['exit_reason']}; reconnecting")
        return summary

    def _engaged(self, record_dir: Path) -> None:
        # marks the folder as a flight at once: a kill -9 from here on leaves it, with its record, kept
        (record_dir / "run.json").write_text(json.dumps({"status": "flying", "started_unix_s": time.time()}),
                                             encoding="utf-8")

    def _clean_leftovers(self) -> None:
        """Session folders of an earlier process that never flew (killed while waiting): no run.json."""
        finished = set(finished_runs(self.runs_dir))
        for path in self.runs_dir.glob("*-serve*"):
            if path.is_dir() and path not in finished and not (path / "run.json").exists():
                shutil.rmtree(path, ignore_errors=True)

    # -- health for systemd -------------------------------------------------------------------
    async def _health(self) -> None:
        """READY once the vehicle answers; STATUS on each change; WATCHDOG while the loop ticks."""
        interval = self.notifier.ping_interval_s or 1.0
        step = min(interval, 0.5)
        last_ticks, last_ping = -1, -math.inf
        while True:
            await asyncio.sleep(step)
            app, now = self.app, self.clock()
            if app is not None and not self.ready and app.tm.heartbeat is not None:
                self.ready = True
                self.notifier.ready(self._status_text(app))
            status = self._status_text(app)
            if status != self._status:
                self._status = status
                self.notifier.status(status)
            if self.notifier.watchdog_s is None or now - last_ping < interval:
                continue
            # the control loop's own health: its ticks advance whenever the vehicle talks (a hung
            # loop stops them, and this task runs on the same event loop: a hung event loop stops it)
            ticks = app.pacer.stats.ticks if app is not None else -1
            talking = app is not None and now - app.tm.attitude_wall_s < interval
            if app is None or ticks != last_ticks or not talking:
                self.notifier.watchdog()
                last_ping = now
            last_ticks = ticks

    def _status_text(self, app) -> str:
        flights = f"{len(self.flights)} flight{'s' if len(self.flights) != 1 else ''}"
        if app is None:
            return f"between flights; {flights}"
        hb = app.tm.heartbeat
        if hb is None:
            return f"connecting to {self.cfg.vehicle.connect}; {flights}"
        state = app.supervisor.state.value
        vehicle = f"{hb.mode}, {'armed' if hb.armed else 'disarmed'}"
        return f"{state} ({vehicle}); {flights}"


def _mission(name_or_file: str):
    from flightctl.mission import MissionError, load_mission, resolve_mission

    try:
        return load_mission(resolve_mission(name_or_file))
    except MissionError as exc:
        raise ConfigError(f"[vehicle] mission: {exc}") from None


def _signing_key(path: str) -> bytes:
    from flightctl.mavlink.signing import SigningKeyError, load_key

    try:
        return load_key(path)
    except SigningKeyError as exc:
        raise ConfigError(f"[vehicle] signing_key_file: {exc}") from None
