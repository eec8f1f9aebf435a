"""``flightctl fly``: the 50 Hz offboard runtime, wired from its parts.

    link -> TelemetryReader -> Telemetry          (flightctl/mavlink/telemetry.py)
    pacer (wall | vehicle | lockstep) -> ControlLoop.tick -> setpoint, record row
    Supervisor: the flight's state (connect ... hand back); failsafe monitors end it
    Offboard: commands, modes, arming (flightctl/mavlink/offboard.py)
    optional: a ground station on the same link (everything forwarded both ways)

Signals become an event; shutdown hands control back to the autopilot, flushes the record and
exits. A crash in any task ends the flight the safe way (the autopilot's hold) with
ExitCode.INTERNAL_ERROR, and its traceback goes to stderr and to ``error.log`` in the run folder.
"""

from __future__ import annotations

import asyncio
import os
import signal
import time
import traceback
from typing import Callable

from flightctl.exits import Exit, ExitCode, ExitStatus
from flightctl.mavlink import codec
from flightctl.mavlink.link import MavlinkLink
from flightctl.mavlink.offboard import Offboard
from flightctl.mission import Mission
from flightctl.runtime.control_loop import ControlLoop
from flightctl.runtime.options import FlyOptions
from flightctl.runtime.pacing import Tick, make_pacer
from flightctl.runtime.record import FlightRecord
from flightctl.runtime.supervisor import Supervisor
from flightctl.runtime.targets import MissionTargets
from flightctl.mavlink.telemetry import Telemetry, TelemetryReader
from flightctl.runtime.vehicle_setup import VehicleSetup

__all__ = ["FlightApp", "FlyOptions"]
GCS_LINK_ID = 1  # signature link id of the ground-station link (the vehicle link is 0)


class FlightApp:
    def __init__(self, design, targets, options: FlyOptions, clock: Callable[[], float] = time.monotonic,
                 console=None):
        opt = self.opt = options
        self.console = console
        self.clock = clock
        self.targets = MissionTargets(targets) if isinstance(targets, Mission) else targets
        self.tm = Telemetry()
        options.record_dir.mkdir(parents=True, exist_ok=True)
        self.record_dir = options.record_dir
        self.record = FlightRecord(options.record_dir / "flight.csv")
        self.link = MavlinkLink(opt.url, self._from_vehicle, tlog=opt.record_dir / "flight.tlog" if opt.raw_tlog else None,
                                clock=clock, system_id=opt.system_id, component_id=opt.component_id, baud=opt.baud,
                                signing_key=opt.signing_key)
        self.gcs = None if opt.gcs_url is None else MavlinkLink(
            opt.gcs_url, self._from_gcs, clock=clock, system_id=opt.system_id, component_id=opt.component_id,
            signing_key=opt.signing_key, link_id=GCS_LINK_ID)
        self.reader = TelemetryReader(self.tm, lambda: (self.link.system_id, self.link.component_id),
                                      opt.target_system, on_vehicle=self._found_vehicle)
        self.offboard = Offboard(self.link.send, self.tm, lambda: self.tm.system_id or 1, clock, self.say)
        self.stop = asyncio.Event()
        self.supervisor = Supervisor(opt, self.tm, self.offboard, self.targets, self.stop, self.now, clock, self.say,
                                     None, lambda: self.loop.stats["sent"])
        self.pacer = make_pacer(opt.clock, design.dt_s, self.tm, lambda: self.supervisor.streaming, opt.stale_wall,
                                clock, opt.precise_wait_s)
        self.reader.on_attitude = getattr(self.pacer, "on_attitude", None)
        self.reader.on_batch = getattr(self.pacer, "on_batch", None)
        self.loop = ControlLoop(opt, self.tm, self.supervisor, self.targets, self.link.send, self.offboard.mode,
                                lambda: self.tm.system_id or 1, self.record, self.now, clock,
                                lambda: self.pacer.stats.overruns, lambda: self.pacer.stats.skipped_periods, self.say)
        self.supervisor.setup = VehicleSetup(opt, design, self.tm, self.link, self._set_flight_control, clock, self.say)
        # services beside the flight (MQTT): objects with async run() and async close(), added by the caller
        self.companions: list = []

    # -- plumbing ---------------------------------------------------------------------------
    def now(self) -> float:
        """Mission/state time: the vehicle's clock when we pace on it, else monotonic."""
        return self.tm.vehicle_time_s if self.opt.clock != "wall" else self.clock()

    def say(self, text: str) -> None:
        if self.console is not None:
            self.console.print(f"[bold cyan]flightctl[/bold cyan] {text}")

    def _found_vehicle(self, system_id: int) -> None:
        self.link.follow_vehicle(system_id)
        if self.gcs is not None:
            self.gcs.follow_vehicle(system_id)

    def _set_flight_control(self, fc) -> None:
        self.loop.fc = fc

    def _from_vehicle(self, msg, arrival_s: float) -> None:
        self.reader.on_message(msg, arrival_s)
        if self.gcs is not None:
            self.gcs.send_raw(msg.get_msgbuf())  # the ground station sees the vehicle as if directly

    def _from_gcs(self, msg, arrival_s: float) -> None:
        self.link.send_raw(msg.get_msgbuf())  # its commands (a mode change) reach the vehicle as sent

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
                "skipped_periods": p.skipped_periods,
                "lateness_s": p.lateness_s, **self.loop.stats}

    # -- tasks ------------------------------------------------------------------------------
    async def _control(self) -> None:
        async for tick in self.pacer:
            self.loop.tick(tick)

    async def _housekeeping(self) -> None:
        while True:
            self.link.send(codec.heartbeat())
            if self.gcs is not None:
                self.gcs.send(codec.heartbeat())
            self.link.flush_log()
            if self.console is not None and self.opt.live:
                self._live()
            await asyncio.sleep(1.0)

    def _live(self) -> None:
        out, tm = self.loop.last_output, self.tm
        if out is None or tm.position is None:
            return
        lat = list(self.pacer.stats.lateness_s)[-50:]
        jitter = (max(lat) - min(lat)) * 1000 if lat else 0.0
        tilt = (out.roll_sp_rad ** 2 + out.pitch_sp_rad ** 2) ** 0.5
        self.console.print(f"{self.supervisor.state.value:>14} {self.offboard.mode():<12} "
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
            with open(self.record_dir / "error.log", "a", encoding="utf-8") as log:
                log.write(f"task {name}:\n{traceback.format_exc()}\n")
            if self.console is not None:
                self.console.print(f"[bold red]flightctl[/bold red] task {name} crashed: {exc!r}")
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

    async def run(self) -> ExitCode:
        self._set_realtime()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.supervisor.on_signal)
            except (NotImplementedError, RuntimeError):  # not the main thread (tests)
                pass
        await self.link.open()
        if self.gcs is not None:
            await self.gcs.open()
        tasks = [asyncio.create_task(self._guarded("control", self._control()), name="control"),
                 asyncio.create_task(self._guarded("housekeeping", self._housekeeping()), name="housekeeping")]
        services = [asyncio.create_task(self._guarded(type(c).__name__, c.run())) for c in self.companions]
        try:
            await self._guarded("supervisor", self.supervisor.fly())
            await self._guarded("hand-back", self.supervisor.finish())  # after a crash of the flight itself
        finally:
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
            self.link.close()
            if self.gcs is not None:
                self.gcs.close()
        return self.exit_code

    def request_stop(self) -> None:
        self.supervisor.on_signal()
