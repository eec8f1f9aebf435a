"""``flightctl fly``: the 50 Hz offboard runtime, wired from its parts in dependency order.

    link -> TelemetryReader -> Telemetry          (flightctl/mavlink/telemetry.py)
    pacer (wall | vehicle | lockstep) -> ControlLoop.tick -> Supervisor.review -> setpoint, record row
    Supervisor: the flight's state (connect ... hand back), engagement, failsafes
    Offboard: commands, modes, arming (flightctl/mavlink/offboard.py)
    StreamRates: the vehicle's streams, asked for at connect and put back at exit
    optional: a ground station on the same link (GcsBridge: it may change the mode, not steer)
    services beside the flight (MQTT) see it through a FlightPort (flightctl/runtime/port.py)
    the operator's view: each record row also to a ViewHub thread (flightctl/viewer/hub.py), which
    writes flight.mcap and feeds a Foxglove WebSocket server (fly --foxglove; serve keeps one)

Signals become an event; shutdown hands control back to the autopilot, puts the vehicle's
streams back, flushes the record and exits. A crash in any task ends the flight the safe way
(the autopilot's hold) with ExitCode.INTERNAL_ERROR, and its traceback goes to stderr and to
``error.log`` in the run folder.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import time
import traceback
from typing import Callable

from flightctl import eventlog
from flightctl.disk import DiskWriter
from flightctl.exits import Exit, ExitCode, ExitStatus
from flightctl.flight_clock import LockstepClock, flight_clock
from flightctl.leash import Leash
from flightctl.mavlink import codec
from flightctl.mavlink.link import MavlinkLink
from flightctl.mavlink.offboard import Offboard
from flightctl.mavlink.telemetry import Telemetry, TelemetryReader
from flightctl.mission import Mission
from flightctl.runtime.control_loop import ControlLoop
from flightctl.runtime.gcs_bridge import GcsBridge
from flightctl.runtime.options import FlyOptions
from flightctl.runtime.pacing import Tick, make_pacer
from flightctl.runtime.port import HOVER_SPEED_MPS, FlightSnapshot
from flightctl.runtime.record import FlightRecord
from flightctl.runtime.streams import StreamRates
from flightctl.runtime.supervisor import SetpointCount, State, Supervisor
from flightctl.runtime.targets import MissionTargets
from flightctl.runtime.vehicle_setup import VehicleSetup, flight_control
from flightctl.runtime.vehicle_text import VehicleMessages

__all__ = ["FlightApp", "FlyOptions"]
LOG = eventlog.get("flight")
GCS_LINK_ID = 1  # signature link id of the ground-station link (the vehicle link is 0)


class FlightApp:
    def __init__(self, design, targets, options: FlyOptions, clock: Callable[[], float] = time.monotonic,
                 console=None, on_engaged: Callable[[], None] | None = None, companions=(), view=None):
        opt = self.opt = options
        self.console = console
        self.clock = clock
        self.targets = MissionTargets(targets) if isinstance(targets, Mission) else targets
        self.leash = Leash.from_gains(design.gains)
        options.record_dir.mkdir(parents=True, exist_ok=True)
        self.record_dir = options.record_dir
        self.tm = Telemetry()
        # every file of the run folder through one writer thread: nothing slow on the 50 Hz path
        self.disk = DiskWriter()
        # the operator's view (flight.mcap, Foxglove) on its own thread: ``view`` a hub that outlives the
        # flight (serve's, with its server), else one of this flight's own when anything is to be shown
        self.view, self._own_view = view, False
        if view is None and (opt.mcap or opt.foxglove is not None):
            from flightctl.viewer.hub import ViewHub

            # in lockstep the tick publishes its row itself (the vehicle waits for us; a thread costs more)
            self.view, self._own_view = ViewHub(inline=opt.clock == "lockstep"), True
            if opt.foxglove is not None:
                try:
                    self.view.start_server(*opt.foxglove)
                except OSError:
                    self.view.close()
                    raise
        if self.view is not None and opt.mcap:
            self.view.open_record(opt.record_dir / "flight.mcap")
        self.record = FlightRecord(opt.record_dir / "flight.csv", writer=self.disk, view=self.view)
        self.errors = self.disk.open(opt.record_dir / "error.log", lazy=True)  # created on the first traceback
        tlog = self.disk.open(opt.record_dir / "flight.tlog") if opt.raw_tlog else None
        # the links get their consumers when opened (run): those are built after them, and write to them
        self.link = MavlinkLink(opt.url, tlog=tlog, clock=clock, system_id=opt.system_id,
                                component_id=opt.component_id, baud=opt.baud, signing_key=opt.signing_key,
                                flow_control=opt.flow_control, wait_for_device=opt.wait_for_device)
        # the set-up's and the hand-back's waits: in lockstep on the vehicle's clock, batch by batch
        self.flight_clock = flight_clock(opt.clock, lambda: self.tm.vehicle_time_s, clock)
        self._last_batch_s = -1.0
        self.offboard = Offboard(self.link.send, self.tm, self._vehicle_system, clock, self.say, self.flight_clock)
        self.streams = StreamRates(self.offboard)
        self.fc = flight_control(opt, design)
        self.setup = VehicleSetup(opt, design, self.tm, self.link, self.offboard, self.streams, self.fc, clock, self.say)
        self.sent = SetpointCount()
        self.supervisor = supervisor = Supervisor(opt, self.tm, self.offboard, self.targets, self.setup, self.leash,
                                                  self.sent, self.now, self.flight_clock, self.say, on_engaged)
        self.pacer = make_pacer(opt.clock, design.dt_s, self.tm, lambda: supervisor.streaming, opt.stale_wall,
                                clock, opt.precise_wait_s)
        self.loop = loop = ControlLoop(opt, self.tm, supervisor, self.targets, self.fc, self.link.send,
                                       self.offboard.mode, self._vehicle_system, self.record, self.now, clock,
                                       self.pacer.stats, self.sent, self.say)
        self.gcs = self.bridge = None
        if opt.gcs_url is not None:
            self.bridge = GcsBridge(self.link.send_raw, lambda: loop.sending)
            self.gcs = MavlinkLink(opt.gcs_url, clock=clock, system_id=opt.system_id, component_id=opt.component_id,
                                   signing_key=opt.signing_key, link_id=GCS_LINK_ID, reply_to="any")
        self.reader = TelemetryReader(self.tm, self._us, opt.target_system, on_vehicle=self._found_vehicle,
                                      on_attitude=getattr(self.pacer, "on_attitude", None),
                                      on_batch=self._on_batch, on_timesync=loop.on_timesync,
                                      on_text=VehicleMessages(self.say).on_text)
        # services beside the flight (MQTT), built last, on the flight's port: ``make(port)`` gives an
        # object with async run() and async close()
        self.companions = [make(self.port()) for make in companions]

    # -- plumbing ---------------------------------------------------------------------------
    def now(self) -> float:
        """Mission/state time: the vehicle's clock when we pace on it, else monotonic."""
        return self.tm.vehicle_time_s if self.opt.clock != "wall" else self.clock()

    def say(self, text: str, level: int = logging.INFO) -> None:
        """An event of the flight for its operator (flightctl/eventlog.py); silent without a console."""
        if self.console is not None:
            LOG.log(level, text)

    def _vehicle_system(self) -> int:
        return self.tm.system_id or 1

    def _us(self) -> tuple[int, int]:
        return self.link.system_id, self.link.component_id

    def _on_batch(self, time_boot_s: float, arrival_s: float) -> None:
        """A lockstep batch ended: the waits of the flight see it first, then its tick answers it."""
        if isinstance(self.flight_clock, LockstepClock) and time_boot_s > self._last_batch_s:
            self._last_batch_s = time_boot_s  # (a terminator repeated while the SITL waits is no new batch)
            self.flight_clock.on_batch()
        on_batch = getattr(self.pacer, "on_batch", None)
        if on_batch is not None:
            on_batch(time_boot_s, arrival_s)

    def _found_vehicle(self, system_id: int) -> None:
        self.link.follow_vehicle(system_id)
        if self.gcs is not None:
            self.gcs.follow_vehicle(system_id)

    def _from_vehicle(self, msg, arrival_s: float) -> None:
        self.reader.on_message(msg, arrival_s)
        if self.gcs is not None:
            self.gcs.send_raw(msg.get_msgbuf())  # the ground station sees the vehicle as if directly

    def _consumer_error(self, exc: BaseException, msg) -> None:
        """A bug of ours in a message consumer: its traceback to error.log; past a few, the flight ends."""
        self.errors.write_text(f"consumer of {msg.get_type()}:\n{''.join(traceback.format_exception(exc))}\n")
        errors = self.link.counters.consumer_errors + (self.gcs.counters.consumer_errors if self.gcs else 0)
        if errors > self.opt.consumer_error_limit:
            self.supervisor.end(Exit(ExitStatus.INTERNAL_ERROR, f"internal error: {errors} exceptions in message "
                                     f"consumers (the last: {exc.__class__.__name__} on {msg.get_type()}, error.log)"))

    def port(self) -> "AppPort":
        """The narrow interface for services beside the flight (flightctl/runtime/port.py)."""
        return AppPort(self)

    # -- what the flight came to ------------------------------------------------------------
    @property
    def exit(self) -> Exit:
        return self.supervisor.exit or Exit(ExitStatus.NOT_FLOWN)

    @property
    def exit_code(self) -> ExitCode:
        return self.exit.code

    @property
    def exit_reason(self) -> str:
        return self.exit.reason

    @property
    def stats(self) -> dict:
        p = self.pacer.stats
        return {"ticks": p.ticks, "overruns": p.overruns, "recovered_ticks": p.recovered_ticks,
                "skipped_periods": p.skipped_periods, "lateness_s": p.lateness_s, "sent": self.sent.sent,
                "dropped_stale_setpoints": self.sent.dropped_stale, "stale_events": self.supervisor.stale_events}

    # -- tasks ------------------------------------------------------------------------------
    async def _control(self) -> None:
        async for tick in self.pacer:
            self.loop.tick(tick)

    async def _housekeeping(self) -> None:
        while True:
            self.link.send(codec.heartbeat())
            if self.gcs is not None:
                self.gcs.send(codec.heartbeat())
            if self.console is not None and self.opt.live:
                self._live()
            await self.flight_clock.sleep(1.0)

    def _live(self) -> None:
        out, tm = self.loop.last_output, self.tm
        if out is None or tm.position is None:
            return
        lat = list(self.pacer.stats.lateness_s)[-50:]
        jitter = (max(lat) - min(lat)) * 1000 if lat else 0.0
        tilt = (out.roll_sp_rad ** 2 + out.pitch_sp_rad ** 2) ** 0.5
        LOG.info(f"{self.supervisor.state.value:>14} {self.offboard.mode():<12} "
                 f"v_fwd {out.v_fwd_mps:+6.2f}/{out.target_fwd_mps:+6.2f} "
                 f"v_right {out.v_right_mps:+6.2f}/{out.target_right_mps:+6.2f} m/s "
                 f"tilt {tilt * 57.2958:5.1f} deg alt {-tm.position.z_m:5.1f} m jitter {jitter:.2f} ms")

    async def _guarded(self, name: str, coro) -> None:
        """Run a task; if it crashes, log it and end the flight the safe way (never silently)."""
        try:
            await coro
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.errors.write_text(f"task {name}:\n{traceback.format_exc()}\n")
            self.say(f"task {name} crashed: {exc!r} (traceback in error.log)", logging.ERROR)
            self.supervisor.end(Exit(ExitStatus.INTERNAL_ERROR, f"internal error in {name} ({exc.__class__.__name__}: "
                                                               f"{exc}): handed back to the autopilot's hold"))

    def _set_realtime(self) -> None:
        """SCHED_FIFO like a flight-control thread, when asked and allowed; a note otherwise."""
        if self.opt.realtime_priority <= 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.opt.realtime_priority))
            self.say(f"real-time scheduling: SCHED_FIFO priority {self.opt.realtime_priority}")
        except (AttributeError, PermissionError, OSError) as exc:
            self.say(f"real-time scheduling not available ({exc.__class__.__name__}); running at normal priority")

    async def run(self, signals: bool = True) -> ExitCode:
        """Fly once; ``signals``: SIGINT/SIGTERM stop this flight (a service handles them itself)."""
        self._set_realtime()
        if self._own_view and self.view.server is not None:
            self.say(f"Foxglove: {self.view.stats['foxglove_server']['url']} (open it in the Foxglove app; "
                     "layout docs/foxglove-layout.json)")
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM) if signals else ():
            try:
                loop.add_signal_handler(sig, self.supervisor.on_signal)
            except (NotImplementedError, RuntimeError):  # not the main thread (tests)
                pass
        await self.link.open(self._from_vehicle, self._consumer_error)
        if self.gcs is not None:
            await self.gcs.open(self.bridge.from_gcs, self._consumer_error)
        tasks = [asyncio.create_task(self._guarded("control", self._control()), name="control"),
                 asyncio.create_task(self._guarded("housekeeping", self._housekeeping()), name="housekeeping")]
        services = [asyncio.create_task(self._guarded(type(c).__name__, c.run())) for c in self.companions]
        try:
            await self._guarded("supervisor", self.supervisor.fly())
            await self._guarded("hand-back", self.supervisor.finish())  # after a crash of the flight itself
            if self.opt.fetch_ulog:  # the autopilot's log of the flight, or why not: a note, it never raises
                from flightctl.mavlink.logs import fetch_flight_ulog

                self.ulog_result = await fetch_flight_ulog(self.link.send, self.tm, self.reader, self.offboard,
                                                           self.record_dir / "autopilot.ulg", self.say)
        finally:
            # leave the link as found: every stream rate flightctl changed back to its default
            await self._guarded("stream restore", self.streams.restore())
            for c in self.companions:  # a last word (MQTT: the retained "offline"), briefly
                await c.close()
            if services:
                await asyncio.wait(services, timeout=2.0)
            tasks += services
            self.pacer.stop()
            now = self.clock()
            self.loop.tick(Tick(now, now, now))  # the record ends with the final state, whatever the pacing
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self.record.close()
            if self.opt.last_heartbeat_poweroff:  # the last word: flightctl is going away
                self.link.send(codec.heartbeat(codec.MAV.MAV_STATE_POWEROFF))
            self.link.close()
            if self.gcs is not None:
                self.gcs.close()
            # last: every row, frame and traceback written and synced (off the event loop's thread)
            await asyncio.to_thread(self.disk.close)
            if self.view is not None:  # flight.mcap finished (summary, footer); a flight's own server stops
                await asyncio.to_thread(self._close_view)
        return self.exit_code

    def _close_view(self) -> None:
        if self.opt.mcap:
            self.view.close_record()
        if self._own_view:
            self.view.close()

    def request_stop(self) -> None:
        self.supervisor.on_signal()


class AppPort:
    """The :class:`~flightctl.runtime.port.FlightPort` of a running :class:`FlightApp`."""

    def __init__(self, app: FlightApp):
        self._app = app

    def snapshot(self) -> FlightSnapshot:
        app = self._app
        tm, sup, loop, stats = app.tm, app.supervisor, app.loop, app.pacer.stats
        p, a, inp = tm.position, tm.attitude, loop.last_input
        lateness = sorted(abs(x) for x in list(stats.lateness_s)[-500:])
        now = app.now()
        calm = p is not None and (p.vn_mps ** 2 + p.ve_mps ** 2) ** 0.5 < HOVER_SPEED_MPS
        hovering_target = getattr(app.targets, "hovering_target", lambda now_s: True)(now)
        ep = sup.engage_point_ne_m
        targeted = inp is not None and sup.state is State.MISSION
        return FlightSnapshot(
            t_s=now, state=sup.state.value, mode=app.offboard.mode(), armed=bool(tm.armed), engage=app.opt.engage,
            controller=loop.fc.kind, vn_mps=p.vn_mps if p else None, ve_mps=p.ve_mps if p else None,
            z_m=p.z_m if p else None, target_vn_mps=inp.target_vn_mps if targeted else None,
            target_ve_mps=inp.target_ve_mps if targeted else None,
            tilt_rad=(a.roll_rad ** 2 + a.pitch_rad ** 2) ** 0.5 if a else None,
            hovering=calm and hovering_target,
            offset_ne_m=(p.x_m - ep[0], p.y_m - ep[1]) if (p is not None and ep is not None) else None,
            loop_ticks=stats.ticks, loop_overruns=stats.overruns,
            lateness_p99_ms=1e3 * lateness[int(0.99 * (len(lateness) - 1))] if lateness else None)

    def request_controller(self, name: str) -> None:
        self._app.loop.request_controller(name)

    def apply_command(self, cmd) -> None:
        app = self._app
        if cmd.command == "abort" and app.supervisor.state is not State.MISSION:
            app.supervisor.end(Exit(ExitStatus.ABORT_COMMANDED))  # before the take-over: the flight just ends
        else:
            app.targets.apply(cmd, app.now())

    def say(self, text: str) -> None:
        self._app.say(text)
