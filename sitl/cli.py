"""``sitl`` console script: run the hexacopter SITL behind PX4-style MAVLink UDP ports.

Examples::

    sitl                                   # 1x real time, PX4 ports (14580 <- -> 14540, 14550)
    sitl --speed max --lockstep            # as fast as the offboard client allows
    sitl --speed 1 --lockstep              # locked, and real time (a wall-clock service beside it)
    sitl --instance 1 --payload-at 0       # second vehicle (sysid 2, ports +1), 10.82 kg
    sitl --wind 4 --wind-from 270 --gust 1 # the paper's 3-5 m/s gusts
    sitl --signing-key key.bin             # MAVLink 2 signing required (32- or 40-byte key)
    sitl --lockstep --faults faults/bad-day.toml --fault-log faults.jsonl   # replay a bad day
"""

from __future__ import annotations

import argparse
import math
import signal
import sys

from .physics.config import VehicleFileError
from .physics.wind import wind_from_speed_direction
from .server import SitlOptions, SitlServer


def _speed(text: str) -> float:
    if text.lower() in ("max", "inf", "0"):
        return math.inf
    v = float(text)
    if not v > 0 or not math.isfinite(v):
        raise argparse.ArgumentTypeError("speed must be a positive number or 'max'")
    return v


def _vec3(text: str) -> tuple[float, float, float]:
    parts = [float(p) for p in text.replace(" ", "").split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("expected three comma-separated numbers")
    return parts[0], parts[1], parts[2]


def _param(text: str) -> tuple[str, float]:
    name, _, val = text.partition("=")
    if not name or not val:
        raise argparse.ArgumentTypeError("expected NAME=VALUE")
    return name.strip().upper(), float(val)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl", description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicle", help="vehicle TOML file or packaged name (default hexa960)")
    p.add_argument("--seed", type=int, default=0, help="random seed (noise, gusts)")
    p.add_argument("--instance", type=int, default=0,
                   help="vehicle N: system id N+1, ports 14540+N / 14580+N / 18570+N")
    p.add_argument("--speed", type=_speed, default=1.0, help="x real time, or 'max'")
    p.add_argument("--lockstep", action="store_true",
                   help="advance in lock-step with the offboard setpoint stream")
    p.add_argument("--lockstep-period", type=float, default=0.02, metavar="S",
                   help="simulated seconds per lockstep step (default 0.02)")
    p.add_argument("--lockstep-timeout", type=float, default=0.2, metavar="S",
                   help="wall seconds to wait for a setpoint before free-running (0.2)")
    p.add_argument("--lockstep-start-timeout", type=float, default=1.0, metavar="S",
                   help="wall seconds t = 0 waits for the first setpoint (1)")
    p.add_argument("--lockstep-spin", type=float, default=0.0, metavar="S",
                   help="wall seconds to poll for the client's answer before sleeping (0: sleep at once; "
                        "a core of its own makes waking faster than a sleep)")
    p.add_argument("--bind", default="0.0.0.0", help="local address to bind (0.0.0.0)")
    p.add_argument("--remote", default="127.0.0.1", help="address the links send to")
    p.add_argument("--offboard-port", type=int, help="local offboard/API port (14580+N)")
    p.add_argument("--offboard-remote-port", type=int, help="offboard peer port (14540+N)")
    p.add_argument("--gcs-port", type=int, help="local GCS port (18570+N)")
    p.add_argument("--gcs-remote-port", type=int, default=14550, help="GCS port (14550)")
    p.add_argument("--no-gcs", action="store_true", help="no GCS link")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--payload-at", type=float, metavar="T",
                   help="attach the vehicle file's payload (+4.86 kg) at sim time T (0: start)")
    p.add_argument("--payload-mass", type=float, metavar="KG",
                   help="payload mass instead of the vehicle file's (inertia scales with it)")
    p.add_argument("--mass", type=float, help="override the take-off mass (kg)")
    p.add_argument("--cg-offset", type=_vec3, metavar="X,Y,Z",
                   help="CG offset from the rotor centre, m FRD (0,0.04,0 -> ~0.1 rad roll)")
    p.add_argument("--wind", type=float, default=None, help="steady wind speed (m/s)")
    p.add_argument("--wind-from", type=float, default=0.0, help="wind from (deg, compass)")
    p.add_argument("--gust", type=float, default=None, help="gust std (m/s, Dryden form)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter at start, e.g. COM_OF_LOSS_T=0.5 (repeatable)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key (32 bytes, or PX4's 40-byte "
                        "mavlink-signing-key.bin): sign every frame, drop unsigned input")
    p.add_argument("--faults", metavar="FILE",
                   help="fault scenario (faults/*.toml): link, sensor and vehicle faults timed "
                        "from the first switch to OFFBOARD; a bad file exits 2")
    p.add_argument("--fault-log", metavar="FILE",
                   help="write each fault's start and end as JSON lines (flushed at once)")
    p.add_argument("--setpoint-log", metavar="FILE",
                   help="write every offboard setpoint received (sim time, kind, attitude and thrust or "
                        "velocity, the mode and arming at that moment) as JSON lines")
    p.add_argument("--quiet", action="store_true",
                   help="no exit summary (the 'SITL ready' start-up line is always printed)")
    return p


def options_from_args(args: argparse.Namespace) -> SitlOptions:
    return SitlOptions(
        vehicle=args.vehicle, seed=args.seed, instance=args.instance, speed=args.speed,
        lockstep=args.lockstep, lockstep_period_s=args.lockstep_period,
        lockstep_timeout_s=args.lockstep_timeout,
        lockstep_start_timeout_s=args.lockstep_start_timeout, lockstep_spin_s=args.lockstep_spin,
        bind_host=args.bind,
        remote_host=args.remote,
        offboard_local_port=args.offboard_port, offboard_remote_port=args.offboard_remote_port,
        gcs_local_port=args.gcs_port, gcs_remote_port=None if args.no_gcs else args.gcs_remote_port,
        duration_s=args.duration, payload_at_s=args.payload_at,
        payload_mass_kg=args.payload_mass, mass_kg=args.mass,
        cg_offset_m=args.cg_offset,
        wind_ned_mps=wind_from_speed_direction(args.wind, args.wind_from)
        if args.wind is not None else None,
        gust_sigma_mps=args.gust, params=dict(args.param), signing_key_file=args.signing_key,
        faults_file=args.faults, fault_log_file=args.fault_log, setpoint_log_file=args.setpoint_log,
        quiet=args.quiet)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        server = SitlServer(options_from_args(args))
    except (VehicleFileError, ValueError) as e:
        print(f"sitl: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"sitl: cannot open the UDP ports: {e}", file=sys.stderr)
        return 3

    def _stop(signum, frame):          # signals become a stop event; the loop exits cleanly
        server.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    server.run()
    d = server.drop_counters()
    if not args.quiet:
        try:
            faults = server.fault_counters()
            print(f"SITL stopped at t={server.t_s:.2f} s; counters {d}"
                  + (f"; link faults {faults}" if faults else ""), flush=True)
        except BrokenPipeError:       # stdout closed by the parent (e.g. `| head`)
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
