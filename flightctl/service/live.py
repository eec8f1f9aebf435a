"""flightctl as a companion service: a flight's MQTT side wired to its flight (docs/mqtt.md).

The service sees the flight only through a :class:`~flightctl.runtime.port.FlightPort`: it reads
snapshots and makes requests, never the runtime's parts. :class:`CommandHandler` turns a command
payload into an ack: the pure checker decides (:mod:`flightctl.service.commands`) on a
:class:`FlightView` built from the snapshot, and only an accepted command reaches the flight
(``port.request_controller`` for a control-law switch, ``port.apply_command`` for the rest: the
runtime decides what, say, an abort before the take-over means). :func:`telemetry` builds the
message the MQTT task publishes from a snapshot; :class:`LiveService` is what the runtime runs
beside the control loop.
"""

from __future__ import annotations

import time
from typing import Any

from flightctl import __version__
from flightctl.runtime.port import FlightPort, FlightSnapshot
from flightctl.service.commands import Command, CommandChecker, FlightView, ack
from flightctl.service.mqtt import MqttService, MqttUrl, topic

UNAUTHENTICATED_WARNING = ("MQTT commands are unauthenticated: anyone who can publish to {topic} can command "
                           "this vehicle (use --command-key)")


def flight_view(snap: FlightSnapshot) -> FlightView:
    """What the checker needs of the flight, from one snapshot."""
    return FlightView(state=snap.state, hovering=snap.hovering, controller=snap.controller,
                      offset_ne_m=snap.offset_ne_m)


class CommandHandler:
    """``handler(payload) -> ack``: check one command against the flight now, apply it if accepted."""

    def __init__(self, port: FlightPort, checker: CommandChecker):
        self.port = port
        self.checker = checker
        # a `controller` command has the runtime build the new law at a tick: import the baselines
        # (filterpy, scipy.stats: over a second) now, before the flight, not then (it would stall the loop)
        import flightctl.control.kalman  # noqa: F401
        from flightctl.control.base import make_controller  # noqa: F401

    def view(self) -> FlightView:
        return flight_view(self.port.snapshot())

    def __call__(self, payload: bytes) -> dict:
        result = self.checker.check(payload, time.time(), time.monotonic(), self.view())
        if isinstance(result, Command):
            self.apply(result)
        return ack(result, time.time())

    def apply(self, cmd: Command) -> None:
        if cmd.command == "controller":
            self.port.request_controller(cmd.controller)
        else:
            self.port.apply_command(cmd)


def telemetry(snap: FlightSnapshot, vehicle_id: str, seq: int, mqtt_stats: dict, checker: CommandChecker,
              now_unix_s: float) -> dict:
    """One telemetry message: the vehicle, the target, the loop's health (never the law's internals).

    Non-finite numbers become null when the MQTT side serialises it (:func:`flightctl.jsonio.dumps`).
    """
    return {
        "vehicle_id": vehicle_id, "seq": seq, "t_unix_s": now_unix_s, "t_s": snap.t_s,
        "state": snap.state, "mode": snap.mode, "armed": bool(snap.armed), "controller": snap.controller,
        "vn_mps": snap.vn_mps, "ve_mps": snap.ve_mps, "z_m": snap.z_m,
        "target_vn_mps": snap.target_vn_mps, "target_ve_mps": snap.target_ve_mps,
        "tilt_rad": snap.tilt_rad,
        "loop": {"ticks": snap.loop_ticks, "overruns": snap.loop_overruns, "lateness_p99_ms": snap.lateness_p99_ms},
        "mqtt": {"telemetry_dropped": mqtt_stats["telemetry_dropped"], "commands": mqtt_stats["commands"],
                 "commands_dropped": mqtt_stats["commands_dropped"], "refused": checker.stats.get("refused", 0), "reconnects": mqtt_stats["reconnects"]},
    }


class LiveService:
    """The MQTT task of a flight: ``run()`` beside the control loop, ``close()`` at its end."""

    name = "mqtt"

    def __init__(self, port: FlightPort, url: MqttUrl, vehicle_id: str, checker: CommandChecker, gains_name: str,
                 telemetry_hz: float = 10.0, tls_ca: str | None = None):
        if checker.vehicle_id != vehicle_id:  # a wiring bug: the checker would guard another vehicle
            raise ValueError(f"the command checker is for vehicle {checker.vehicle_id!r}, not {vehicle_id!r}")
        self.port, self.vehicle_id, self.checker, self.gains_name = port, vehicle_id, checker, gains_name
        self.handler = CommandHandler(port, checker)
        self._seq = 0
        self._warned = False
        self.mqtt = MqttService(url, vehicle_id, self.status, self._snapshot, self.handler, telemetry_hz, tls_ca,
                                say=port.say)

    def status(self) -> dict[str, Any]:
        """The retained status (without ``online`` and ``t_unix_s``, which the MQTT side adds at each connect)."""
        commands = "authenticated" if self.checker.authenticated else "unauthenticated"
        return {"vehicle_id": self.vehicle_id, "version": __version__, "controller": self.port.snapshot().controller,
                "gains": self.gains_name, "commands": commands}

    def _snapshot(self) -> dict:
        self._seq += 1
        return telemetry(self.port.snapshot(), self.vehicle_id, self._seq, self.mqtt.stats, self.checker, time.time())

    async def run(self) -> None:
        if not self.checker.authenticated and not self._warned:
            self._warned = True  # once per flight, however often the broker reconnects
            self.port.say(UNAUTHENTICATED_WARNING.format(topic=topic(self.vehicle_id, "cmd")))
        await self.mqtt.run()

    async def close(self) -> None:
        await self.mqtt.close()

    @property
    def stats(self) -> dict:
        return {**self.mqtt.stats, "checker": dict(self.checker.stats)}
