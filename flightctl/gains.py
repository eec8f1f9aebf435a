"""Gains files: load, validate and write the TOML files in ``gains/``.

A gains file holds the fitted velocity model (the paper's Table 1) and the tunables of every
controller (Table 2). Loading checks every field (presence, type, sign, range) and the
stability of the reference model, and refuses a bad file with a one-line :class:`GainsError`
that names the file and the field, e.g.::

    gains/x.toml: [model] t_att_s must be > 0 (got -0.27)
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from flightctl.messages import show_key, show_value


class GainsError(ValueError):
    """A gains file is missing, malformed or describes an unusable design (one line)."""


@dataclass(frozen=True)
class ModelParams:
    """Velocity model of eq. (5)-(6).

    ``c_v`` enters the dynamics as ``-2 C_v / m`` (1/s) on the acceleration state.
    """

    mass_kg: float
    gravity_mps2: float
    k_att: float
    t_att_s: float
    c_v: float
    t_d_s: float
    t_delay_s: float = 0.0  # pure attitude dead time (not in eq. 5; 0: the paper's model)


@dataclass(frozen=True)
class ReferenceModelParams:
    """``A_m = [[k0, 0, 0], [k1, k2, k3], [0, 1, 0]]`` of eq. (11); all k negative.

    Beyond the paper (all off by default, docs/design.md "Beyond the paper: the reference from
    the vehicle's limits"):

    - ``tune``: scale the shape ``k_m`` in time (``[l k0, l k1, l k2, l^2 k3]``) to the fastest
      ``l`` whose response to a ``tune_step_mps`` step (0: the envelope's top speed) needs no
      more than ``(1 - tune_margin) u_max_rad`` of attitude target, at the mass ``tune_mass_kg``
      (0: the lightest of the envelope, the most drag per kg), given K_att, T_att and the drag;
    - ``feedforward``: the sliding law follows the reference's physically consistent state
      (``theta = (a_m + d v_m) / g``) and feeds forward the attitude target that makes the model
      fly it (``u_ff``, from the reference's acceleration and its rate);
    - ``hedge``: what the limits take off the command is taken off the reference's input too
      (pseudo-control hedging), so a step beyond the vehicle's authority neither winds the law
      up nor overshoots.
    """

    k_m: tuple[float, float, float, float]
    tune: bool = False
    tune_margin: float = 0.1
    tune_step_mps: float = 0.0
    tune_mass_kg: float = 0.0
    feedforward: bool = False
    hedge: bool = False


@dataclass(frozen=True)
class IsmcParams:
    """Sliding surface ``S`` (1x4), switching gain ``c``, boundary ``delta``, output limit.

    ``integrate_innovation``: integrate ``(v_hat - v_m) + (v_meas - v_d_hat)`` instead of
    ``v_hat - v_m``, so the integral drives the *measured* velocity to the reference even
    when model mismatch leaves the Kalman estimate biased (not in the paper; off for it).
    """

    s: tuple[float, float, float, float]
    c: float
    delta: float
    u_max_rad: float
    integrate_innovation: bool


@dataclass(frozen=True)
class KalmanParams:
    """Input noise variance ``q``, measurement noise variances ``r`` on [theta, v_d], and
    ``disturbance_q``: variance of an unmodelled acceleration disturbance on ``a`` per tick
    ((m/s^2)^2; drag mismatch, wind). The paper has none (0): the filter is then designed on
    the three states input noise excites (docs/design.md, "The Kalman filter's invariant mode").

    ``tilt_bias_tau_s`` (0: off, the paper's): the attitude loop's steady tilt error (what it loses
    of every command: a weak motor's torque it cannot trim, PX4's own tilt bias) learnt from the
    filter's attitude innovation over this time, and fed forward (the runtime's RM-ISMC,
    :class:`flightctl.control.fast.RmIsmcAxisTick`). A matched disturbance the switching term alone
    holds only up to its authority."""

    q: float
    r: tuple[float, float]
    disturbance_q: float
    tilt_bias_tau_s: float = 0.0


@dataclass(frozen=True)
class PidParams:
    """Method A: PID on the velocity error ``v - r`` (Table 2 gains are negative)."""

    kp: float
    ki: float
    kd: float
    derivative_on_measurement: bool


@dataclass(frozen=True)
class LqrIsmcParams:
    """Method B of ref. [28]: switching gain ``rho``, LQR weights ``r_l`` and diag ``q_l``."""

    rho: float
    r_l: float
    q_l: tuple[float, float, float]


@dataclass(frozen=True)
class EnvelopeParams:
    """The flight envelope: top speed and payload (mass) range the design must cover, and the
    leash the runtime keeps (distance from where flightctl took control, altitude band above
    the local origin, m)."""

    max_speed_mps: float
    mass_range_kg: tuple[float, float]
    max_distance_m: float = 200.0
    altitude_band_m: tuple[float, float] = (1.0, 120.0)


@dataclass(frozen=True)
class VerticalParams:
    """The vertical axis (optional ``[vertical]``; without it the altitude PI flies).

    ``controller``: ``"pi"`` (altitude P around a climb-rate PI, the runtime's default gains) or
    ``"rmismc"``: altitude P (``kp_z``, 1/s; ``ki_z`` 1/s^2 an integral, for a climb rate that
    disagrees with the altitude: PX4's EKF's drifts from its own altitude at speed) around RM-ISMC
    on the climb rate; either closes on the reported climb rate less its drift from the altitude's
    derivative, learnt over ``climb_blend_s`` (0: as reported; :class:`flightctl.runtime.vertical.ClimbRate`).
    For RM-ISMC the
    collective is eq. (5)'s input: ``u = thrust / hover_thrust - 1`` (dimensionless, the vertical
    acceleration it asks is ``g u``), its realised value the first-order lag ``k_thrust``,
    ``t_thrust_s`` (the motors' spin-up and the autopilot's thrust path), ``c_v`` the vertical
    drag (as eq. 5's ``2 C_v / m``), ``t_d_s`` the climb-rate measurement's lag, ``t_delay_s``
    a dead time; ``u_max`` the authority (a fraction of the hover thrust: 1.0, twice the hover
    thrust, so that a payload the hover thrust does not know of is still held; 0.4 fell with the
    +81.5 % payload unlearnt), ``c``/``delta`` the
    switching law, ``r_vz`` the climb rate's noise variance ((m/s)^2) and ``disturbance_q`` the
    filter's force state (c 4 and 0.02: a hover thrust 45 % short is caught within 3.6 m, the PI's
    5.4 m; c 1.5 and 0.002 sank 15 m; tests/unit/test_vertical.py); ``tune_step_mps`` the climb-rate step the reference is tuned on (shaped to
    0.9 ``u_max``: 1.25 m/s at 1.0 is the speed of 0.5 m/s at 0.4). The
    surface ``s`` and the reference shape are the horizontal ones (design checks stability).
    """

    controller: str = "pi"
    kp_z: float = 0.8
    ki_z: float = 0.0
    climb_blend_s: float = 0.0
    k_thrust: float = 1.0
    t_thrust_s: float = 0.08
    c_v: float = 0.25
    t_d_s: float = 0.2
    t_delay_s: float = 0.0
    u_max: float = 1.0
    c: float = 4.0
    delta: float = 0.2
    r_vz: float = 0.02
    disturbance_q: float = 0.02
    tune_step_mps: float = 1.25


VERTICAL_CONTROLLERS = ("pi", "rmismc")


@dataclass(frozen=True)
class Gains:
    """Everything a gains file holds."""

    name: str
    description: str
    loop_rate_hz: float
    model: ModelParams
    reference_model: ReferenceModelParams
    ismc: IsmcParams
    kalman: KalmanParams
    pid: PidParams
    lqr_ismc: LqrIsmcParams
    envelope: EnvelopeParams
    vertical: VerticalParams | None = None  # no [vertical]: the altitude PI

    @property
    def dt_s(self) -> float:
        """Controller period (s)."""
        return 1.0 / self.loop_rate_hz

    def with_model(self, **changes: float) -> "Gains":
        """A copy with some model parameters replaced (e.g. ``mass_kg=7.96``)."""
        return dataclasses.replace(self, model=dataclasses.replace(self.model, **changes))


# Field rules: (name, kind, check[, default]) with kind "float", "bool", "str" or "floatN" for a
# list of N floats, and check one of "pos" (> 0), "nonneg" (>= 0), "neg" (< 0), "line" (a string
# without line breaks), "choice" (a string of _CHOICES), "any". A field with a default may be left out
# of a file (the options added after the paper: the default is the paper's behaviour); every other
# field is required, and every section but _OPTIONAL_SECTIONS.
_SCHEMA: dict[str, tuple[type, list[tuple]]] = {
    "meta": (
        dict,
        # the name heads one-line messages (DesignError's, the CLI's): one line
        [("name", "str", "line"), ("description", "str", "any"), ("loop_rate_hz", "float", "pos")],
    ),
    "model": (
        ModelParams,
        [
            ("mass_kg", "float", "pos"),
            ("gravity_mps2", "float", "pos"),
            ("k_att", "float", "pos"),
            ("t_att_s", "float", "pos"),
            ("c_v", "float", "nonneg"),
            ("t_d_s", "float", "pos"),
            ("t_delay_s", "float", "nonneg", 0.0),
        ],
    ),
    "reference_model": (
        ReferenceModelParams,
        [
            ("k_m", "float4", "neg"),
            ("tune", "bool", "any", False),
            ("tune_margin", "float", "nonneg", 0.1),
            ("tune_step_mps", "float", "nonneg", 0.0),
            ("tune_mass_kg", "float", "nonneg", 0.0),
            ("feedforward", "bool", "any", False),
            ("hedge", "bool", "any", False),
        ],
    ),
    "ismc": (
        IsmcParams,
        [
            ("s", "float4", "any"),
            ("c", "float", "pos"),
            ("delta", "float", "pos"),
            ("u_max_rad", "float", "pos"),
            ("integrate_innovation", "bool", "any"),
        ],
    ),
    "kalman": (KalmanParams, [("q", "float", "pos"), ("r", "float2", "pos"), ("disturbance_q", "float", "nonneg"),
                              ("tilt_bias_tau_s", "float", "nonneg", 0.0)]),
    "pid": (
        PidParams,
        [
            ("kp", "float", "any"),
            ("ki", "float", "any"),
            ("kd", "float", "any"),
            ("derivative_on_measurement", "bool", "any"),
        ],
    ),
    "lqr_ismc": (
        LqrIsmcParams,
        [("rho", "float", "nonneg"), ("r_l", "float", "pos"), ("q_l", "float3", "nonneg")],
    ),
    "envelope": (
        EnvelopeParams,
        [("max_speed_mps", "float", "pos"), ("mass_range_kg", "float2", "pos"),
         ("max_distance_m", "float", "pos", 200.0), ("altitude_band_m", "float2", "any", (1.0, 120.0))],
    ),
    "vertical": (
        VerticalParams,
        [
            ("controller", "str", "choice", "pi"),
            ("kp_z", "float", "pos", 0.8),
            ("ki_z", "float", "nonneg", 0.0),
            ("climb_blend_s", "float", "nonneg", 0.0),
            ("k_thrust", "float", "pos", 1.0),
            ("t_thrust_s", "float", "pos", 0.08),
            ("c_v", "float", "nonneg", 0.25),
            ("t_d_s", "float", "pos", 0.2),
            ("t_delay_s", "float", "nonneg", 0.0),
            ("u_max", "float", "pos", 1.0),
            ("c", "float", "pos", 4.0),
            ("delta", "float", "pos", 0.2),
            ("r_vz", "float", "pos", 0.02),
            ("disturbance_q", "float", "nonneg", 0.02),
            ("tune_step_mps", "float", "pos", 1.25),
        ],
    ),
}
_OPTIONAL_SECTIONS = ("vertical",)
_CHOICES = {("vertical", "controller"): VERTICAL_CONTROLLERS}

# Physically sensible ranges: values outside are typos, not airframes.
_RANGES: dict[tuple[str, str], tuple[float, float]] = {
    ("meta", "loop_rate_hz"): (1.0, 1000.0),
    ("model", "mass_kg"): (0.05, 500.0),
    ("model", "gravity_mps2"): (1.0, 30.0),
    ("model", "k_att"): (0.1, 10.0),
    ("model", "t_att_s"): (0.005, 5.0),
    ("model", "t_d_s"): (0.001, 2.0),
    ("model", "t_delay_s"): (0.0, 1.0),
    ("reference_model", "tune_margin"): (0.0, 0.9),
    ("reference_model", "tune_step_mps"): (0.0, 50.0),
    ("reference_model", "tune_mass_kg"): (0.0, 500.0),
    ("ismc", "u_max_rad"): (0.01, 1.2),
    ("envelope", "max_speed_mps"): (0.1, 50.0),
    ("envelope", "max_distance_m"): (1.0, 100_000.0),
    ("envelope", "altitude_band_m"): (-1000.0, 10_000.0),
    ("kalman", "tilt_bias_tau_s"): (0.0, 60.0),
    ("vertical", "kp_z"): (0.05, 10.0),
    ("vertical", "ki_z"): (0.0, 5.0),
    ("vertical", "climb_blend_s"): (0.0, 60.0),
    ("vertical", "k_thrust"): (0.1, 10.0),
    ("vertical", "t_thrust_s"): (0.005, 5.0),
    ("vertical", "t_d_s"): (0.001, 2.0),
    ("vertical", "t_delay_s"): (0.0, 1.0),
    ("vertical", "u_max"): (0.05, 1.0),
    ("vertical", "tune_step_mps"): (0.05, 10.0),
}

_CHECK_TEXT = {"pos": "> 0", "nonneg": ">= 0", "neg": "< 0"}


def _fail(src: str, section: str, field: str, why: str) -> GainsError:
    return GainsError(f"{src}: [{section}] {field} {why}")


def _number(src: str, section: str, field: str, value: Any) -> float:
    # bool is an int in Python; a gain of `true` is a typo, not 1.0
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(src, section, field, f"must be a number (got {show_value(value)})")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond any double
        raise _fail(src, section, field, "must be finite (got an integer too large for a float)") from None
    if not math.isfinite(number):
        raise _fail(src, section, field, f"must be finite (got {value!r})")
    return number


def _field(src: str, section: str, field: str, kind: str, check: str, value: Any) -> Any:
    if kind == "str":
        if not isinstance(value, str):
            raise _fail(src, section, field, f"must be a string (got {show_value(value)})")
        if check == "line" and "".join(value.splitlines()) != value:  # no line break of any kind
            raise _fail(src, section, field, f"must be one line (got {show_value(value)})")
        choices = _CHOICES.get((section, field))
        if check == "choice" and value not in choices:
            raise _fail(src, section, field, f"must be one of {', '.join(choices)} (got {show_value(value)})")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise _fail(src, section, field, f"must be true or false (got {show_value(value)})")
        return value
    if kind == "float":
        values = [_number(src, section, field, value)]
    else:
        n = int(kind[len("float"):])
        if not isinstance(value, list) or len(value) != n:
            raise _fail(src, section, field, f"must be a list of {n} numbers (got {show_value(value)})")
        values = [_number(src, section, f"{field}[{i}]", v) for i, v in enumerate(value)]
    ok = {"pos": lambda x: x > 0, "nonneg": lambda x: x >= 0, "neg": lambda x: x < 0}
    if check in ok:
        for i, x in enumerate(values):
            if not ok[check](x):
                name = field if kind == "float" else f"{field}[{i}]"
                raise _fail(src, section, name, f"must be {_CHECK_TEXT[check]} (got {x:g})")
    lo_hi = _RANGES.get((section, field))
    if lo_hi is not None:
        lo, hi = lo_hi
        for x in values:
            if not lo <= x <= hi:
                raise _fail(src, section, field, f"must be in [{lo:g}, {hi:g}] (got {x:g})")
    return values[0] if kind == "float" else tuple(values)


def gains_from_dict(doc: dict[str, Any], src: str = "<gains>") -> Gains:
    """Validate a parsed gains document and build :class:`Gains`; raises :class:`GainsError`."""
    if not isinstance(doc, dict):
        raise GainsError(f"{src}: not a TOML table")
    unknown = sorted(set(doc) - set(_SCHEMA))
    if unknown:
        raise GainsError(f"{src}: unknown section [{show_key(unknown[0])}]")
    parts: dict[str, Any] = {}
    for section, (cls, fields) in _SCHEMA.items():
        table = doc.get(section)
        if table is None and section in _OPTIONAL_SECTIONS:
            continue
        if not isinstance(table, dict):
            raise GainsError(f"{src}: missing section [{section}]")
        names = {rule[0] for rule in fields}
        extra = sorted(set(table) - names)
        if extra:
            raise _fail(src, section, show_key(extra[0]), "is not a known field")
        values = {}
        for field, kind, check, *default in fields:
            if field not in table:
                if default:
                    values[field] = default[0]
                    continue
                raise _fail(src, section, field, "is missing")
            values[field] = _field(src, section, field, kind, check, table[field])
        parts[section] = values if cls is dict else cls(**values)
    meta = parts.pop("meta")
    gains = Gains(**meta, **parts)
    _check_design_sanity(gains, src)
    return gains


def _check_design_sanity(gains: Gains, src: str) -> None:
    k0, k1, k2, k3 = gains.reference_model.k_m
    a_m = np.array([[k0, 0.0, 0.0], [k1, k2, k3], [0.0, 1.0, 0.0]])
    poles = np.linalg.eigvals(a_m)
    if np.max(poles.real) >= 0.0:
        raise _fail(src, "reference_model", "k_m", f"gives an unstable A_m (poles {poles.round(3).tolist()})")
    lo, hi = gains.envelope.mass_range_kg
    if lo > hi:
        raise _fail(src, "envelope", "mass_range_kg", f"must be [low, high] (got [{lo:g}, {hi:g}])")
    lo, hi = gains.envelope.altitude_band_m
    if lo >= hi:
        raise _fail(src, "envelope", "altitude_band_m", f"must be [low, high] with low < high (got [{lo:g}, {hi:g}])")
    if gains.ismc.s[3] == 0.0:
        # S B_s = s0 K/T + s1 g K/T; the integral weight is what makes it integral SMC
        raise _fail(src, "ismc", "s[3]", "must be non-zero (integral term of the sliding surface)")


def builtin_gains_dir() -> Path:
    """Where the shipped gains files are (the repository's ``gains/``, installed as package data)."""
    import flightctl.builtin_gains as pkg

    return Path(pkg.__file__).resolve().parent


def builtin_gains_names() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in builtin_gains_dir().glob("*.toml")))


def resolve_gains(name_or_path: str | Path) -> Path:
    """A gains file given as a path (read as given) or as the name of a shipped file
    (``hexa960``, ``hexa960.toml``, or the README's ``gains/hexa960.toml`` where no such file is
    in the current directory): found from any directory. Raises :class:`GainsError`."""
    path = Path(name_or_path)
    shipped_form = len(path.parts) == 1 or (len(path.parts) == 2 and path.parts[0] == "gains")
    if path.exists() or not shipped_form:
        return path
    builtin = builtin_gains_dir() / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
    if builtin.exists():
        return builtin
    raise GainsError(f"{name_or_path}: no such gains file (give a path, or one of {', '.join(builtin_gains_names())})")


def load_gains(path: str | Path) -> Gains:
    """Read and validate a gains TOML file (a path, or a shipped file's name, see
    :func:`resolve_gains`); raises :class:`GainsError` with a one-line reason."""
    path = resolve_gains(path)
    src = str(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise GainsError(f"{src}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GainsError(f"{src}: cannot read ({exc.__class__.__name__})") from None
    try:
        doc = tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, and an integer past Python's 4300-digit limit
        raise GainsError(f"{src}: not valid TOML ({exc})") from None
    except RecursionError:  # arrays or inline tables nested hundreds deep
        raise GainsError(f"{src}: not valid TOML (nested too deeply)") from None
    return gains_from_dict(doc, src)


def gains_to_dict(gains: Gains) -> dict[str, Any]:
    """The TOML document of ``gains`` (inverse of :func:`gains_from_dict`)."""

    def table(obj: Any) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(obj).items()}

    doc = {
        "meta": {"name": gains.name, "description": gains.description, "loop_rate_hz": gains.loop_rate_hz},
        "model": table(gains.model),
        "reference_model": table(gains.reference_model),
        "ismc": table(gains.ismc),
        "kalman": table(gains.kalman),
        "pid": table(gains.pid),
        "lqr_ismc": table(gains.lqr_ismc),
        "envelope": table(gains.envelope),
    }
    if gains.vertical is not None:
        doc["vertical"] = table(gains.vertical)
    return doc


def dump_gains(gains: Gains, path: str | Path, header: str = "") -> None:
    """Write ``gains`` as a TOML file (``header`` lines become leading comments)."""
    text = tomli_w.dumps(gains_to_dict(gains))
    comments = "".join(f"# {line}\n" for line in header.splitlines())
    Path(path).write_text(comments + text, encoding="utf-8")
