"""What the ``sitl`` CLI can set (:class:`SitlOptions`) and the vehicle built from it.

:func:`build_autopilot` turns the options into an :class:`~sitl.autopilot.commander.Autopilot`: the
vehicle file, the CLI overrides (validated like the file) and the start-up parameters.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .autopilot.commander import Autopilot
from .autopilot.params import ParamStore
from .autopilot.vehicle import Vehicle
from .physics.config import load_vehicle


@dataclass
class SitlOptions:
    """Everything the CLI can set. Ports default to PX4's for ``instance``."""

    vehicle: str | None = None
    seed: int = 0
    instance: int = 0
    speed: float = 1.0                      # x real time; math.inf: as fast as possible
    lockstep: bool = False
    lockstep_period_s: float = 0.02
    lockstep_timeout_s: float = 0.2
    lockstep_start_timeout_s: float = 1.0   # wall: how long t = 0 waits for a first setpoint
    lockstep_spin_s: float = 0.0            # wall: poll this long for the client's answer before sleeping
    bind_host: str = "0.0.0.0"
    remote_host: str = "127.0.0.1"
    offboard_local_port: int | None = None  # default 14580 + N
    offboard_remote_port: int | None = None  # default 14540 + N
    gcs_local_port: int | None = None       # default 18570 + N
    gcs_remote_port: int | None = 14550     # None: no GCS link
    duration_s: float | None = None         # stop after this much simulated time
    payload_at_s: float | None = None       # attach the payload at this sim time (0: start)
    mass_kg: float | None = None
    cg_offset_m: tuple | None = None
    wind_ned_mps: tuple | None = None
    gust_sigma_mps: float | None = None
    payload_mass_kg: float | None = None    # payload mass; inertia scales with it
    params: dict = field(default_factory=dict)
    signing_key_file: str | None = None     # 32/40-byte key file: sign and require signing
    faults_file: str | None = None          # fault scenario (faults/*.toml; sitl/faults/scenario.py)
    fault_log_file: str | None = None       # JSON lines: each fault's start and end
    setpoint_log_file: str | None = None    # JSON lines: every offboard setpoint received, and the mode
    quiet: bool = False
    announce: bool = True                   # print the "SITL ready" line

    def ports(self) -> dict[str, int]:
        n = self.instance
        def pick(value: int | None, default: int) -> int:
            return default if value is None else value      # 0 is valid: the OS picks
        return {
            "offboard_local": pick(self.offboard_local_port, 14580 + n),
            "offboard_remote": pick(self.offboard_remote_port, 14540 + n),
            "gcs_local": pick(self.gcs_local_port, 18570 + n),
            "gcs_remote": self.gcs_remote_port,
        }


def build_autopilot(opts: SitlOptions) -> Autopilot:
    """Vehicle file + CLI overrides -> Autopilot (validated like the file)."""
    cfg = load_vehicle(opts.vehicle)
    changes: dict = {}
    if opts.mass_kg is not None:
        changes.setdefault("body", {})["mass_kg"] = opts.mass_kg
    if opts.cg_offset_m is not None:
        changes.setdefault("body", {})["cg_offset_m"] = list(opts.cg_offset_m)
    if opts.payload_at_s is not None:
        changes.setdefault("payload", {})["attach_time_s"] = opts.payload_at_s
    if opts.payload_mass_kg is not None:
        # same shape and mounting as the file's payload: inertia in proportion to the mass
        p = cfg.payload
        k = opts.payload_mass_kg / p.mass_kg if p.mass_kg > 0 else 0.0
        changes.setdefault("payload", {}).update(
            mass_kg=opts.payload_mass_kg, inertia_kg_m2=[k * i for i in p.inertia_kg_m2])
    if opts.wind_ned_mps is not None:
        changes.setdefault("wind", {})["steady_ned_mps"] = list(opts.wind_ned_mps)
    if opts.gust_sigma_mps is not None:
        changes.setdefault("wind", {})["gust_sigma_mps"] = opts.gust_sigma_mps
    if changes:
        cfg = cfg.with_changes(**changes)
    params = ParamStore()
    ap = Autopilot(Vehicle(cfg, seed=opts.seed), params)
    for k, v in opts.params.items():
        if not ap.set_param(k, float(v)):
            raise ValueError(f"parameter {k}={v}: unknown, read-only or out of range")
    return ap
