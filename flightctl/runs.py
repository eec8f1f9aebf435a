"""One flight as a unit of work: (optionally) start the SITL, fly a mission, leave a run folder.

:func:`fly` runs the runtime once and returns the summary every caller reports (``flightctl
fly``, missions, the PX4 comparison, the benches). :func:`fly_run` adds the SITL and the run
folder: ``flight.csv`` (the flight record), ``flight.tlog`` (raw MAVLink), ``run.json`` (what
was flown, how it ended, the metrics). Missions, reports, sweeps, the demo and the PX4
comparison are all built from it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path

from flightctl.design import design
from flightctl.jsonio import dumps
from flightctl.gains import load_gains
from flightctl.leash import Leash, mission_problem
from flightctl.mission import Mission, MissionError, velocity_command_problem
from flightctl.run_metrics import flight_metrics
from flightctl.runtime.app import FlightApp, FlyOptions
from flightctl.runtime.event_loop import run_flight
from flightctl.mavlink.codec import MAV
from flightctl.runtime.flight_control import Limits

MAV_LANDED_ON_GROUND = MAV.MAV_LANDED_STATE_ON_GROUND


@dataclass(frozen=True)
class SitlSpec:
    """The in-repo SITL vehicle for a run (lockstep, as fast as the controller allows)."""

    vehicle: str | None = None  # vehicle TOML file or packaged name (default hexa960)
    payload_kg: float = 0.0  # added mass from the start; the vehicle file's 4.86 kg brings its inertia
    wind_mps: float = 0.0
    wind_from_deg: float = 0.0
    gust_mps: float = 0.0
    cg_offset_m: tuple[float, float, float] | None = None
    seed: int = 0
    faults: str | None = None  # a fault scenario file (faults/*.toml) the SITL applies

    def args(self) -> list[str]:
        a: list[str] = ["--seed", str(self.seed)]
        if self.vehicle:
            a += ["--vehicle", self.vehicle]
        if self.payload_kg:
            # the vehicle file's own payload (4.86 kg on hexa960) comes with its inertia;
            # other masses scale that payload's inertia
            a += ["--payload-at", "0"]
            if not (self.vehicle is None and abs(self.payload_kg - 4.86) < 1e-9):
                a += ["--payload-mass", f"{self.payload_kg:g}"]
        if self.wind_mps:
            a += ["--wind", f"{self.wind_mps:g}", "--wind-from", f"{self.wind_from_deg:g}"]
        if self.gust_mps:
            a += ["--gust", f"{self.gust_mps:g}"]
        if self.cg_offset_m:
            a += ["--cg-offset", ",".join(f"{v:g}" for v in self.cg_offset_m)]
        if self.faults:
            a += ["--faults", self.faults]
        return a


@dataclass
class RunSpec:
    mission: Mission
    gains: Path
    out_dir: Path
    controller: str = "rmismc"
    connect: str | None = None  # a vehicle to fly; None: start the SITL described by `sitl`
    sitl: SitlSpec | None = field(default_factory=SitlSpec)
    clock: str | None = None  # default: lockstep with our SITL, wall otherwise
    takeoff_alt_m: float | None = 5.0
    velocity_command: bool = False  # PX4's own velocity controller flies the mission
    label: str = ""
    max_tilt_rad: float | None = None  # the runtime's tilt limit; None: the gains file's [ismc] u_max_rad
    observe_s: float = 0.0  # SITL: after flightctl let go, watch the vehicle this long (s of its time) on its GCS link
    land: bool = True  # land at the end (else hand back to the autopilot's hold, airborne: the next run flies on)


def fly_run(spec: RunSpec, console=None) -> dict:
    """Fly ``spec`` and return the run summary (also written to ``out_dir/run.json``)."""
    spec.out_dir.mkdir(parents=True, exist_ok=True)
    gains = load_gains(spec.gains)
    if spec.connect is None and spec.sitl is not None:
        from sitl.runner import FLIGHT_LOCKSTEP_TIMEOUT_S, SitlProcess

        extra = spec.sitl.args()
        if spec.sitl.faults:  # when each fault started and ended, in the vehicle's time
            extra += ["--fault-log", str(spec.out_dir / "faults.jsonl")]
        with SitlProcess(speed="max", lockstep=True, gcs=spec.observe_s > 0, extra_args=extra,
                         lockstep_timeout_s=FLIGHT_LOCKSTEP_TIMEOUT_S, seed=spec.sitl.seed) as sitl:
            gcs = _ground_station(sitl) if spec.observe_s > 0 else None
            try:
                summary = _fly(spec, gains, sitl.pymavlink_url, spec.clock or "lockstep", console)
                if gcs is not None:
                    summary["after"] = watch_after(gcs, spec.observe_s)
            finally:
                if gcs is not None:
                    gcs.close()
        if spec.sitl.faults:
            summary["faults"] = fault_log(spec.out_dir / "faults.jsonl")
    elif spec.connect is not None:
        summary = _fly(spec, gains, spec.connect, spec.clock or "wall", console)
    else:
        raise ValueError("a run needs --connect URL or a SITL")
    (spec.out_dir / "run.json").write_text(dumps(summary), encoding="utf-8")
    return summary


def fly(options: FlyOptions, gains, targets, console=None, companions=()) -> dict:
    """Fly once with the runtime and return its summary (how it ended, the loop's and link's counts).

    ``companions``: callables ``(port) -> service`` run beside the flight (the MQTT service), given
    the flight's :class:`~flightctl.runtime.port.FlightPort`; their ``stats`` join the summary under
    their ``name``.
    """
    if isinstance(targets, Mission):  # (the commands refuse it in one line before they get here)
        problem = (mission_problem(targets, Leash.from_gains(gains), options.limits.max_tilt_rad)
                   or velocity_command_problem(targets, options.velocity_command))
        if problem:
            raise MissionError(problem)
    app = FlightApp(design(gains), targets, options, console=console, companions=companions)
    run_flight(app.run(), options.clock)
    return flight_summary(app)


def flight_summary(app: FlightApp) -> dict:
    """What one flight of the runtime came to (``run.json``'s core, and ``fly --json``)."""
    options, stats = app.opt, app.stats
    return {
        "exit_code": int(app.exit_code),
        "exit_status": app.exit.status.name,
        "exit_reason": app.exit_reason,
        "out": str(options.record_dir),
        "record": str(options.record_dir / "flight.csv"),
        "tlog": str(options.record_dir / "flight.tlog") if options.raw_tlog else None,
        "system_id": app.link.system_id,
        "component_id": app.link.component_id,
        "vehicle_system_id": app.tm.system_id,
        **{k: stats[k] for k in ("ticks", "sent", "overruns", "recovered_ticks", "skipped_periods",
                                 "dropped_stale_setpoints")},
        "link": vars(app.link.counters),
        "link_events": [[t, what] for t, what in app.link.events],
        "gcs_link": vars(app.gcs.counters) if app.gcs is not None else None,
        "gcs_bridge": app.bridge.stats if app.bridge is not None else None,
        "engage": options.engage,
        "engaged": app.supervisor.engaged,
        "streams": app.streams.summary(),
        "disk": dataclasses.asdict(app.disk.stats),
        "out_of_order": app.tm.out_of_order,
        "transitions": [[t, a.value, b.value] for t, a, b in app.supervisor.transitions],
        "ulog": getattr(app, "ulog_result", None),  # fly --fetch-ulog: the autopilot's log, or why not
        "mcap": str(options.record_dir / "flight.mcap") if options.mcap else None,
        "viewer": app.view.stats if app.view is not None else None,  # flight.mcap and Foxglove: rows, drops
        **{getattr(c, "name", type(c).__name__): c.stats for c in app.companions},
    }


def _fly(spec: RunSpec, gains, url: str, clock: str, console) -> dict:
    # the controller's own output limit is the vehicle's tilt limit unless the run says otherwise
    # (px4_sih_hex flies at 0.6 rad, the SITL files at 0.5)
    limits = Limits(max_tilt_rad=gains.ismc.u_max_rad if spec.max_tilt_rad is None else spec.max_tilt_rad)
    opts = FlyOptions(url=url, controller=spec.controller, takeoff_alt_m=spec.takeoff_alt_m, clock=clock,
                      record_dir=spec.out_dir, velocity_command=spec.velocity_command, limits=limits,
                      land_at_end=spec.land)
    flown = fly(opts, gains, spec.mission, console)
    summary = {
        "label": spec.label or spec.controller,
        "controller": "px4-velocity" if spec.velocity_command else spec.controller,
        "mission": spec.mission.name,
        "gains": str(spec.gains),
        "sitl": asdict(spec.sitl) if spec.connect is None and spec.sitl else None,
        "connect": url,
        "max_tilt_rad": limits.max_tilt_rad,
        **{k: flown[k] for k in ("exit_code", "exit_status", "exit_reason", "ticks", "link")},
        "metrics": flight_metrics(spec.out_dir / "flight.csv"),
    }
    return summary


def fly_command_summary(options: FlyOptions, gains_path: Path, mission: Mission | None, flown: dict) -> dict:
    """``flightctl fly``'s summary (its ``--json`` document), also written to the run folder's
    ``run.json``: the runtime's summary with what ``flightctl report`` reads of every run (label,
    controller, mission, gains, metrics), so a fly run is reported like a mission run."""
    record = options.record_dir / "flight.csv"
    controller = "px4-velocity" if options.velocity_command else options.controller
    name = mission.name if mission is not None else "live"  # fly --mqtt without --mission: live commands
    summary = {
        "label": f"{controller} {name}",
        "controller": controller,
        "mission": name,
        "gains": str(gains_path),
        "sitl": None,
        "connect": options.url,
        "max_tilt_rad": options.limits.max_tilt_rad,
        **flown,
        "metrics": flight_metrics(record) if record.exists() else {"ticks": 0, "error": "no flight record"},
    }
    (options.record_dir / "run.json").write_text(dumps(summary), encoding="utf-8")
    return summary


def _ground_station(sitl):
    from flightctl.mavlink.gcs import GroundStation

    return GroundStation(f"udpin://127.0.0.1:{sitl.gcs_client_port}", sitl.system_id)


TOUCHDOWN_DISARM_WAIT_S = 5.0  # more than PX4's COM_DISARM_LAND default (2 s)


def watch_after(gcs, seconds: float) -> dict:
    """What the vehicle did on its own after flightctl let go: ``seconds`` of its time watched on
    the GCS link (a lockstep SITL free-runs once nobody steps it). Safe means airborne in a hold,
    land or return mode, upright; or landed and disarmed; never a crash or a flyaway."""
    import math
    import time

    tm = gcs.tm
    t_start = tm.vehicle_time_s
    max_tilt = 0.0
    min_alt = max_alt = None
    wall_end = time.monotonic() + max(10.0, seconds)  # a free-running SITL is faster than real time

    def touching_down() -> bool:
        # on the ground in the landing mode, still armed: the autopilot disarms after COM_DISARM_LAND
        # (2 s on PX4); a watch that ends in that moment waits for the disarm it would miss
        return tm.landed_state == MAV_LANDED_ON_GROUND and gcs.armed and gcs.mode == "AUTO.LAND"

    while ((tm.vehicle_time_s - t_start < seconds
            or (touching_down() and tm.vehicle_time_s - t_start < seconds + TOUCHDOWN_DISARM_WAIT_S))
           and time.monotonic() < wall_end + TOUCHDOWN_DISARM_WAIT_S):
        if tm.attitude is not None:
            max_tilt = max(max_tilt, math.hypot(tm.attitude.roll_rad, tm.attitude.pitch_rad))
        if tm.position is not None:
            alt = -tm.position.z_m
            min_alt = alt if min_alt is None else min(min_alt, alt)
            max_alt = alt if max_alt is None else max(max_alt, alt)
        time.sleep(0.01)
    landed = tm.landed_state == MAV_LANDED_ON_GROUND
    airborne_hold = gcs.armed and not landed and gcs.mode in ("AUTO.LOITER", "AUTO.LAND", "AUTO.RTL", "POSCTL")
    upright = max_tilt < 1.0
    safe = upright and ((landed and not gcs.armed) or airborne_hold)
    return {"watched_s": tm.vehicle_time_s - t_start, "mode": gcs.mode, "armed": gcs.armed, "landed": landed,
            "max_tilt_rad": max_tilt, "min_alt_m": min_alt, "max_alt_m": max_alt, "safe": safe}


def fault_log(path: Path) -> list[dict]:
    """The SITL's fault log (JSON lines: kind, index, event start|end, t_s in the vehicle's time)."""
    import json

    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
