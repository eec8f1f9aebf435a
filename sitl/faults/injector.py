"""Fault injection: a :class:`~sitl.faults.scenario.Scenario` applied to a running SITL.

Timing: every fault's ``start_s`` counts from the **first time the vehicle's mode becomes
OFFBOARD** (the mission's start), in simulated time; if the vehicle never enters OFFBOARD no
fault ever starts. Later mode changes (a failsafe hold, a switch back to OFFBOARD) do not move
the reference. Events are handled at physics-step resolution (2.5 ms at 400 Hz): a fault
starts at the first step at or after ``reference + start_s`` and ends at the first step at or
after ``reference + start_s + duration_s``; it acts on the telemetry of its start step and no
longer on that of its end step. ``duration_s = inf``: no end.

Each start and end is announced with a STATUSTEXT ``fault start: <kind>`` / ``fault end:
<kind>`` (MAV_SEVERITY_WARNING, every link, past the link faults: it is the simulator telling
you) and, with a fault log, a JSON line ``{"kind", "index", "event", "t_s"}`` written and
flushed at once (``t_s``: the time_boot_ms the SITL stamps its telemetry with, in seconds).

Effects (overlapping faults of one kind combine: offsets and biases add, vibration
amplitudes add in quadrature, motor fractions multiply):

* link kinds: :mod:`sitl.faults.link_faults` on the offboard link;
* ``rtk_dropout``: LOCAL_POSITION_NED and GLOBAL_POSITION_INT withheld (also on request);
  GPS_RAW_INT (normally the delayed RTK solution) still sent: with ``gps_fix_type`` >= 2
  (default 3) a standalone fix, current but noisier (``gps_pos_noise_m``,
  ``gps_vel_noise_mps``, 9 satellites, accuracies to match); with 0 or 1 no fix: 0
  satellites, accuracies and velocity unknown (UINT16_MAX), time and position frozen at the
  last solution before the dropout. ATTITUDE and everything else continue. The onboard
  estimate keeps dead-reckoning (ideal IMU propagation), so the SITL's own position hold does
  not degrade; ALTITUDE (a barometer stand-in) continues;
* ``rtk_jump``: offsets added to the delivered RTK solution: the position/velocity messages
  and the onboard estimate (its position hold moves the vehicle to "correct" the jump);
* ``attitude_bias`` / ``vibration``: a roll/pitch bias and white noise (std ``amplitude_rad``
  per axis, drawn at the control rate) on the attitude estimate the onboard loops use and
  ATTITUDE / ATTITUDE_QUATERNION report;
* ``motor_out``: that rotor gives only ``thrust_fraction`` of its thrust; the mixer is not
  told (PX4's default: no failure handling);
* ``payload_drop`` / ``payload_pickup``: the physics mass and inertia change (SIM_MASS_KG
  follows); ``gust_front``: the steady wind steps to ``speed_mps`` from ``from_deg``.
"""

from __future__ import annotations

import json
import math
from typing import IO, Callable

from ..autopilot.commander import Autopilot
from ..mavlink.codec import MAV
from ..mavlink.telemetry import TelemetryEncoder
from ..physics.sensors import NoiseSource
from ..physics.wind import wind_from_speed_direction
from .link_faults import LinkFaults, fault_rng
from .scenario import LINK_KINDS, Fault, Scenario

SENSOR_RNG_TAG = 0x5E45       # vibration noise [seed, tag, 0], standalone GPS noise [.., 1]
RTK_MESSAGES = frozenset({"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"})


class FaultInjector:
    def __init__(self, scenario: Scenario, ap: Autopilot, telemetry: TelemetryEncoder,
                 seed: int, statustext: Callable[[int, str], None],
                 boot_ms: Callable[[], int], link_faults: LinkFaults | None = None,
                 log: IO[str] | None = None):
        self.scenario = scenario
        self.ap = ap
        self.v = ap.vehicle
        self.telemetry = telemetry
        self.statustext = statustext
        self.boot_ms = boot_ms
        self.link = link_faults
        self.log = log
        self.reference_s: float | None = None    # sim time of the first OFFBOARD
        self.active: list[Fault] = []
        self.events: list[dict] = []             # what the log got (also without a log)
        # (time, order, fault, "start"/"end"), sorted once the reference is known
        self._queue: list[tuple] = []
        self._next_s = math.inf
        self._vib_noise = NoiseSource(fault_rng(seed, 0, SENSOR_RNG_TAG))
        self._gps_noise = NoiseSource(fault_rng(seed, 1, SENSOR_RNG_TAG))
        self._undo: dict[int, object] = {}       # per fault: what its end restores

    # ------------------------------------------------------------------ timing
    def tick(self, t_s: float) -> None:
        """Called after every physics step and after input is handled (cheap when idle)."""
        if self.reference_s is None:
            if self.ap.mode != "OFFBOARD":
                return
            self._set_reference(t_s)
        if t_s + 1e-9 >= self._next_s:
            self._run_events(t_s)
        if self.link is not None:
            self.link.pump(t_s)

    def _set_reference(self, t_s: float) -> None:
        self.reference_s = t_s
        q = []
        for f in self.scenario.faults:
            q.append((t_s + f.start_s, 1, f.index, f, "start"))
            if math.isfinite(f.duration_s):
                # ends before starts at the same instant (back-to-back faults of one kind)
                q.append((t_s + f.start_s + f.duration_s, 0, f.index, f, "end"))
        q.sort(key=lambda e: e[:3])
        self._queue = q
        self._next_s = q[0][0] if q else math.inf

    def _run_events(self, t_s: float) -> None:
        q = self._queue
        while q and q[0][0] <= t_s + 1e-9:
            _, _, _, fault, event = q.pop(0)
            if event == "start":
                self.active.append(fault)
                self._apply(fault, True)
            else:
                self.active.remove(fault)
                self._apply(fault, False)
            self._announce(fault, event)
        self._next_s = q[0][0] if q else math.inf

    def _announce(self, fault: Fault, event: str) -> None:
        rec = {"kind": fault.kind, "index": fault.index, "event": event,
               "t_s": self.boot_ms() / 1000.0}
        self.events.append(rec)
        if self.log is not None:
            self.log.write(json.dumps(rec) + "\n")
            self.log.flush()
        self.statustext(MAV.MAV_SEVERITY_WARNING, f"fault {event}: {fault.kind}")

    # ------------------------------------------------------------------ effects
    def _active(self, kind: str) -> list[Fault]:
        return [f for f in self.active if f.kind == kind]

    def _apply(self, fault: Fault, starting: bool) -> None:
        kind, v = fault.kind, self.v
        if kind in LINK_KINDS:
            if self.link is not None:
                (self.link.start if starting else self.link.end)(fault)
        elif kind == "rtk_dropout":
            tm = self.telemetry
            drops = self._active("rtk_dropout")
            tm.withheld = RTK_MESSAGES if drops else frozenset()
            if not drops:
                tm.gps_frozen = tm.gps_standalone = None
            elif starting and fault is drops[0]:       # the first of overlapping dropouts rules
                if fault["gps_fix_type"] >= 2:          # a standalone fix survives
                    tm.gps_standalone = (fault["gps_fix_type"], fault["gps_pos_noise_m"],
                                         fault["gps_vel_noise_mps"], self._gps_noise)
                else:                                   # no fix at all: the last one, frozen
                    r = v.rtk
                    tm.gps_frozen = (r.sample_time_s, r.pos_ned_m, fault["gps_fix_type"])
        elif kind == "rtk_jump":
            jumps = self._active("rtk_jump")
            v.rtk.set_offset(
                tuple(sum(f[k] for f in jumps) for k in ("north_m", "east_m", "down_m")),
                tuple(sum(f[k] for f in jumps) for k in ("vn_mps", "ve_mps", "vd_mps")))
        elif kind in ("attitude_bias", "vibration"):
            bias = self._active("attitude_bias")
            vib = self._active("vibration")
            v.att_est.set_fault(
                (sum(f["roll_rad"] for f in bias), sum(f["pitch_rad"] for f in bias)),
                math.sqrt(sum(f["amplitude_rad"] ** 2 for f in vib)), self._vib_noise)
        elif kind == "motor_out":
            scale = [1.0] * 6
            for f in self._active("motor_out"):
                scale[f["motor"]] *= f["thrust_fraction"]
            v.motors.set_thrust_scale(tuple(scale))
        elif kind == "payload_drop":
            if starting:
                self._undo[fault.index] = v.payload_attached
                v.detach_payload()
            elif self._undo.pop(fault.index, False):
                v.attach_payload()              # the change lasted duration_s: back on
        elif kind == "payload_pickup":
            p = v.cfg.payload
            mass = sum(f["mass_kg"] for f in self._active("payload_pickup"))
            k = mass / p.mass_kg if p.mass_kg > 0 else 0.0
            v.set_extra_mass(mass, tuple(k * i for i in p.inertia_kg_m2))
        elif kind == "gust_front":
            if starting:
                self._undo[fault.index] = v.wind.steady
                v.wind.set_steady(wind_from_speed_direction(fault["speed_mps"],
                                                            fault["from_deg"]))
            else:
                v.wind.set_steady(self._undo.pop(fault.index))

    def close(self) -> None:
        if self.log is not None:
            self.log.close()
            self.log = None
