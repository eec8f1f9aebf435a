"""flightctl as a companion service: a flight's MQTT side wired to its runtime (docs/mqtt.md).

:class:`CommandHandler` turns a command payload into an ack: the pure checker decides
(:mod:`flightctl.service.commands`), and only an accepted command reaches the flight (the live
targets, the control loop's law, or the supervisor for an abort before the take-over).
:func:`telemetry` is the snapshot the MQTT task publishes; :class:`LiveService` is what the
runtime runs beside the control loop.
"""

from __future__ import annotations

import math
import time

from flightctl import __version__
from flightctl.exits import Exit, ExitStatus
from flightctl.runtime.supervisor import State
from flightctl.service.commands import Command, CommandChecker, FlightView, ack
from flightctl.service.mqtt import MqttService

HOVER_SPEED_MPS = 0.3  # "hovering": the target is zero and the vehicle this calm


class CommandHandler:
    def __init__(self, app, checker: CommandChecker):
        self.app = app
        self.checker = checker
        # a `controller` command builds the new law inside a tick: import the baselines (filterpy,
        # scipy.stats: over a second) now, before the flight, not then (it would stall the loop)
        import flightctl.control.kalman  # noqa: F401
        from flightctl.control.base import make_controller  # noqa: F401

    def view(self) -> FlightView:
        app = self.app
        p, now = app.tm.position, app.now()
        calm = p is not None and math.hypot(p.vn_mps, p.ve_mps) < HOVER_SPEED_MPS
        controller = app.loop.fc.kind if app.loop.fc is not None else app.opt.controller
        return FlightView(state=app.supervisor.state.value, hovering=calm and app.targets.hovering_target(now),
                          controller=controller)

    def __call__(self, payload: bytes) -> dict:
        result = self.checker.check(payload, time.time(), time.monotonic(), self.view())
        if isinstance(result, Command):
            self.apply(result)
        return ack(result, time.time())

    def apply(self, cmd: Command) -> None:
        app = self.app
        if cmd.command == "controller":
            app.loop.requested_controller = cmd.controller
        elif cmd.command == "abort" and app.supervisor.state is not State.MISSION:
            app.supervisor.end(Exit(ExitStatus.ABORT_COMMANDED))  # before the take-over: the flight just ends
        else:
            app.targets.apply(cmd, app.now())


def telemetry(app, vehicle_id: str, seq: int, mqtt_stats: dict, checker: CommandChecker) -> dict:
    """One telemetry message: the vehicle, the target, the loop's health (never the law's internals)."""
    tm, out = app.tm, app.loop.last_output
    p = tm.position
    lateness = sorted(abs(x) for x in list(app.pacer.stats.lateness_s)[-500:])
    doc = {
        "vehicle_id": vehicle_id, "seq": seq, "t_unix_s": time.time(), "t_s": app.now(),
        "state": app.supervisor.state.value, "mode": app.offboard.mode(),
        "armed": bool(tm.heartbeat and tm.heartbeat.armed),
        "controller": app.loop.fc.kind if app.loop.fc is not None else app.opt.controller,
        "vn_mps": p.vn_mps if p else None, "ve_mps": p.ve_mps if p else None, "z_m": p.z_m if p else None,
        "target_vn_mps": None, "target_ve_mps": None,
        "tilt_rad": math.hypot(tm.attitude.roll_rad, tm.attitude.pitch_rad) if tm.attitude else None,
        "loop": {"ticks": app.pacer.stats.ticks, "overruns": app.pacer.stats.overruns,
                 "lateness_p99_ms": 1e3 * lateness[int(0.99 * (len(lateness) - 1))] if lateness else None},
        "mqtt": {"telemetry_dropped": mqtt_stats["telemetry_dropped"], "commands": mqtt_stats["commands"],
                 "refused": checker.stats.get("refused", 0), "reconnects": mqtt_stats["reconnects"]},
    }
    inp = app.loop.last_input
    if out is not None and inp is not None:
        doc["target_vn_mps"], doc["target_ve_mps"] = inp.target_vn_mps, inp.target_ve_mps
    return doc


class LiveService:
    """The MQTT task of a flight: ``run()`` beside the control loop, ``close()`` at its end."""

    name = "mqtt"

    def __init__(self, app, url, vehicle_id: str, checker: CommandChecker, gains_name: str,
                 telemetry_hz: float = 10.0, tls_ca: str | None = None):
        self.handler = CommandHandler(app, checker)
        self._seq = 0
        status = {"vehicle_id": vehicle_id, "version": __version__, "controller": app.opt.controller,
                  "gains": gains_name}
        self.mqtt = MqttService(url, vehicle_id, status, self._snapshot, self.handler, telemetry_hz, tls_ca,
                                say=app.say)
        self.app, self.vehicle_id, self.checker = app, vehicle_id, checker

    def _snapshot(self) -> dict:
        self._seq += 1
        return telemetry(self.app, self.vehicle_id, self._seq, self.mqtt.stats, self.checker)

    async def run(self) -> None:
        await self.mqtt.run()

    async def close(self) -> None:
        await self.mqtt.close()

    @property
    def stats(self) -> dict:
        return {**self.mqtt.stats, "checker": dict(self.checker.stats)}
