"""The gains file's schema: every section's fields with their kind, sign, default and range, and
the checks that turn a parsed TOML document into :class:`~flightctl.gains.params.Gains` (and back)
or refuse it with a one-line :class:`~flightctl.gains.params.GainsError` naming the file and the field.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from flightctl.gains.params import (VERTICAL_CONTROLLERS, EnvelopeParams, Gains, GainsError, IsmcParams,
                                    KalmanParams, LqrIsmcParams, ModelParams, PidParams, ReferenceModelParams,
                                    VerticalParams)
from flightctl.messages import show_key, show_value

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
                              ("tilt_bias_tau_s", "float", "nonneg", 0.0), ("hover_r_v", "float", "nonneg", 0.0)]),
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
    ("kalman", "hover_r_v"): (0.0, 1000.0),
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
