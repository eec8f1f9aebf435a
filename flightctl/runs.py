"""One flight as a unit of work: (optionally) start the SITL, fly a mission, leave a run folder.

:func:`fly` runs the runtime once and returns the summary every caller reports (``flightctl
fly``, missions, the PX4 comparison, the benches). :func:`fly_run` adds the SITL and the run
folder: ``flight.csv`` (the flight record), ``flight.tlog`` (raw MAVLink), ``run.json`` (what
was flown, how it ended, the metrics). Missions, reports, sweeps, the demo and the PX4
comparison are all built from it.
"""

from __future__ import annotations

import asyncio
from dataclasses import asdict, dataclass, field
from pathlib import Path

from flightctl.design import design
from flightctl.jsonio import dumps
from flightctl.gains import load_gains
from flightctl.mission import Mission
from flightctl.run_metrics import flight_metrics
from flightctl.runtime.app import FlightApp, FlyOptions
from flightctl.runtime.flight_control import Limits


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
    max_tilt_rad: float | None = None  # the runtime's tilt limit (default: Limits'); PX4 flights use u_max_rad


def fly_run(spec: RunSpec, console=None) -> dict:
    """Fly ``spec`` and return the run summary (also written to ``out_dir/run.json``)."""
    spec.out_dir.mkdir(parents=True, exist_ok=True)
    gains = load_gains(spec.gains)
    if spec.connect is None and spec.sitl is not None:
        from sitl.runner import SitlProcess

        with SitlProcess(speed="max", lockstep=True, gcs=False, extra_args=spec.sitl.args(),
                         lockstep_timeout_s=3.0, seed=spec.sitl.seed) as sitl:
            summary = _fly(spec, gains, sitl.pymavlink_url, spec.clock or "lockstep", console)
    elif spec.connect is not None:
        summary = _fly(spec, gains, spec.connect, spec.clock or "wall", console)
    else:
        raise ValueError("a run needs --connect URL or a SITL")
    return summary


def fly(options: FlyOptions, gains, targets, console=None, companions=()) -> dict:
    """Fly once with the runtime and return its summary (how it ended, the loop's and link's counts).

    ``companions``: callables ``(app) -> service`` run beside the flight (the MQTT service); their
    ``stats`` join the summary under their ``name``.
    """
    app = FlightApp(design(gains), targets, options, console=console)
    app.companions = [make(app) for make in companions]
    code = asyncio.run(app.run())
    stats = app.stats
    return {
        "exit_code": int(code),
        "exit_status": app.exit.status.name,
        "exit_reason": app.exit_reason,
        "out": str(options.record_dir),
        "record": str(options.record_dir / "flight.csv"),
        "tlog": str(options.record_dir / "flight.tlog") if options.raw_tlog else None,
        "system_id": app.link.system_id,
        "component_id": app.link.component_id,
        "vehicle_system_id": app.tm.system_id,
        **{k: stats[k] for k in ("ticks", "sent", "overruns", "recovered_ticks", "dropped_stale_setpoints")},
        "link": vars(app.link.counters),
        "gcs_link": vars(app.gcs.counters) if app.gcs is not None else None,
        "out_of_order": app.tm.out_of_order,
        **{getattr(c, "name", type(c).__name__): c.stats for c in app.companions},
    }


def _fly(spec: RunSpec, gains, url: str, clock: str, console) -> dict:
    limits = Limits() if spec.max_tilt_rad is None else Limits(max_tilt_rad=spec.max_tilt_rad)
    opts = FlyOptions(url=url, controller=spec.controller, takeoff_alt_m=spec.takeoff_alt_m, clock=clock,
                      record_dir=spec.out_dir, velocity_command=spec.velocity_command, limits=limits)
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
    (spec.out_dir / "run.json").write_text(dumps(summary), encoding="utf-8")
    return summary
