"""``flightctl tune``'s flights, in order, on one vehicle link; the I/O around the pure steps.

    1 excitation  the autopilot's own velocity loop flies velocity doublets (its ATTITUDE_TARGET,
                  ATTITUDE and LOCAL_POSITION_NED at the loop rate); its first hold is the hover check
      -> identify (fit.py) -> a first design (designer.py)
    2 doublets    flightctl flies attitude doublets itself, RM-ISMC of the first design holding the
                  vehicle between them
      -> identify both phases -> the design -> the prediction of the verification
    3 verify      RM-ISMC with the new gains flies a step and a sine; compared with the prediction

Each phase is one ``fly`` of the runtime (engagement, leash, failsafes, hand-back as any flight):
``--takeoff`` takes off in phase 1 and lands after phase 3; ``--engage pilot`` waits for the
pilot to select OFFBOARD for each phase and never lands. A phase that does not end as planned
(failsafe, take-over) stops the tune at once; what was recorded stays in its folder.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from flightctl.builtin_missions import builtin_path
from flightctl.exits import ExitCode
from flightctl.gains import Gains
from flightctl.mission import Mission, constant_velocity, load_mission, mission_to_dict
from flightctl.run_metrics import load_mission_rows
from flightctl.tune import fit as tfit
from flightctl.tune.designer import TuneDesignError, TunedDesign, predict, tuned_gains
from flightctl.tune.verify import Verification, compare

PHASES = ("excitation", "doublets", "verify")
NOMINAL_EXCITATION_MPS = 3.0  # what the packaged profiles are written for (tune_excitation, tune_verify)
NOMINAL_DOUBLET_RAD = 0.1  # tune_doublets
WIDEST_DOUBLET_S = 1.0


@dataclass
class TuneOptions:
    url: str
    out_dir: Path
    base: Gains
    base_source: str
    mass_kg: float
    takeoff_alt_m: float | None = None
    engage: str = "auto"
    clock: str = "wall"
    speed_mps: float | None = None  # excitation and verification speed; default min(3, envelope)
    max_tilt_rad: float | None = None  # default: the base file's [ismc] u_max_rad
    connect_timeout_s: float = 30.0
    arm_timeout_s: float = 60.0
    vehicle: str = ""  # for the gains header: what was tuned
    land: bool = True  # with takeoff_alt_m: land after the verification (else hand back to the hold, airborne)
    log: Path | None = None  # identify from this log instead of flying phases 1 and 2


@dataclass
class PhaseRun:
    phase: str
    record_dir: Path
    mission: Mission
    summary: dict

    @property
    def ok(self) -> bool:
        return self.summary.get("exit_code") == 0 and self.summary.get("exit_status") in (
            "MISSION_COMPLETE", "STOPPED_BY_SIGNAL")



@dataclass
class TuneResult:
    exit_code: int
    reason: str
    phases: list[PhaseRun] = field(default_factory=list)
    fit: tfit.TuneFit | None = None
    first: TunedDesign | None = None
    tuned: TunedDesign | None = None
    prediction: dict | None = None
    verification: Verification | None = None
    gains_path: Path | None = None


def speed_mps(opt: TuneOptions) -> float:
    env = opt.base.envelope.max_speed_mps
    return min(env, opt.speed_mps if opt.speed_mps is not None else min(NOMINAL_EXCITATION_MPS, env))


def tilt_rad(opt: TuneOptions) -> float:
    return opt.max_tilt_rad if opt.max_tilt_rad is not None else opt.base.ismc.u_max_rad


def excitation_mission(opt: TuneOptions) -> Mission:
    return load_mission(builtin_path("tune_excitation")).scaled(velocity=speed_mps(opt) / NOMINAL_EXCITATION_MPS)


def doublet_mission(opt: TuneOptions, k_att: float) -> Mission:
    """Attitude doublets whose widest one peaks near half the tune speed: ``a = v / (2 g K w)``."""
    a = 0.5 * speed_mps(opt) / (opt.base.model.gravity_mps2 * k_att * WIDEST_DOUBLET_S)
    a = min(max(a, 0.03), 0.5 * tilt_rad(opt))
    return load_mission(builtin_path("tune_doublets")).scaled(tilt=a / NOMINAL_DOUBLET_RAD)


def verify_mission(opt: TuneOptions) -> Mission:
    return load_mission(builtin_path("tune_verify")).scaled(velocity=speed_mps(opt) / NOMINAL_EXCITATION_MPS)


def _fly_phase(opt: TuneOptions, phase: str, number: int, gains: Gains, mission: Mission, velocity_command: bool,
               takeoff: bool, land: bool, console) -> PhaseRun:
    import tomli_w

    from flightctl.runs import fly
    from flightctl.runtime.app import FlyOptions
    from flightctl.runtime.flight_control import Limits

    record_dir = opt.out_dir / f"{number}-{phase}"
    record_dir.mkdir(parents=True, exist_ok=False)
    (record_dir / "mission.toml").write_text(tomli_w.dumps(mission_to_dict(mission)), encoding="utf-8")
    fo = FlyOptions(url=opt.url, controller="rmismc", takeoff_alt_m=opt.takeoff_alt_m if takeoff else None,
                    land_at_end=land, clock=opt.clock, record_dir=record_dir, velocity_command=velocity_command,
                    limits=Limits(max_tilt_rad=tilt_rad(opt)), engage=opt.engage, live=False,
                    connect_timeout_s=opt.connect_timeout_s, arm_timeout_s=opt.arm_timeout_s)
    if console is not None:
        how = "the autopilot's velocity loop" if velocity_command else "flightctl (RM-ISMC)"
        wait = "; select OFFBOARD to start it" if opt.engage == "pilot" else ""
        console.print(f"tune phase {number} ({phase}, {mission.duration_s:.0f} s, flown by {how}){wait}")
    summary = fly(fo, gains, mission, console=None)
    summary["airborne_span_s"] = _airborne_span_s(record_dir / "flight.csv")
    if (record_dir / "flight.csv").exists():
        from flightctl.run_metrics import flight_metrics

        # the autopilot's velocity loop tilts as far as its own limit (MPC_TILTMAX_AIR): what it took is reported
        summary["peak_tilt_rad"] = flight_metrics(record_dir / "flight.csv").get("peak_tilt_rad")
    from flightctl.jsonio import dumps

    (record_dir / "run.json").write_text(dumps(summary), encoding="utf-8")
    return PhaseRun(phase, record_dir, mission, summary)


def _airborne_span_s(record: Path) -> list[float] | None:
    """[first, last] t_s of the record's airborne ticks, or None."""
    import csv

    first = last = None
    try:
        with open(record, newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                if row.get("airborne") == "1":
                    t = float(row["t_s"])
                    first = t if first is None else first
                    last = t
    except OSError:
        return None
    return None if first is None else [first, last]


def _phase_failed(run: PhaseRun) -> tuple[int, str]:
    code = int(run.summary.get("exit_code", ExitCode.INTERNAL_ERROR))
    if code == 0:
        code = int(ExitCode.CHECK_FAILED)
    return code, f"phase {run.phase}: {run.summary.get('exit_reason', 'did not end as planned')}"


def _land(opt: TuneOptions, gains: Gains, res: TuneResult, console) -> None:
    """A tune that took off and stops early brings the vehicle down (with --engage pilot, the pilot does)."""
    if opt.takeoff_alt_m is None or not opt.land or not res.phases:
        return
    number = len(res.phases) + 1
    try:
        res.phases.append(_fly_phase(opt, "land", number, gains, constant_velocity(0.0, 0.0, 1.0), True, False, True,
                                     console))
    except Exception as exc:  # the tune's own verdict stands; the autopilot holds where it is
        if console is not None:
            console.print(f"landing after the tune failed: {exc}")


def run_tune(opt: TuneOptions, console=None, write: Callable[[TuneResult], None] | None = None) -> TuneResult:
    """Fly the three phases and design; ``write`` is called with the result as it stands after
    every step (so that a crash or a refusal still leaves the report of what was done)."""
    res = TuneResult(int(ExitCode.OK), "")
    g = opt.base.model.gravity_mps2
    rate = opt.base.loop_rate_hz
    save = write or (lambda r: None)
    if opt.log is not None:
        return _from_log(opt, res, save, console)

    # 1: excitation by the autopilot's own velocity loop, the first hold is the hover check
    exc = _fly_phase(opt, "excitation", 1, opt.base, excitation_mission(opt), True, True, False, console)
    res.phases.append(exc)
    if not exc.ok:
        res.exit_code, res.reason = _phase_failed(exc)
        save(res)
        return res
    record = exc.record_dir / "flight.csv"
    try:
        hover = tfit.hover_check(record)
        first_fit = tfit.fit_phases([tfit.identify_phase("excitation", record, opt.mass_kg, g, rate)], hover,
                                    tfit.hover_thrust(record))
        res.fit = first_fit
        res.first = tuned_gains(opt.base, first_fit.model, opt.mass_kg, "first_model", speed_mps(opt))
    except (tfit.TuneRefused, TuneDesignError) as e:
        res.exit_code, res.reason = int(ExitCode.CHECK_FAILED), str(e)
        _land(opt, opt.base, res, console)
        save(res)
        return res
    save(res)

    # 2: attitude doublets flown by flightctl, RM-ISMC of the first model between them
    dbl = _fly_phase(opt, "doublets", 2, res.first.gains, doublet_mission(opt, first_fit.model["k_att"]), False,
                     False, False, console)
    res.phases.append(dbl)
    if not dbl.ok:
        res.exit_code, res.reason = _phase_failed(dbl)
        save(res)
        return res
    try:
        second = tfit.identify_phase("doublets", dbl.record_dir / "flight.csv", opt.mass_kg, g, rate)
        res.fit = tfit.fit_phases([first_fit.phases[0], second], hover, first_fit.hover_thrust)
        res.tuned = tuned_gains(opt.base, res.fit.model, opt.mass_kg, opt.out_dir.name or "tuned", speed_mps(opt))
    except (tfit.TuneRefused, TuneDesignError) as e:
        res.exit_code, res.reason = int(ExitCode.CHECK_FAILED), str(e)
        _land(opt, res.first.gains, res, console)
        save(res)
        return res
    return _verify(opt, res, save, console, number=3, takeoff=False)


def _from_log(opt: TuneOptions, res: TuneResult, save, console) -> TuneResult:
    """``--log``: identify and design from a log flown before; verify only with a vehicle to fly."""
    g, rate = opt.base.model.gravity_mps2, opt.base.loop_rate_hz
    try:
        res.fit = tfit.fit_phases([tfit.identify_log(opt.log, opt.mass_kg, g, rate)])
        res.tuned = tuned_gains(opt.base, res.fit.model, opt.mass_kg, opt.out_dir.name or "tuned", speed_mps(opt))
    except (tfit.TuneRefused, TuneDesignError) as e:
        res.exit_code, res.reason = int(ExitCode.USAGE), f"{opt.log}: {e}"
        save(res)
        return res
    if not opt.url:
        res.prediction = predict(res.tuned.design, verify_mission(opt))
        res.reason = "no verification flight (give --connect or --sitl to fly it)"
        save(res)
        return res
    return _verify(opt, res, save, console, number=1, takeoff=True)


def _verify(opt: TuneOptions, res: TuneResult, save, console, number: int, takeoff: bool) -> TuneResult:
    verify = verify_mission(opt)
    res.prediction = predict(res.tuned.design, verify)
    save(res)

    # 3: the verification with the new gains, compared with the prediction
    ver = _fly_phase(opt, "verify", number, res.tuned.gains, verify, False, takeoff,
                     opt.takeoff_alt_m is not None and opt.land, console)
    res.phases.append(ver)
    flown = load_mission_rows(ver.record_dir / "flight.csv")
    res.verification = compare(flown, res.prediction, ver.ok, str(ver.summary.get("exit_reason", "")))
    if not ver.ok:
        res.exit_code, res.reason = _phase_failed(ver)
    elif not res.verification.ok:
        res.exit_code = int(ExitCode.CHECK_FAILED)
        res.reason = "verification failed: " + "; ".join(res.verification.problems())
    else:
        res.reason = "verified"
    save(res)
    return res


def flight_time_s(res: TuneResult) -> float:
    """From the first airborne tick of the first phase to the last of the last (s, the runtime's
    clock: the vehicle's on PX4 and in lockstep), the holds between phases included."""
    spans = [p.summary.get("airborne_span_s") for p in res.phases]
    spans = [s for s in spans if s]
    return (spans[-1][1] - spans[0][0]) if spans else 0.0
