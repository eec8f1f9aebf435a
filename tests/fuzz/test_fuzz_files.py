"""Gains, vehicle and mission files under hostile content: only their documented one-line errors.

* Gains: ``load_gains(path)`` and ``gains_from_dict(doc)`` on mutations of every shipped file in
  gains/ (wrong types, missing and extra sections and fields, NaN/inf through TOML's nan/inf
  literals, huge and negative numbers), damaged TOML text, TOML-like junk and random bytes:
  a Gains with finite numbers, or one line of ``GainsError``. ``design(gains)`` on whatever
  loads (and on gains drawn inside the schema's ranges, extremes included): a Design or one line
  of ``DesignError``.
* Vehicle: ``sitl.physics.config.load_vehicle(path)`` / ``config_from_dict`` on mutations of
  sitl/vehicles/hexa960.toml: a VehicleConfig or one line of ``VehicleFileError``.
* Mission: ``load_mission(path)`` / ``mission_from_dict(doc)`` on mutations of the built-in
  missions and of documents using every segment kind: a Mission whose targets are finite, or
  one line of ``MissionError``.
* Fault scenarios: ``sitl.faults.scenario.load_scenario(path)`` / ``scenario_from_dict`` on mutations
  of every shipped file in faults/: a Scenario whose times and parameters are finite (a
  duration may be inf: until the end), or one line of ``FaultFileError``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st

from flightctl.builtin_missions import NAMES as MISSION_NAMES
from flightctl.builtin_missions import builtin_path
from flightctl.design import DesignError, design
from flightctl.gains import GainsError, builtin_gains_dir, gains_from_dict, load_gains
from flightctl.mission import Mission, MissionError, load_mission, mission_from_dict
from flightctl.fault_campaign import builtin_faults_dir
from sitl.faults.scenario import FaultFileError, Scenario, load_scenario, scenario_from_dict
from sitl.physics.config import DEFAULT_VEHICLE, VehicleConfig, VehicleFileError, config_from_dict, load_vehicle

from .conftest import finite, fuzz_settings, fuzz_target, one_line_error
from .toml_docs import file_bytes, mutated_doc, schema_names


def _read(path: Path) -> tuple[dict, str]:
    text = path.read_text(encoding="utf-8")
    return tomllib.loads(text), text


GAINS_FILES = sorted(builtin_gains_dir().glob("*.toml"))
GAINS_BASES = [_read(p) for p in GAINS_FILES]
GAINS_NAMES = sorted({n for doc, _ in GAINS_BASES for n in schema_names(doc)})
VEHICLE_BASE = _read(DEFAULT_VEHICLE)
VEHICLE_NAMES = schema_names(VEHICLE_BASE[0])
EVERY_KIND_MISSION = {"name": "all", "segment": [
    {"kind": "velocity", "duration_s": 2.0, "velocity_ned_mps": [1.0, -2.0]},
    {"kind": "sine", "duration_s": 3.0, "axis": "east", "amplitude_mps": 1.5, "period_s": 2.0},
    {"kind": "hold", "duration_s": 1},
    {"kind": "position", "duration_s": 5.0, "position_ned_m": [3.0, 4.0], "kp_per_s": 0.9, "max_speed_mps": 2.0},
]}
MISSION_BASES = [_read(builtin_path(n)) for n in MISSION_NAMES]
MISSION_BASES.append((EVERY_KIND_MISSION, __import__("tomli_w").dumps(EVERY_KIND_MISSION)))
FAULT_BASES = [_read(p) for p in sorted(builtin_faults_dir().glob("*.toml"))]
FAULT_NAMES = sorted({n for doc, _ in FAULT_BASES for n in schema_names(doc)} | {"fault", "flight", "kind"})
MISSION_NAMES_ALL = sorted({n for doc, _ in MISSION_BASES for n in schema_names(doc)}
                           | {"velocity", "sine", "hold", "position", "north", "east", "kind"})


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """One file path reused by every example of a test (rewritten each time)."""
    return tmp_path_factory.mktemp("fuzz-files") / "input.toml"


def _numbers(obj):
    """Every number in a (nested) dataclass, for the finiteness checks."""
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            yield from _numbers(getattr(obj, f.name))
    elif isinstance(obj, (tuple, list)):
        for v in obj:
            yield from _numbers(v)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield obj


# ------------------------------------------------------------------------------ gains and design


def _check_design(gains) -> None:
    try:
        d = design(gains)
    except DesignError as exc:
        one_line_error(exc, DesignError)
        event("design: DesignError")
        return
    event("design: a Design")
    for name, m in (("Kalman M", d.kalman.m), ("S", d.surface.s), ("LQR F", d.lqr.f), ("K2", d.reference.k2),
                    ("Phi_m", d.reference.phi_m)):
        assert np.all(np.isfinite(m)), f"design() returned a non-finite {name} instead of a DesignError: {m}"


def _check_gains_result(load) -> None:
    try:
        gains = load()
    except GainsError as exc:
        one_line_error(exc, GainsError)
        event("gains: GainsError")
        return
    assert all(finite(x) for x in _numbers(gains)), gains
    _check_design(gains)


@st.composite
def gains_input(draw):
    doc, text = draw(st.sampled_from(GAINS_BASES))
    return draw(file_bytes(doc, text, GAINS_NAMES))


@fuzz_settings("gains")
@given(data=gains_input(), as_dict=st.booleans())
@fuzz_target("gains")
def test_gains_files_load_or_refuse_in_one_line(scratch, data, as_dict):
    scratch.write_bytes(data)
    _check_gains_result(lambda: load_gains(scratch))
    if as_dict:  # the same document through gains_from_dict, where it parses
        try:
            doc = tomllib.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError, ValueError, RecursionError):
            return  # not a TOML document: load_gains above had to refuse it, and did
        _check_gains_result(lambda: gains_from_dict(doc, "fuzz"))


def _pos(lo=1e-300, hi=1e300):
    return st.floats(lo, hi) | st.sampled_from([lo, hi, 1e-9, 1.0])


@st.composite
def gains_in_schema(draw):
    """A gains document whose every field passes the type, sign and range rules (extremes
    included), so design() sees values no shipped file has."""
    doc, _ = draw(st.sampled_from(GAINS_BASES))
    doc = {k: dict(v) for k, v in doc.items()}
    neg = st.floats(-1e6, -1e-6) | st.sampled_from([-1e-300, -1e300])
    anyf = st.floats(-1e6, 1e6) | st.sampled_from([0.0, -1e300, 1e300, 1e-300])
    m = doc["model"]
    m.update(mass_kg=draw(st.floats(0.05, 500.0)), gravity_mps2=draw(st.floats(1.0, 30.0)),
             k_att=draw(st.floats(0.1, 10.0)), t_att_s=draw(st.floats(0.005, 5.0)),
             c_v=draw(st.floats(0.0, 1e6) | st.just(0.0)), t_d_s=draw(st.floats(0.001, 2.0)))
    doc["meta"]["loop_rate_hz"] = draw(st.floats(1.0, 1000.0))
    doc["meta"]["name"] = draw(st.sampled_from(["x", "", "a\nb", "a\rb", "\u2028"]) | st.text(max_size=12))
    if draw(st.booleans()):
        doc["reference_model"]["k_m"] = [draw(neg) for _ in range(4)]
    if draw(st.booleans()):
        doc["ismc"].update(s=[draw(anyf) for _ in range(4)], c=draw(_pos()), delta=draw(_pos()),
                           u_max_rad=draw(st.floats(0.01, 1.2)))
    if draw(st.booleans()):
        doc["kalman"].update(q=draw(_pos()), r=[draw(_pos()), draw(_pos())],
                             disturbance_q=draw(st.just(0.0) | _pos()))
    if draw(st.booleans()):
        doc["lqr_ismc"].update(rho=draw(st.just(0.0) | _pos()), r_l=draw(_pos()),
                               q_l=[draw(st.just(0.0) | _pos()) for _ in range(3)])
    lo = draw(st.floats(1e-3, 1e3))
    doc["envelope"].update(max_speed_mps=draw(st.floats(0.1, 50.0)), mass_range_kg=[lo, lo * draw(st.floats(1.0, 10.0))])
    return doc


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy overflows on 1e300 gains: expected, then refused
@fuzz_settings("design")
@given(doc=gains_in_schema())
@fuzz_target("design")
def test_design_of_in_range_gains_gives_a_design_or_one_line(doc):
    _check_gains_result(lambda: gains_from_dict(doc, "fuzz"))


# ------------------------------------------------------------------------------ vehicle files


def _check_vehicle_result(load) -> None:
    try:
        cfg = load()
    except VehicleFileError as exc:
        one_line_error(exc, VehicleFileError)
        event("vehicle: VehicleFileError")
        return
    event("vehicle: a VehicleConfig")
    assert isinstance(cfg, VehicleConfig)
    assert all(finite(x) for x in _numbers(cfg)), cfg


@fuzz_settings("vehicle")
@given(data=file_bytes(*VEHICLE_BASE, VEHICLE_NAMES), as_dict=st.booleans())
@fuzz_target("vehicle")
def test_vehicle_files_load_or_refuse_in_one_line(scratch, data, as_dict):
    scratch.write_bytes(data)
    _check_vehicle_result(lambda: load_vehicle(scratch))
    if as_dict:
        try:
            doc = tomllib.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError, ValueError, RecursionError):
            return
        _check_vehicle_result(lambda: config_from_dict(doc, "fuzz.toml"))


# ------------------------------------------------------------------------------ mission files


def _check_mission(load) -> None:
    try:
        mission = load()
    except MissionError as exc:
        one_line_error(exc, MissionError)
        event("mission: MissionError")
        return
    event("mission: a Mission")
    assert isinstance(mission, Mission) and mission.segments and isinstance(mission.name, str)
    assert finite(mission.duration_s) and mission.duration_s > 0
    for t in (0.0, mission.duration_s / 3, mission.duration_s * 0.99, mission.duration_s + 1):
        assert finite(*mission.target(t)) and finite(*mission.target(t, (1e4, -1e4)))


@st.composite
def mission_input(draw):
    doc, text = draw(st.sampled_from(MISSION_BASES))
    return draw(file_bytes(doc, text, MISSION_NAMES_ALL))


@fuzz_settings("mission")
@given(data=mission_input(), doc=st.sampled_from(MISSION_BASES).flatmap(
    lambda base: mutated_doc(base[0], MISSION_NAMES_ALL)))
@fuzz_target("mission")
def test_mission_files_load_or_refuse_in_one_line(scratch, data, doc):
    scratch.write_bytes(data)
    _check_mission(lambda: load_mission(scratch))
    _check_mission(lambda: mission_from_dict(doc, "fuzz.toml"))


# ------------------------------------------------------------------------------ fault scenarios


def _check_scenario(load) -> None:
    try:
        scenario = load()
    except FaultFileError as exc:
        one_line_error(exc, FaultFileError)
        event("faults: FaultFileError")
        return
    event("faults: a Scenario")
    assert isinstance(scenario, Scenario) and scenario.faults and isinstance(scenario.name, str)
    for fault in scenario.faults:
        assert finite(fault.start_s) and fault.start_s >= 0 and fault.duration_s > 0, fault
        assert not math.isnan(fault.duration_s), fault
        for value in fault.params.values():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                assert finite(value), fault


@st.composite
def fault_input(draw):
    doc, text = draw(st.sampled_from(FAULT_BASES))
    return draw(file_bytes(doc, text, FAULT_NAMES))


@fuzz_settings("faults")
@given(data=fault_input(), doc=st.sampled_from(FAULT_BASES).flatmap(
    lambda base: mutated_doc(base[0], FAULT_NAMES)))
@fuzz_target("faults")
def test_fault_files_load_or_refuse_in_one_line(scratch, data, doc):
    scratch.write_bytes(data)
    _check_scenario(lambda: load_scenario(scratch))
    _check_scenario(lambda: scenario_from_dict(doc, "fuzz.toml"))


# What the fuzzer found (each escaped as a bare ValueError, OverflowError, RecursionError or
# UnicodeDecodeError before the fix), pinned here so CI checks them whatever it samples.
FOUND = {
    "nested inline tables": lambda v: "{a = " * 400 + "1" + "}" * 400,
    "integer past Python's 4300 digits": lambda v: "9" * 4301,
    "integer past a double": lambda v: "9" * 400,
    "hex integer too long to print": lambda v: "0x" + "f" * 4000,
    "list of the wrong length holding one": lambda v: "[0x" + "f" * 4000 + "]",
}


def _first_number_replaced(text: str, new: str) -> str:
    import re

    m = re.search(r"(?m)^(\w+ = )(-?\d[\d.]*)\s*(#.*)?$", text)
    return text[: m.start(2)] + new + text[m.end(2):]


LOADERS = {
    "gains": (GAINS_BASES[0][1], load_gains, GainsError),
    "vehicle": (VEHICLE_BASE[1], load_vehicle, VehicleFileError),
    "mission": (MISSION_BASES[0][1], load_mission, MissionError),
    "faults": (FAULT_BASES[0][1], load_scenario, FaultFileError),
}


@pytest.mark.parametrize("case", sorted(FOUND))
@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_found_toml_crashes_are_one_line_errors(scratch, kind, case):
    text, load, error = LOADERS[kind]
    scratch.write_text(_first_number_replaced(text, FOUND[case](text)), encoding="utf-8")
    with pytest.raises(error) as err:
        load(scratch)
    one_line_error(err.value, error)


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_a_file_that_is_not_utf8_is_a_one_line_error(scratch, kind):
    _, load, error = LOADERS[kind]
    scratch.write_bytes(b"\x80name = 1\n")
    with pytest.raises(error) as err:
        load(scratch)
    one_line_error(err.value, error)


LINE_BREAK_KEYS = {  # (kind, what): the file's text with a key holding a line break
    ("gains", "section"): lambda t: t + '\n["a\\nb"]\nx = 1\n',
    ("gains", "field"): lambda t: t.replace("[model]", '[model]\n"c\\u2028d" = 1', 1),
    ("vehicle", "section"): lambda t: t + '\n["a\\nb"]\nx = 1\n',
    ("vehicle", "field"): lambda t: t.replace("[body]", '[body]\n"c\\rd" = 1', 1),
    ("mission", "field"): lambda t: t + '\n[[segment]]\nkind = "hold"\nduration_s = 1\n"a\\nb" = 2\n',
    ("faults", "section"): lambda t: '"a\\rb" = 1\n' + t,
    ("faults", "field"): lambda t: t.replace("[[fault]]", '[[fault]]\n"c\\nd" = 1', 1),
}


@pytest.mark.parametrize("kind, what", sorted(LINE_BREAK_KEYS))
def test_a_key_with_a_line_break_is_named_on_one_line(scratch, kind, what):
    """Found by the bench: an unknown section or field named "a\\nb" (TOML's quoted keys) put a
    line break into the error message."""
    text, load, error = LOADERS[kind]
    scratch.write_text(LINE_BREAK_KEYS[kind, what](text), encoding="utf-8")
    with pytest.raises(error) as err:
        load(scratch)
    one_line_error(err.value, error)


def test_a_gains_name_with_a_line_break_is_refused(scratch):
    """Found by the fuzzer: [meta] name = "a\\nb" loaded, and DesignError's message (which
    starts with the name) was two lines."""
    text = GAINS_BASES[0][1]
    scratch.write_text(text.replace('name = "hexa960"', 'name = "a\\u2028b"', 1), encoding="utf-8")
    with pytest.raises(GainsError, match="name must be one line") as err:
        load_gains(scratch)
    one_line_error(err.value, GainsError)


def test_checks_can_fail():
    """The property's checks reject what they must: a second exception type, a two-line error."""
    with pytest.raises(AssertionError):
        one_line_error(ValueError("x"), GainsError)
    with pytest.raises(AssertionError):
        one_line_error(GainsError("a\nb"), GainsError)
    assert not finite(math.nan)
