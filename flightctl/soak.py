"""The soak: random targets and random faults for a long simulated flight in lockstep, with the
invariants checked on every tick (``flightctl soak``).

A flight takes off, then a driver beside the runtime sends random commands (velocities inside
the envelope that each hold for a few seconds, holds, built-in missions, a change of control
law while hovering) through the same checker and handler the MQTT service uses, while the SITL
applies random, survivable faults (link loss, latency, duplicates, reordering, garbage, short RTK
dropouts and jumps, gust fronts, vibration, an attitude bias, a payload picked up and dropped).
If a failsafe ends a flight early (that is allowed: it must end safe), the next flight takes over
until the simulated time is flown. Every tick of every record is then checked:

* every number finite;
* the tilt we ask for within the limit, and its change per tick within the tilt-rate limit;
* no tick skipped unseen: each period of vehicle time without a tick is counted by the pacer;
* the flight state only along the supervisor's allowed edges (it refuses any other; such a bug
  would end the flight as INTERNAL_ERROR, which counts as a violation);
* record rows strictly increasing in (monotonic) time.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import random
from pathlib import Path

from flightctl.exits import ExitStatus
from flightctl.runtime.supervisor import EDGES, State

PERIOD_S = 0.02
NUMERIC = ("roll_sp_rad", "pitch_sp_rad", "yaw_sp_rad", "thrust_norm", "vn_mps", "ve_mps", "target_vn_mps",
           "target_ve_mps", "u_fwd_rad", "u_right_rad", "sigma_fwd", "sigma_right", "est_fwd_v_mps", "est_right_v_mps")


def random_faults(rng: random.Random, duration_s: float) -> dict:
    """A scenario document (faults/*.toml format) of survivable faults spread over ``duration_s``."""
    faults, t = [], 20.0
    kinds = ("loss", "latency", "duplicate", "reorder", "garbage", "rtk_dropout", "rtk_jump", "gust_front", "vibration",
             "attitude_bias", "payload_pickup")
    while t < duration_s - 20.0:
        kind = rng.choice(kinds)
        f = {"kind": kind, "start_s": round(t, 2), "duration_s": round(rng.uniform(3.0, 20.0), 2)}
        if kind == "loss":
            f["fraction"] = round(rng.uniform(0.02, 0.2), 3)
        elif kind == "latency":
            f["mean_s"] = round(rng.uniform(0.01, 0.06), 3)
            f["jitter_s"] = round(rng.uniform(0.0, min(0.02, f["mean_s"])), 3)  # the SITL needs jitter <= mean
        elif kind in ("duplicate", "reorder"):
            f["fraction"] = round(rng.uniform(0.02, 0.15), 3)
        elif kind == "garbage":
            f["rate_hz"], f["max_bytes"] = round(rng.uniform(1.0, 20.0), 1), rng.randint(1, 300)
        elif kind == "rtk_dropout":
            f["duration_s"] = round(rng.uniform(0.3, 2.0), 2)
        elif kind == "rtk_jump":
            f["duration_s"] = round(rng.uniform(0.5, 3.0), 2)
            f["north_m"], f["east_m"] = round(rng.uniform(-3, 3), 2), round(rng.uniform(-3, 3), 2)
        elif kind == "gust_front":
            f["speed_mps"], f["from_deg"] = round(rng.uniform(1.0, 6.0), 2), round(rng.uniform(0, 360), 1)
        elif kind == "vibration":
            f["amplitude_rad"] = round(rng.uniform(0.002, 0.01), 4)
        elif kind == "attitude_bias":
            f["roll_rad"], f["pitch_rad"] = round(rng.uniform(-0.05, 0.05), 3), round(rng.uniform(-0.05, 0.05), 3)
        elif kind == "payload_pickup":
            f["mass_kg"] = round(rng.uniform(0.5, 2.0), 2)
        faults.append(f)
        t += f["duration_s"] + rng.uniform(5.0, 40.0)
    return {"name": "soak", "description": "random survivable faults (flightctl soak)", "fault": faults}


def _toml(doc: dict) -> str:
    import tomli_w

    return tomli_w.dumps(doc)


class SoakDriver:
    """Random commands, in the vehicle's time, through the live-command checker and handler;
    after ``duration_s`` of mission, ``land``."""

    name = "soak"

    def __init__(self, port, checker, duration_s: float, seed: int):
        from flightctl.service.live import CommandHandler

        self.port = port
        self.handler = CommandHandler(port, checker)
        self.duration_s = duration_s
        self.rng = random.Random(seed)
        self.stats = {"commands": 0, "accepted": 0, "refused": 0, "mission_s": 0.0}
        self._closing = False

    def _next(self, n: int) -> dict:
        rng, env = self.rng, self.handler.checker
        roll = rng.random()
        if roll < 0.6:
            speed = rng.uniform(0.0, 5.0)
            heading = rng.uniform(0.0, 2 * math.pi)
            return {"id": n, "command": "velocity", "vn_mps": speed * math.cos(heading),
                    "ve_mps": speed * math.sin(heading), "hold_s": round(rng.uniform(1.0, 10.0), 2)}
        if roll < 0.75:
            return {"id": n, "command": "hold"}
        if roll < 0.85:
            return {"id": n, "command": "mission", "name": rng.choice(["steps", "cruise"])}
        return {"id": n, "command": "controller", "controller": rng.choice(["rmismc", "pid", "rmismc"])}

    async def run(self) -> None:
        n, started, due = 0, None, 0.0
        while not self._closing:
            await asyncio.sleep(0.005)
            flight = self.port.snapshot()
            if flight.state != State.MISSION.value:
                continue
            now = flight.t_s
            started = now if started is None else started
            self.stats["mission_s"] = now - started
            if now - started >= self.duration_s:
                self.handler(json.dumps({"id": "end", "command": "land"}).encode())
                return
            if now >= due:
                n += 1
                ack = self.handler(json.dumps(self._next(n)).encode())
                self.stats["commands"] += 1
                self.stats["accepted" if ack["ok"] else "refused"] += 1
                due = now + self.rng.uniform(1.0, 12.0)

    async def close(self) -> None:
        self._closing = True


def check_record(path: Path, max_tilt_rad: float, max_tilt_rate_rad_s: float) -> list[str]:
    """Every invariant on every tick of one flight record; the violations (empty: none)."""
    bad: list[str] = []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    prev = None
    for i, r in enumerate(rows):
        where = f"{path.parent.name} row {i + 2}"
        if None in r or any(v is None for v in r.values()):
            bad.append(f"{where}: torn row")
            continue
        for k in NUMERIC:
            if r.get(k) not in ("", None) and not math.isfinite(float(r[k])):
                bad.append(f"{where}: {k} = {r[k]}")
        if r["sent"] == "1" and r["roll_sp_rad"]:
            tilt = math.hypot(float(r["roll_sp_rad"]), float(r["pitch_sp_rad"]))
            if tilt > max_tilt_rad + 1e-9:
                bad.append(f"{where}: tilt setpoint {tilt:.4f} rad above {max_tilt_rad:g}")
            if (prev is not None and prev["sent"] == "1" and prev["roll_sp_rad"] and prev["state"] in ("mission", "failsafe-level")
                    and r["state"] in ("mission", "failsafe-level")):
                step = math.hypot(float(r["roll_sp_rad"]) - float(prev["roll_sp_rad"]),
                                  float(r["pitch_sp_rad"]) - float(prev["pitch_sp_rad"]))
                if step > max_tilt_rate_rad_s * PERIOD_S + 1e-9:
                    bad.append(f"{where}: tilt setpoint moved {step:.4f} rad in one tick")
        if prev is not None:
            if float(r["wall_s"]) <= float(prev["wall_s"]):
                bad.append(f"{where}: wall time not increasing")
            if float(r["t_s"]) < float(prev["t_s"]):
                bad.append(f"{where}: time went back")
            gap = round((float(r["vehicle_time_s"]) - float(prev["vehicle_time_s"])) / PERIOD_S)
            counted = int(r["skipped_periods"] or 0) - int(prev["skipped_periods"] or 0)
            if r["state"] == "mission" and prev["state"] == "mission" and gap - 1 > counted:
                bad.append(f"{where}: {gap - 1} periods of vehicle time without a tick, {counted} counted")
        prev = r
    return bad


def check_flight(summary: dict) -> list[str]:
    """The flight as a whole: it did not crash inside flightctl, and its states moved on allowed edges."""
    bad = []
    if summary["exit_status"] == ExitStatus.INTERNAL_ERROR.name:
        bad.append(f"flight ended {summary['exit_status']}: {summary['exit_reason']}")
    for t, a, b in summary["transitions"]:
        if State(b) not in EDGES[State(a)]:
            bad.append(f"state {a} -> {b} at {t:.2f} s is not an allowed edge")
    return bad


def soak(minutes: float, seed: int, out_dir: Path, gains_name: str = "sitl_hexa960", controller: str = "rmismc",
         say=lambda text: None) -> dict:
    """Fly ``minutes`` of simulated mission (in as many flights as failsafes make it take) and check them."""
    from sitl.runner import FLIGHT_LOCKSTEP_TIMEOUT_S, SitlProcess

    from flightctl.gains import load_gains
    from flightctl.runs import fly
    from flightctl.runtime.options import FlyOptions
    from flightctl.runtime.targets import LiveTargets
    from flightctl.service.commands import CommandChecker, Envelope

    gains = load_gains(gains_name)
    rng = random.Random(seed)
    total_s, flown_s, flights, violations = minutes * 60.0, 0.0, [], []
    while flown_s < total_s - 1.0 and len(flights) < 100:
        k = len(flights) + 1
        folder = out_dir / f"flight{k}"
        folder.mkdir(parents=True)
        left_s = total_s - flown_s
        (folder / "faults.toml").write_text(_toml(random_faults(rng, left_s + 60.0)), encoding="utf-8")
        extra = ["--faults", str(folder / "faults.toml"), "--fault-log", str(folder / "faults.jsonl")]
        opts = FlyOptions(url="", controller=controller, clock="lockstep", takeoff_alt_m=5.0, record_dir=folder / "run")
        checker = CommandChecker(Envelope.from_gains(gains, opts.limits.max_tilt_rad), rate_per_s=100.0, burst=100)
        with SitlProcess(speed="max", lockstep=True, gcs=False, extra_args=extra, lockstep_timeout_s=FLIGHT_LOCKSTEP_TIMEOUT_S,
                         seed=seed + k) as sitl:
            opts.url = sitl.pymavlink_url
            summary = fly(opts, gains, LiveTargets(None),
                          companions=[lambda port: SoakDriver(port, checker, left_s, seed + k)])
        mission_s = summary["soak"]["mission_s"]
        flown_s += mission_s
        found = check_record(folder / "run" / "flight.csv", opts.limits.max_tilt_rad, opts.limits.max_tilt_rate_rad_s)
        found += check_flight(summary)
        violations += found
        flights.append({"flight": k, "mission_s": mission_s, "exit_status": summary["exit_status"],
                        "exit_reason": summary["exit_reason"], "ticks": summary["ticks"],
                        "skipped_periods": summary["skipped_periods"], "commands": summary["soak"],
                        "faults": sum(1 for line in (folder / "faults.jsonl").read_text().splitlines()
                                      if '"start"' in line) if (folder / "faults.jsonl").exists() else 0,
                        "violations": len(found)})
        say(f"flight {k}: {mission_s:.0f} s of mission, {summary['exit_reason']}; {flown_s:.0f}/{total_s:.0f} s, "
            f"{len(violations)} violations so far")
    return {"minutes": minutes, "seed": seed, "controller": controller, "mission_s": flown_s,
            "ticks": sum(f["ticks"] for f in flights), "flights": flights,
            "violations": len(violations), "first_violations": violations[:20]}
