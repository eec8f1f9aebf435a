"""Live commands (docs/mqtt.md): every command accepted when valid, every bad one refused with a
reason that names what was wrong; rate limit, HMAC, replay; never an exception, whatever arrives."""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import inspect
import json
import math
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightctl import __version__
from flightctl.builtin_missions import NAMES, builtin_path
from flightctl.control.base import CONTROLLERS
from flightctl.gains import load_gains
from flightctl.jsonio import dumps
from flightctl.leash import Leash, stopping_distance_m, velocity_reach_m
from flightctl.mission import Mission, load_mission
from flightctl.runtime.port import FlightSnapshot
from flightctl.service.commands import (
    CATEGORIES,
    DEFAULT_LEASH,
    Command,
    CommandChecker,
    CommandKeyError,
    Envelope,
    FlightView,
    Refusal,
    ack,
    load_command_key,
    sign_command,
)
from flightctl.service.live import CommandHandler, LiveService
from flightctl.service.mqtt import MqttService, MqttUrlError, parse_mqtt_url

KEY = bytes(range(32))
VEHICLE = "veh1"
NOW_UNIX_S = 1765790000.0
DRAG_TILT_RAD_PER_MPS = 0.05  # test envelope: tilt grows linearly with speed
ENVELOPE = Envelope(max_speed_mps=6.25, max_tilt_rad=0.25, steady_tilt_rad=lambda v: DRAG_TILT_RAD_PER_MPS * v)


@pytest.fixture
def flight():
    return FlightView(state="mission", hovering=True, controller="rmismc")


@pytest.fixture
def checker():
    return CommandChecker(ENVELOPE)


@pytest.fixture
def signed_checker():
    return CommandChecker(ENVELOPE, key=KEY, vehicle_id=VEHICLE)


def raw(doc) -> bytes:
    return json.dumps(doc).encode("utf-8")


def check(checker, doc_or_bytes, flight, now_mono_s=0.0, now_unix_s=NOW_UNIX_S):
    payload = doc_or_bytes if isinstance(doc_or_bytes, bytes) else raw(doc_or_bytes)
    return checker.check(payload, now_unix_s, now_mono_s, flight)


def refused(result, *words):
    """A Refusal whose one-line reason contains every word."""
    assert isinstance(result, Refusal), result
    assert "\n" not in result.reason
    for w in words:
        assert w in result.reason, (w, result.reason)
    return result


def inline_mission(vn_mps=2.0):
    return {"name": "box", "segment": [
        {"kind": "velocity", "duration_s": 5, "velocity_ned_mps": [vn_mps, 0.0]},
        {"kind": "sine", "duration_s": 10, "axis": "east", "amplitude_mps": 1.5, "period_s": 5.0},
        {"kind": "hold", "duration_s": 2},
    ]}


# ---------------------------------------------------------------- accepted


def test_velocity_accepted_with_its_fields(checker, flight):
    r = check(checker, {"id": "a1", "command": "velocity", "vn_mps": 3, "ve_mps": -1.5, "hold_s": 2.5}, flight)
    assert r == Command(id="a1", command="velocity", vn_mps=3.0, ve_mps=-1.5, hold_s=2.5)
    assert isinstance(r.vn_mps, float)


def test_velocity_hold_defaults_to_one_second(checker, flight):
    r = check(checker, {"id": 1, "command": "velocity", "vn_mps": 0.0, "ve_mps": 1.0}, flight)
    assert isinstance(r, Command) and r.hold_s == 1.0


@pytest.mark.parametrize("name", ["hold", "land", "abort"])
def test_plain_commands_accepted(checker, flight, name):
    assert check(checker, {"id": 7, "command": name}, flight) == Command(id=7, command=name)


# the shipped missions a remote command may name: all but the tune's open-loop doublets (refused below)
REMOTE_NAMES = tuple(n for n in NAMES if not load_mission(builtin_path(n)).has_attitude)
assert "tune_doublets" in NAMES and "tune_doublets" not in REMOTE_NAMES


@pytest.mark.parametrize("name", REMOTE_NAMES)
def test_builtin_mission_accepted(flight, name):
    r = check(CommandChecker(Envelope(10.0, 1.0, lambda v: 0.0)), {"id": 2, "command": "mission", "name": name}, flight)
    assert isinstance(r, Command) and r.command == "mission"
    assert isinstance(r.mission, Mission) and r.mission.name == name


def test_inline_mission_accepted(checker, flight):
    r = check(checker, {"id": 3, "command": "mission", "mission": inline_mission()}, flight)
    assert isinstance(r, Command) and r.mission.name == "box"
    assert [s.kind for s in r.mission.segments] == ["velocity", "sine", "hold"]
    assert r.mission.segments[0].velocity_ned_mps == (2.0, 0.0)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_controller_accepted_while_hovering_even_the_one_flying(checker, flight, controller):
    r = check(checker, {"id": 4, "command": "controller", "controller": controller}, flight)
    assert r == Command(id=4, command="controller", controller=controller)


def test_ids_at_the_limits_accepted(checker, flight):
    for ident in ["x", "x" * 64, 2**63 - 1, -(2**63), 0]:
        assert check(checker, {"id": ident, "command": "hold"}, flight).id == ident


def test_ack_of_accepted_and_refused(checker, flight):
    ok = check(checker, {"id": "k", "command": "hold"}, flight)
    assert ack(ok, 12.5) == {"id": "k", "ok": True, "reason": "", "command": "hold", "t_unix_s": 12.5}
    bad = check(checker, {"id": "k", "command": "velocity", "vn_mps": 1}, flight)
    a = ack(bad, 13.0)
    assert a["ok"] is False and a["id"] == "k" and a["command"] == "velocity" and "ve_mps" in a["reason"]
    json.dumps(a, allow_nan=False)  # the ack itself is valid JSON


# ---------------------------------------------------------------- refused: payload and JSON


@pytest.mark.parametrize("payload, words", [
    (b"{not json", ["not valid JSON"]),
    (b"", ["not valid JSON"]),
    (b"[1, 2]", ["JSON object", "array"]),
    (b'"hold"', ["JSON object", "string"]),
    (b'{"id": 1, "command": "velocity", "vn_mps": NaN, "ve_mps": 0}', ["NaN"]),
    (b'{"id": 1, "command": "velocity", "vn_mps": Infinity, "ve_mps": 0}', ["Infinity"]),
    (b'{"id": 1, "command": "velocity", "vn_mps": -Infinity, "ve_mps": 0}', ["-Infinity"]),
    (b'{"id": 1, "command": "velocity", "vn_mps": 1e999, "ve_mps": 0}', ["1e999", "not finite"]),
    (b'{"id": 1, "command": "velocity", "vn_mps": -1e999, "ve_mps": 0}', ["-1e999", "not finite"]),
    (b'{"id": 1, "command": "hold", "command": "abort"}', ["duplicate field", "command"]),
    (b"\xff\xfe{}", ["UTF-8"]),
    (b"[" * 5000, ["nested"]),
    (b'{"id": 1, "command": "hold", "x": ' + b"[" * 40 + b"]" * 40 + b"}", ["nested deeper than 32"]),
])
def test_malformed_payload_refused(checker, flight, payload, words):
    r = refused(check(checker, payload, flight), *words)
    assert r.id is None


def test_oversized_payload_refused(checker, flight):
    doc = {"id": 1, "command": "hold"}
    padded = raw(doc)[:-1] + b" " * 9000 + b"}"
    refused(check(checker, padded, flight), "9", "bytes", "8192")
    assert checker.stats["size"] == 1


# ---------------------------------------------------------------- refused: schema


@pytest.mark.parametrize("doc, words", [
    ({"command": "hold"}, ["id is missing"]),
    ({"id": "", "command": "hold"}, ["id", "1-64"]),
    ({"id": "x" * 65, "command": "hold"}, ["id is 65 characters", "1-64"]),
    ({"id": True, "command": "hold"}, ["id must be", "true"]),
    ({"id": 1.5, "command": "hold"}, ["id must be", "1.5"]),
    ({"id": 2**63, "command": "hold"}, ["64-bit"]),
    ({"id": None, "command": "hold"}, ["id must be", "null"]),
])
def test_bad_id_refused_without_id(checker, flight, doc, words):
    r = refused(check(checker, doc, flight), *words)
    assert r.id is None
    assert checker.stats["schema"] == 1


@pytest.mark.parametrize("doc, words", [
    ({"id": 1}, ["command is missing"]),
    ({"id": 1, "command": "fly"}, ['"fly"', "not one of", "velocity"]),
    ({"id": 1, "command": 3}, ["command 3", "not one of"]),
    ({"id": 1, "command": "hold", "vn_mps": 1.0}, ["unknown field", '"vn_mps"', "hold"]),
    ({"id": 1, "command": "velocity", "vn_mps": 1, "ve_mps": 0, "alt_m": 5}, ["unknown field", '"alt_m"']),
    ({"id": 1, "command": "abort", "ts": 5}, ["unknown field", '"ts"']),
    ({"id": 1, "command": "velocity", "ve_mps": 0}, ["vn_mps is missing"]),
    ({"id": 1, "command": "velocity", "vn_mps": 0}, ["ve_mps is missing"]),
    ({"id": 1, "command": "velocity", "vn_mps": "1", "ve_mps": 0}, ["vn_mps must be a finite number", '"1"']),
    ({"id": 1, "command": "velocity", "vn_mps": True, "ve_mps": 0}, ["vn_mps must be a finite number", "true"]),
    ({"id": 1, "command": "velocity", "vn_mps": 0, "ve_mps": [1]}, ["ve_mps must be a finite number"]),
    ({"id": 1, "command": "velocity", "vn_mps": 0, "ve_mps": 0, "hold_s": False}, ["hold_s must be a finite number"]),
    ({"id": 1, "command": "velocity", "vn_mps": 0, "ve_mps": 0, "hold_s": 0.05}, ["hold_s must be in [0.1, 10] s", "0.05"]),
    ({"id": 1, "command": "velocity", "vn_mps": 0, "ve_mps": 0, "hold_s": 10.5}, ["hold_s must be in [0.1, 10] s", "10.5"]),
    ({"id": 1, "command": "controller"}, ["controller is missing"]),
    ({"id": 1, "command": "controller", "controller": "mpc"}, ['"mpc"', "rmismc, pid, lqr-ismc"]),
    ({"id": 1, "command": "mission"}, ["exactly one of name", "neither"]),
    ({"id": 1, "command": "mission", "name": "hover", "mission": inline_mission()}, ["exactly one", "both"]),
    ({"id": 1, "command": "mission", "name": "loop"}, ["built-in", "hover, px4_compare", '"loop"']),
    ({"id": 1, "command": "mission", "mission": []}, ["mission must be an object"]),
    ({"id": 1, "command": "mission", "mission": {"segment": [], "x": 1}}, ["unknown field", '"x"']),
])
def test_schema_refused_with_reason(checker, flight, doc, words):
    r = refused(check(checker, doc, flight), *words)
    assert r.id == 1
    assert checker.stats == {**checker.stats, "received": 1, "refused": 1, "schema": 1, "accepted": 0}


@pytest.mark.parametrize("segment, words", [
    ({"kind": "velocity", "duration_s": 5}, ["segment 1 velocity_ned_mps must be [north, east]"]),
    ({"kind": "velocity", "duration_s": 0, "velocity_ned_mps": [1, 0]}, ["duration_s must be in"]),
    ({"kind": "warp", "duration_s": 5}, ["kind must be one of"]),
    ({"kind": "hold", "duration_s": 5, "axis": "east"}, ["field axis is not used"]),
])
def test_bad_inline_mission_refused_with_mission_error_text(checker, flight, segment, words):
    r = refused(check(checker, {"id": 9, "command": "mission", "mission": {"segment": [segment]}}, flight), *words)
    assert r.reason.startswith("mission: segment 1")
    assert r.command == "mission"


def test_inline_mission_without_segments_refused(checker, flight):
    refused(check(checker, {"id": 9, "command": "mission", "mission": {"name": "x"}}, flight), "segment")


# ---------------------------------------------------------------- refused: envelope


def test_speed_over_envelope_refused_with_number_and_limit(flight):
    checker = CommandChecker(Envelope(max_speed_mps=6.25, max_tilt_rad=1.0, steady_tilt_rad=lambda v: 0.1 * v))
    refused(check(checker, {"id": 1, "command": "velocity", "vn_mps": 5.0, "ve_mps": 5.0}, flight),
                "7.071", "max_speed_mps 6.25")
    assert checker.stats["envelope"] == 1
    # at the limit is inside
    assert isinstance(check(checker, {"id": 2, "command": "velocity", "vn_mps": 0, "ve_mps": -6.25}, flight), Command)


def test_speed_just_over_the_limit_shows_enough_digits(checker, flight):
    r = refused(check(checker, {"id": 1, "command": "velocity", "vn_mps": 6.2501, "ve_mps": 0}, flight))
    assert "6.2501" in r.reason and "6.25" in r.reason


def test_tilt_over_envelope_refused():
    # tilt 0.05 rad per m/s, limit 0.25 rad: 5 m/s is fine, 5.5 m/s (under the speed limit) is not
    c = CommandChecker(ENVELOPE)
    flying = FlightView("mission", True, "rmismc")
    assert isinstance(check(c, {"id": 1, "command": "velocity", "vn_mps": 3, "ve_mps": 4}, flying), Command)
    r = refused(check(c, {"id": 2, "command": "velocity", "vn_mps": 5.5, "ve_mps": 0}, flying),
                "5.5 m/s", "steady tilt of 0.275 rad", "tilt limit 0.25 rad")
    assert r.id == 2 and c.stats["envelope"] == 1


def test_mission_over_the_speed_envelope_refused(flight):
    slow = CommandChecker(Envelope(max_speed_mps=4.0, max_tilt_rad=1.0, steady_tilt_rad=lambda v: 0.0))
    refused(check(slow, {"id": 1, "command": "mission", "name": "steps"}, flight),
            "segment 1 velocity_ned_mps 5 m/s", "max_speed_mps 4")
    refused(check(slow, {"id": 2, "command": "mission", "mission": inline_mission(vn_mps=4.5)}, flight),
            '"box"', "segment 1", "4.5 m/s")
    sine = {"segment": [{"kind": "sine", "duration_s": 10, "amplitude_mps": 4.2, "period_s": 5.0}]}
    refused(check(slow, {"id": 3, "command": "mission", "mission": sine}, flight), "amplitude_mps 4.2 m/s")
    fast_hold = {"segment": [{"kind": "position", "duration_s": 10, "max_speed_mps": 6.0}]}
    refused(check(slow, {"id": 4, "command": "mission", "mission": fast_hold}, flight), "max_speed_mps 6 m/s")
    assert slow.stats["envelope"] == 4
    assert isinstance(check(slow, {"id": 5, "command": "mission", "name": "hover"}, flight), Command)


def test_envelope_from_the_sitl_gains_file():
    gains = load_gains("sitl_hexa960")
    env = Envelope.from_gains(gains, max_tilt_rad=0.5)
    assert env.max_speed_mps == 6.25 and env.max_tilt_rad == 0.5
    lightest_kg = min(gains.envelope.mass_range_kg)  # drag tilts the light vehicle most: the worst case
    m = gains.model
    assert env.steady_tilt_rad(6.25) == pytest.approx(2 * m.c_v * 6.25 / (lightest_kg * m.gravity_mps2))
    assert env.steady_tilt_rad(0.0) == 0.0
    c = CommandChecker(env)
    flying = FlightView("mission", True, "rmismc")
    assert isinstance(check(c, {"id": 1, "command": "velocity", "vn_mps": 6.25, "ve_mps": 0}, flying), Command)
    refused(check(c, {"id": 2, "command": "velocity", "vn_mps": 6.3, "ve_mps": 0}, flying), "6.3", "6.25")
    for name in REMOTE_NAMES:  # the shipped missions fit the shipped envelope
        assert isinstance(check(c, {"id": 3, "command": "mission", "name": name}, flying), Command)
    tight = CommandChecker(Envelope.from_gains(gains, max_tilt_rad=0.05))
    refused(check(tight, {"id": 4, "command": "velocity", "vn_mps": 6.0, "ve_mps": 0}, flying), "tilt limit 0.05")


# ---------------------------------------------------------------- refused: state


@pytest.mark.parametrize("state", ["connecting", "arming", "takeoff", "priming", "enter-offboard",
                                   "failsafe-level", "handing-back", "landing", "done"])
def test_only_abort_outside_mission(checker, state):
    view = FlightView(state=state, hovering=True, controller="rmismc")
    for doc in [{"id": 1, "command": "hold"}, {"id": 1, "command": "land"},
                {"id": 1, "command": "velocity", "vn_mps": 1, "ve_mps": 0},
                {"id": 1, "command": "mission", "name": "hover"},
                {"id": 1, "command": "controller", "controller": "pid"}]:
        refused(check(checker, doc, view), f'"{state}"', '"mission"')
    abort = check(checker, {"id": 2, "command": "abort"}, view)
    if state == "done":
        refused(abort, "already done")
    else:
        assert abort == Command(id=2, command="abort")


def test_controller_refused_while_not_hovering(checker):
    moving = FlightView(state="mission", hovering=False, controller="rmismc")
    r = refused(check(checker, {"id": 1, "command": "controller", "controller": "pid"}, moving), "hovering")
    assert r.command == "controller" and checker.stats["state"] == 1
    assert isinstance(check(checker, {"id": 2, "command": "velocity", "vn_mps": 1, "ve_mps": 0}, moving), Command)


def test_check_order_schema_before_envelope_before_state(checker):
    view = FlightView(state="priming", hovering=False, controller="rmismc")
    refused(check(checker, {"id": 1, "command": "velocity", "vn_mps": 9, "ve_mps": "0"}, view), "ve_mps")
    refused(check(checker, {"id": 1, "command": "velocity", "vn_mps": 9, "ve_mps": 0}, view), "max_speed_mps")
    refused(check(checker, {"id": 1, "command": "velocity", "vn_mps": 1, "ve_mps": 0}, view), "priming")


# ---------------------------------------------------------------- rate limit


def test_burst_then_refused_then_refilled(checker, flight):
    results = [check(checker, {"id": i, "command": "hold"}, flight, now_mono_s=100.0) for i in range(1000)]
    accepted = [r for r in results if isinstance(r, Command)]
    assert len(accepted) == 20 and [r.id for r in accepted] == list(range(20))
    for r in results[20:]:
        refused(r, "rate limit: more than 20 commands per second")
    assert results[500].id == 500  # the ack still names the command
    assert checker.stats["rate"] == 980 and checker.stats["accepted"] == 20
    # 0.5 s later: ten tokens back
    later = [check(checker, {"id": i, "command": "hold"}, flight, now_mono_s=100.5) for i in range(15)]
    assert [isinstance(r, Command) for r in later] == [True] * 10 + [False] * 5
    # a long pause refills to the burst, not beyond
    again = [check(checker, {"id": i, "command": "hold"}, flight, now_mono_s=1000.0) for i in range(30)]
    assert sum(isinstance(r, Command) for r in again) == 20


def test_steady_rate_at_the_limit_is_never_refused(flight):
    c = CommandChecker(ENVELOPE, rate_per_s=20.0, burst=20)
    results = [check(c, {"id": i, "command": "hold"}, flight, now_mono_s=i * 0.05) for i in range(400)]
    assert all(isinstance(r, Command) for r in results)


def test_rate_and_burst_are_configurable(flight):
    c = CommandChecker(ENVELOPE, rate_per_s=2.0, burst=3)
    results = [check(c, {"id": i, "command": "hold"}, flight, now_mono_s=5.0) for i in range(10)]
    assert sum(isinstance(r, Command) for r in results) == 3
    refused(results[3], "more than 2 commands per second", "bursts of 3")


def test_without_key_even_schema_failures_take_tokens(checker, flight):
    for i in range(20):
        refused(check(checker, {"id": i, "command": "nope"}, flight))
    refused(check(checker, {"id": 99, "command": "hold"}, flight), "rate limit")


# ---------------------------------------------------------------- HMAC


def signed(doc, key=KEY, ts=NOW_UNIX_S, nonce=None, vehicle_id=VEHICLE) -> bytes:
    return sign_command(doc, key, ts, nonce, vehicle_id=vehicle_id)


def rewrap(signed_text: str, key=KEY) -> bytes:
    mac = hmac.new(key, signed_text.encode("utf-8"), hashlib.sha256).hexdigest()
    return raw({"signed": signed_text, "hmac": mac})


def test_sign_command_shape():
    payload = json.loads(signed({"id": 7, "command": "hold"}, nonce="5f1c5f1c"))
    assert set(payload) == {"signed", "hmac"} and len(payload["hmac"]) == 64
    assert json.loads(payload["signed"]) == {"id": 7, "command": "hold", "ts": NOW_UNIX_S, "nonce": "5f1c5f1c",
                                             "vehicle_id": VEHICLE}
    other = json.loads(signed({"id": 7, "command": "hold"}))
    assert 8 <= len(json.loads(other["signed"])["nonce"]) <= 64
    assert json.loads(signed({"id": 7, "command": "hold"}))["signed"] != other["signed"]  # fresh nonce each time


def test_good_signed_command_accepted(signed_checker, flight):
    r = check(signed_checker, signed({"id": 7, "command": "velocity", "vn_mps": 1.0, "ve_mps": 2.0}), flight)
    assert r == Command(id=7, command="velocity", vn_mps=1.0, ve_mps=2.0)
    assert signed_checker.stats["accepted"] == 1


def test_flipped_byte_in_signed_or_hmac_refused(signed_checker, flight):
    good = json.loads(signed({"id": 7, "command": "hold"}, nonce="abcdefgh"))
    tampered_signed = dict(good, signed=good["signed"].replace('"hold"', '"land"'))
    r = refused(check(signed_checker, raw(tampered_signed), flight), "hmac does not match")
    assert r.id is None and r.command is None  # nothing of an unauthenticated payload is echoed
    last = good["hmac"][-1]
    tampered_mac = dict(good, hmac=good["hmac"][:-1] + ("0" if last != "0" else "1"))
    refused(check(signed_checker, raw(tampered_mac), flight), "hmac does not match")
    refused(check(signed_checker, raw(dict(good, hmac=good["hmac"][:-1])), flight), "64 hex")
    refused(check(signed_checker, raw(dict(good, hmac="zz" + good["hmac"][2:])), flight), "64 hex")
    assert signed_checker.stats["auth"] == 4
    # the untouched one still goes through (its nonce was never recorded by the forgeries)
    assert isinstance(check(signed_checker, raw(good), flight), Command)


def test_replay_refused(signed_checker, flight):
    payload = signed({"id": 7, "command": "hold"})
    assert isinstance(check(signed_checker, payload, flight), Command)
    r = refused(check(signed_checker, payload, flight, now_mono_s=1.0, now_unix_s=NOW_UNIX_S + 5), "replay", "nonce")
    assert r.id == 7  # authenticated, so its id can be echoed
    # same nonce on a different (freshly signed) command: still a replay
    nonce = json.loads(json.loads(payload)["signed"])["nonce"]
    refused(check(signed_checker, signed({"id": 8, "command": "land"}, nonce=nonce), flight), "replay")


def test_stale_and_future_ts_refused(signed_checker, flight):
    refused(check(signed_checker, signed({"id": 1, "command": "hold"}, ts=NOW_UNIX_S - 31), flight),
            "ts is 31 s", "at most 30 s")
    refused(check(signed_checker, signed({"id": 2, "command": "hold"}, ts=NOW_UNIX_S + 31), flight), "ts is 31 s")
    recent = signed({"id": 3, "command": "hold"}, ts=NOW_UNIX_S - 29.5)
    assert isinstance(check(signed_checker, recent, flight), Command)


def test_wrong_key_refused(signed_checker, flight):
    refused(check(signed_checker, signed({"id": 1, "command": "hold"}, key=b"k" * 32), flight), "hmac does not match")


def test_unsigned_command_refused_with_a_key(signed_checker, flight):
    r = refused(check(signed_checker, {"id": 1, "command": "hold"}, flight), "not authenticated", '"command"')
    assert r.id is None
    good = json.loads(signed({"id": 1, "command": "hold"}))
    refused(check(signed_checker, raw(dict(good, id=1)), flight), "nothing else", '"id"')
    refused(check(signed_checker, raw({"signed": good["signed"]}), flight), "missing")
    refused(check(signed_checker, raw({"signed": {"id": 1}, "hmac": good["hmac"]}), flight), "signed must be a string")
    assert signed_checker.stats["auth"] == 4


@pytest.mark.parametrize("inner, words", [
    ({"id": 1, "command": "hold", "nonce": "abcdefgh"}, ["ts is missing"]),
    ({"id": 1, "command": "hold", "ts": "now", "nonce": "abcdefgh"}, ["ts must be a finite number"]),
    ({"id": 1, "command": "hold", "ts": True, "nonce": "abcdefgh"}, ["ts must be a finite number"]),
    ({"id": 1, "command": "hold", "ts": NOW_UNIX_S}, ["nonce must be a string of 8-64"]),
    ({"id": 1, "command": "hold", "ts": NOW_UNIX_S, "nonce": "short"}, ["nonce must be a string of 8-64"]),
    ({"id": 1, "command": "hold", "ts": NOW_UNIX_S, "nonce": "n" * 65}, ["nonce must be a string of 8-64"]),
    ({"id": 1, "command": "hold", "ts": NOW_UNIX_S, "nonce": 12345678}, ["nonce must be a string of 8-64"]),
])
def test_bad_ts_or_nonce_refused(signed_checker, flight, inner, words):
    r = refused(check(signed_checker, rewrap(json.dumps(inner)), flight), *words)
    assert r.id == 1


def test_signed_text_follows_the_strict_json_rules(signed_checker, flight):
    text = '{"id": 1, "command": "velocity", "vn_mps": NaN, "ve_mps": 0, "ts": %r, "nonce": "abcdefgh"}' % NOW_UNIX_S
    refused(check(signed_checker, rewrap(text), flight), "NaN")
    refused(check(signed_checker, rewrap("[1]"), flight), "signed must be a JSON object")
    assert signed_checker.stats["json"] == 2


def test_signed_schema_and_state_refusals_carry_the_id(signed_checker):
    view = FlightView("priming", True, "rmismc")
    extra = signed({"id": "s1", "command": "hold", "extra": 1})
    refused(check(signed_checker, extra, view), "unknown field", '"extra"')
    r = refused(check(signed_checker, signed({"id": "s2", "command": "hold"}), view), "priming")
    assert r.id == "s2" and r.command == "hold"


def test_unauthenticated_flood_does_not_use_up_tokens(signed_checker, flight):
    good = json.loads(signed({"id": 1, "command": "hold"}, nonce="floodnonce"))
    bad = raw(dict(good, hmac="0" * 64))
    for _ in range(1000):
        refused(check(signed_checker, bad, flight, now_mono_s=50.0), "hmac")
    for _ in range(100):
        refused(check(signed_checker, {"id": 1, "command": "hold"}, flight, now_mono_s=50.0), "not authenticated")
    assert signed_checker.stats["rate"] == 0
    assert isinstance(check(signed_checker, signed({"id": 2, "command": "hold"}), flight, now_mono_s=50.0), Command)
    # authenticated commands do take tokens: 19 left, then refused
    results = [check(signed_checker, signed({"id": i, "command": "hold"}), flight, now_mono_s=50.0) for i in range(30)]
    assert sum(isinstance(r, Command) for r in results) == 19
    refused(results[-1], "rate limit")


def test_nonce_store_is_bounded_and_refuses_when_full(flight):
    c = CommandChecker(ENVELOPE, key=KEY, max_nonces=50, rate_per_s=1000.0, burst=1000, vehicle_id=VEHICLE)
    payloads = [signed({"id": i, "command": "hold"}) for i in range(50)]
    for p in payloads:
        assert isinstance(check(c, p, flight), Command)
    for i in range(200):  # a flood of fresh nonces is refused, not let in by forgetting old ones
        refused(check(c, signed({"id": i, "command": "hold"}), flight), "replay store full")
    assert len(c._nonces) == 50
    for p in payloads:  # so every earlier command is still known as a replay
        refused(check(c, p, flight), "replay: nonce")
    # once the window has passed they expire by ts, and there is room again
    later_s = NOW_UNIX_S + 31
    late = signed({"id": "late", "command": "hold"}, ts=later_s)
    assert isinstance(check(c, late, flight, now_unix_s=later_s), Command)
    assert len(c._nonces) == 1


def test_replay_of_a_nonce_while_full_is_still_a_replay(flight):
    c = CommandChecker(ENVELOPE, key=KEY, max_nonces=3, vehicle_id=VEHICLE)
    payloads = [signed({"id": i, "command": "hold"}) for i in range(3)]
    for p in payloads:
        assert isinstance(check(c, p, flight), Command)
    refused(check(c, payloads[0], flight), "replay: nonce")


def test_a_replay_after_the_window_fails_the_ts_check(signed_checker, flight):
    payload = signed({"id": 1, "command": "hold"})
    assert isinstance(check(signed_checker, payload, flight), Command)
    later_s = NOW_UNIX_S + 60
    refused(check(signed_checker, payload, flight, now_unix_s=later_s), "ts is 60 s")


# ---------------------------------------------------------------- keys


def test_load_command_key(tmp_path):
    p = tmp_path / "cmd.key"
    p.write_bytes(b"s" * 48)
    assert load_command_key(p) == b"s" * 48
    short = tmp_path / "short.key"
    short.write_bytes(b"s" * 31)
    with pytest.raises(CommandKeyError, match=r"short\.key: 31 bytes; needs at least 32") as e:
        load_command_key(short)
    assert "\n" not in str(e.value)
    with pytest.raises(CommandKeyError, match=r"missing\.key: cannot read"):
        load_command_key(tmp_path / "missing.key")
    assert issubclass(CommandKeyError, ValueError)


def test_checker_refuses_a_short_key():
    with pytest.raises(ValueError, match="at least 32"):
        CommandChecker(ENVELOPE, key=b"short", vehicle_id=VEHICLE)


def test_stats_have_every_category(checker):
    assert set(checker.stats) == {"received", "accepted", "refused", *CATEGORIES}
    assert all(v == 0 for v in checker.stats.values())


# ---------------------------------------------------------------- never raises


KEYS = st.sampled_from(["id", "command", "vn_mps", "ve_mps", "hold_s", "name", "mission", "controller",
                        "segment", "kind", "duration_s", "velocity_ned_mps", "ts", "nonce", "signed", "hmac", "x"])
SCALARS = (st.none() | st.booleans() | st.integers(min_value=-(2**70), max_value=2**70)
           | st.floats(allow_nan=True, allow_infinity=True)
           | st.sampled_from(["velocity", "hold", "land", "mission", "abort", "controller", "hover", "pid", "velocity"])
           | st.text(max_size=80))
JSONISH = st.recursive(
    SCALARS,
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(KEYS | st.text(max_size=8), kids, max_size=6),
    max_leaves=40)
COMMANDISH = st.fixed_dictionaries(
    {"id": SCALARS, "command": st.sampled_from(["velocity", "hold", "land", "mission", "abort", "controller"])},
    optional={k: JSONISH for k in ["vn_mps", "ve_mps", "hold_s", "name", "mission", "controller", "x"]})
VIEWS = st.builds(FlightView, st.sampled_from(["mission", "priming", "done", "landing"]), st.booleans(),
                  st.just("rmismc"), st.none() | st.tuples(st.floats(-300, 300), st.floats(-300, 300)))


def _assert_answer(result):
    assert isinstance(result, (Command, Refusal))
    if isinstance(result, Refusal):
        assert result.reason and "\n" not in result.reason and len(result.reason.splitlines()) == 1
        assert result.id is None or isinstance(result.id, (str, int))
    json.dumps(ack(result, NOW_UNIX_S), allow_nan=False, default=str)


FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(payload=st.binary(max_size=300), view=VIEWS)
def test_arbitrary_bytes_never_raise(payload, view):
    for c in (CommandChecker(ENVELOPE), CommandChecker(ENVELOPE, key=KEY, vehicle_id=VEHICLE)):
        _assert_answer(c.check(payload, NOW_UNIX_S, 0.0, view))


@FUZZ
@given(value=JSONISH | COMMANDISH, view=VIEWS)
def test_arbitrary_json_never_raises(value, view):
    text = json.dumps(value)  # NaN and Infinity included on purpose
    c = CommandChecker(ENVELOPE)
    result = c.check(text.encode("utf-8", "surrogatepass"), NOW_UNIX_S, 0.0, view)
    _assert_answer(result)
    assert c.stats["internal"] == 0
    if isinstance(result, Command):
        assert math.hypot(result.vn_mps, result.ve_mps) <= ENVELOPE.max_speed_mps
        if result.command == "velocity":
            assert velocity_reach_m(view.start_ne_m, result.vn_mps, result.ve_mps, result.hold_s,
                                    ENVELOPE.max_tilt_rad) <= ENVELOPE.leash.max_distance_m


@FUZZ
@given(value=COMMANDISH | JSONISH, view=VIEWS, skew_s=st.floats(-40, 40),
       vehicle=st.sampled_from([VEHICLE, VEHICLE, "veh2", 1, None]))
def test_arbitrary_signed_json_never_raises(value, view, skew_s, vehicle):
    c = CommandChecker(ENVELOPE, key=KEY, vehicle_id=VEHICLE)
    inner = (dict(value, ts=NOW_UNIX_S + skew_s, nonce="fuzznonce", vehicle_id=vehicle) if isinstance(value, dict)
             else value)
    result = c.check(rewrap(json.dumps(inner)), NOW_UNIX_S, 0.0, view)
    _assert_answer(result)
    assert c.stats["internal"] == 0


# ---------------------------------------------------------------- signed commands name the vehicle


def test_signed_command_for_another_vehicle_refused_and_costs_no_nonce(signed_checker, flight):
    payload = signed({"id": 7, "command": "hold"}, nonce="sharednonce", vehicle_id="veh2")
    r = refused(check(signed_checker, payload, flight), "vehicle_id", '"veh2"', '"veh1"')
    assert r.id == 7 and r.command == "hold"  # the MAC held: the sender may match the ack
    assert signed_checker.stats["auth"] == 1 and len(signed_checker._nonces) == 0
    # the same nonce for this vehicle still goes through: the refused one was never remembered
    ok = check(signed_checker, signed({"id": 8, "command": "hold"}, nonce="sharednonce"), flight)
    assert ok == Command(id=8, command="hold")


def test_signed_command_without_vehicle_id_refused(signed_checker, flight):
    inner = {"id": 1, "command": "hold", "ts": NOW_UNIX_S, "nonce": "abcdefgh"}
    r = refused(check(signed_checker, rewrap(json.dumps(inner)), flight), "vehicle_id is missing", '"veh1"')
    assert r.id == 1 and signed_checker.stats["auth"] == 1


@pytest.mark.parametrize("vehicle", [1, None, ["veh1"], "VEH1", "veh1 ", 'veh1"\n\u2028x'])
def test_signed_vehicle_id_must_be_exactly_this_one(signed_checker, flight, vehicle):
    inner = {"id": 1, "command": "hold", "ts": NOW_UNIX_S, "nonce": "abcdefgh", "vehicle_id": vehicle}
    r = refused(check(signed_checker, rewrap(json.dumps(inner)), flight), "is not this vehicle's", '"veh1"')
    assert json.dumps(vehicle, ensure_ascii=True) in r.reason  # escaped: a hostile id cannot break the line
    assert r.reason.isprintable()


def test_signed_command_for_this_vehicle_accepted_without_the_signed_fields(signed_checker, flight):
    r = check(signed_checker, signed({"id": 2, "command": "velocity", "vn_mps": 1.0, "ve_mps": 0.0}), flight)
    assert r == Command(id=2, command="velocity", vn_mps=1.0, ve_mps=0.0)


def test_a_key_needs_the_vehicle_id():
    with pytest.raises(ValueError, match="vehicle_id"):
        CommandChecker(ENVELOPE, key=KEY)
    with pytest.raises(ValueError, match="vehicle_id"):
        CommandChecker(ENVELOPE, key=KEY, vehicle_id="")
    with pytest.raises(TypeError):
        sign_command({"id": 1, "command": "hold"}, KEY, NOW_UNIX_S)  # a signed command always names its vehicle


def test_plain_command_may_name_this_vehicle_and_not_another(flight):
    c = CommandChecker(ENVELOPE, vehicle_id=VEHICLE)
    assert check(c, {"id": 1, "command": "hold", "vehicle_id": VEHICLE}, flight) == Command(id=1, command="hold")
    assert check(c, {"id": 2, "command": "hold"}, flight) == Command(id=2, command="hold")
    r = refused(check(c, {"id": 3, "command": "hold", "vehicle_id": "veh2"}, flight), '"veh2"', '"veh1"')
    assert r.id == 3 and c.stats["schema"] == 1
    # a checker that knows no vehicle cannot vouch for one
    anonymous = CommandChecker(ENVELOPE)
    refused(check(anonymous, {"id": 4, "command": "hold", "vehicle_id": VEHICLE}, flight), "cannot be checked")


# ---------------------------------------------------------------- every mission segment gets the tilt check


@pytest.mark.parametrize("segment, field", [
    ({"kind": "velocity", "duration_s": 2, "velocity_ned_mps": [3.3, 4.4]}, "velocity_ned_mps"),
    ({"kind": "sine", "duration_s": 4, "axis": "north", "amplitude_mps": 5.5, "period_s": 4.0}, "amplitude_mps"),
    ({"kind": "position", "duration_s": 4, "position_ned_m": [5, 0], "max_speed_mps": 5.5}, "max_speed_mps"),
])
def test_mission_segment_needing_too_much_tilt_refused(checker, flight, segment, field):
    # ENVELOPE: 0.05 rad per m/s, tilt limit 0.25 rad: 5.5 m/s is under max_speed_mps 6.25 but needs 0.275 rad
    mission = {"name": "tilty", "segment": [{"kind": "hold", "duration_s": 1}, segment]}
    r = refused(check(checker, {"id": 5, "command": "mission", "mission": mission}, flight),
                '"tilty"', f"segment 2 {field}", "5.5 m/s", "steady tilt of 0.275 rad", "tilt limit 0.25 rad")
    assert r.id == 5 and checker.stats["envelope"] == 1


def test_mission_segment_at_the_tilt_limit_accepted(checker, flight):
    mission = {"name": "edge", "segment": [{"kind": "velocity", "duration_s": 2, "velocity_ned_mps": [3.0, 4.0]},
                                           {"kind": "sine", "duration_s": 4, "amplitude_mps": 5.0, "period_s": 4.0}]}
    assert isinstance(check(checker, {"id": 6, "command": "mission", "mission": mission}, flight), Command)


def test_builtin_mission_refused_when_the_tilt_limit_is_tight(flight):
    tight = CommandChecker(Envelope(max_speed_mps=10.0, max_tilt_rad=0.2, steady_tilt_rad=lambda v: 0.05 * v))
    refused(check(tight, {"id": 1, "command": "mission", "name": "steps"}, flight),
            '"steps"', "segment 1", "steady tilt of 0.25 rad", "tilt limit 0.2 rad")


# ---------------------------------------------------------------- the leash


LEASH = Leash(max_distance_m=100.0, altitude_band_m=(1.0, 120.0))
LEASHED = Envelope(max_speed_mps=6.25, max_tilt_rad=0.25, steady_tilt_rad=lambda v: 0.0, leash=LEASH)
STOP_AT_5_MPS_M = stopping_distance_m(5.0, 0.25)  # ~5 m: braking at the tilt limit


def at(offset_ne_m):
    return FlightView("mission", True, "rmismc", offset_ne_m)


def velocity(vn_mps, ve_mps=0.0, hold_s=10.0, ident=1):
    return {"id": ident, "command": "velocity", "vn_mps": vn_mps, "ve_mps": ve_mps, "hold_s": hold_s}


def test_velocity_beyond_the_leash_refused_inside_accepted():
    c = CommandChecker(LEASHED)
    # 5 m/s for 10 s is 50 m, plus ~5 m to stop: inside 100 m from the engage point, not from 60 m out
    assert isinstance(check(c, velocity(5.0), at((0.0, 0.0))), Command)
    assert isinstance(check(c, velocity(5.0), at(None)), Command)  # before the take-over: from the engage point
    r = refused(check(c, velocity(5.0, ident=2), at((60.0, 0.0))), "velocity", "from 60 m out",
                f"{60 + 50 + STOP_AT_5_MPS_M:.4g} m from where flightctl took control", "max_distance_m 100")
    assert r.id == 2 and c.stats["envelope"] == 1


def test_near_the_leash_edge_outward_refused_inward_accepted():
    c = CommandChecker(LEASHED)
    edge = at((0.0, -90.0))  # 90 m west of the engage point
    assert isinstance(check(c, velocity(0.0, -1.0, hold_s=4.0), edge), Command)  # 4 m farther west: 94.1 m
    refused(check(c, velocity(0.0, -1.0, hold_s=10.0), edge), "max_distance_m 100")  # 10 m farther: 100.1 m
    assert isinstance(check(c, velocity(1.0, 0.0, hold_s=10.0), edge), Command)  # 10 m sideways: 90.6 m out
    refused(check(c, velocity(5.0, 0.0, hold_s=10.0), edge), "max_distance_m 100")  # 50 m sideways: 103 m out
    assert isinstance(check(c, velocity(0.0, 2.0, hold_s=10.0), edge), Command)  # back east
    assert isinstance(check(c, velocity(0.0, 0.0), edge), Command)  # a zero velocity: stay
    # beyond the leash already (wind): nothing but hold, land, abort is let through
    out = at((0.0, -101.0))
    refused(check(c, velocity(0.0, 2.0), out), "max_distance_m 100")
    assert check(c, {"id": 3, "command": "hold"}, out) == Command(id=3, command="hold")


def test_velocity_from_a_non_finite_offset_refused():
    c = CommandChecker(LEASHED)
    refused(check(c, velocity(1.0), at((math.nan, 0.0))), "max_distance_m 100")


def test_mission_beyond_the_leash_refused_inside_accepted():
    c = CommandChecker(LEASHED)
    out_and_back = {"name": "dash", "segment": [
        {"kind": "velocity", "duration_s": 8, "velocity_ned_mps": [5.0, 0.0]},  # 40 m north
        {"kind": "velocity", "duration_s": 8, "velocity_ned_mps": [-5.0, 0.0]}]}
    assert isinstance(check(c, {"id": 1, "command": "mission", "mission": out_and_back}, at(None)), Command)
    assert isinstance(check(c, {"id": 1, "command": "mission", "mission": out_and_back}, at((-50.0, 0.0))), Command)
    r = refused(check(c, {"id": 2, "command": "mission", "mission": out_and_back}, at((60.0, 0.0))),
                'mission "dash"', "from 60 m out", f"{100 + STOP_AT_5_MPS_M:.4g} m", "max_distance_m 100")
    assert r.id == 2
    far = {"name": "far", "segment": [{"kind": "velocity", "duration_s": 30, "velocity_ned_mps": [0.0, 4.0]}]}
    refused(check(c, {"id": 3, "command": "mission", "mission": far}, at(None)), 'mission "far"', "max_distance_m 100")
    goto = {"name": "goto", "segment": [{"kind": "position", "duration_s": 60, "position_ned_m": [0.0, 120.0]}]}
    refused(check(c, {"id": 4, "command": "mission", "mission": goto}, at(None)), 'mission "goto"')
    assert c.stats["envelope"] == 3


def test_the_leash_check_follows_speed_and_tilt():
    c = CommandChecker(Envelope(6.25, 0.25, lambda v: 0.05 * v, leash=LEASH))
    refused(check(c, velocity(9.0), at((99.0, 0.0))), "max_speed_mps")
    refused(check(c, velocity(5.5), at((99.0, 0.0))), "tilt limit")


def test_envelope_from_gains_carries_its_leash_and_a_hand_built_one_the_default():
    gains = load_gains("sitl_hexa960")
    env = Envelope.from_gains(gains, max_tilt_rad=0.5)
    assert env.leash == Leash.from_gains(gains)
    assert env.leash.max_distance_m == gains.envelope.max_distance_m
    assert ENVELOPE.leash == DEFAULT_LEASH and DEFAULT_LEASH.max_distance_m == 200.0  # the gains files' default
    # the shipped missions start inside the shipped leash
    flying = at(None)
    c = CommandChecker(env)
    for name in REMOTE_NAMES:
        assert isinstance(check(c, {"id": 1, "command": "mission", "name": name}, flying), Command), name


def test_flight_view_stays_positional_with_the_offset_last():
    v = FlightView("mission", False, "pid")
    assert (v.state, v.hovering, v.controller, v.offset_ne_m) == ("mission", False, "pid", None)
    assert v.start_ne_m == (0.0, 0.0)
    assert FlightView("mission", False, "pid", (3.0, -4.0)).start_ne_m == (3.0, -4.0)


# ---------------------------------------------------------------- the split modules


def test_split_modules_and_the_re_exports_are_the_same_objects():
    from flightctl.service import auth, commands, policy, refusal, schema, strict_json

    assert commands.Command is schema.Command and commands.parse_command is schema.parse_command
    assert commands.Envelope is policy.Envelope and commands.FlightView is policy.FlightView
    assert commands.sign_command is auth.sign_command and commands.load_command_key is auth.load_command_key
    assert commands.CommandKeyError is auth.CommandKeyError
    assert commands.Refusal is refusal.Refusal and commands.strict_json_object is strict_json.strict_json_object
    assert commands.check_envelope is policy.check_envelope and commands.check_state is policy.check_state
    for module in (auth, commands, policy, refusal, schema, strict_json):
        lines = len(inspect.getsource(module).splitlines())
        assert lines < 300, (module.__name__, lines)
    with pytest.raises(strict_json._Refused, match="NaN"):
        strict_json.strict_json_object('{"a": NaN}')


# ---------------------------------------------------------------- the service over a FlightPort


def snapshot(**overrides):
    values = dict(t_s=12.5, state="mission", mode="OFFBOARD", armed=True, engage="auto", controller="rmismc",
                  vn_mps=0.1, ve_mps=-0.1, z_m=-5.0, target_vn_mps=0.0, target_ve_mps=0.0, tilt_rad=0.02,
                  hovering=True, offset_ne_m=(1.0, 2.0), loop_ticks=500, loop_overruns=1, lateness_p99_ms=0.3)
    values.update(overrides)
    return FlightSnapshot(**values)


class FakePort:
    """A FlightPort for tests: a settable snapshot, and every request recorded."""

    def __init__(self, snap=None):
        self.snap = snap or snapshot()
        self.requests: list = []
        self.said: list[str] = []

    def snapshot(self):
        return self.snap

    def request_controller(self, name):
        self.requests.append(("controller", name))

    def apply_command(self, cmd):
        self.requests.append(("command", cmd))

    def say(self, text):
        self.said.append(text)


def live_service(port, key=None, url="mqtt://veh1:pw@127.0.0.1:1883"):
    checker = CommandChecker(LEASHED, key=key, vehicle_id=VEHICLE)
    return LiveService(port, parse_mqtt_url(url), VEHICLE, checker, "sitl_hexa960")


def test_handler_sends_a_switch_to_request_controller_and_the_rest_to_apply_command():
    port = FakePort()
    handler = CommandHandler(port, CommandChecker(LEASHED, vehicle_id=VEHICLE))
    assert handler(raw({"id": 1, "command": "controller", "controller": "pid"}))["ok"]
    assert handler(raw(velocity(1.0, hold_s=2.0, ident=2)))["ok"]
    assert handler(raw({"id": 3, "command": "abort"}))["ok"]
    assert port.requests == [("controller", "pid"),
                             ("command", Command(id=2, command="velocity", vn_mps=1.0, hold_s=2.0)),
                             ("command", Command(id=3, command="abort"))]
    port.snap = snapshot(state="priming")  # before the take-over only abort reaches the flight
    a = handler(raw({"id": 4, "command": "hold"}))
    assert not a["ok"] and "priming" in a["reason"] and len(port.requests) == 3
    assert handler(raw({"id": 5, "command": "abort"}))["ok"] and port.requests[-1] == ("command", Command(5, "abort"))


def test_handler_checks_against_the_snapshot_hovering_and_offset():
    port = FakePort(snapshot(hovering=False, offset_ne_m=(0.0, 95.0)))
    handler = CommandHandler(port, CommandChecker(LEASHED, vehicle_id=VEHICLE))
    assert "hovering" in handler(raw({"id": 1, "command": "controller", "controller": "pid"}))["reason"]
    assert "max_distance_m 100" in handler(raw(velocity(0.0, 1.0, ident=2)))["reason"]  # outward from 95 m east
    assert handler(raw(velocity(0.0, -1.0, ident=3)))["ok"]  # back toward the engage point
    assert handler.view() == FlightView("mission", False, "rmismc", (0.0, 95.0))
    assert [r[1].id for r in port.requests] == [3]


def test_telemetry_from_the_snapshot_keeps_its_keys():
    port = FakePort(snapshot(vn_mps=None, z_m=math.nan, lateness_p99_ms=None))
    service = live_service(port)
    doc = service._snapshot()
    assert set(doc) == {"vehicle_id", "seq", "t_unix_s", "t_s", "state", "mode", "armed", "controller", "vn_mps",
                        "ve_mps", "target_vn_mps", "target_ve_mps", "z_m", "tilt_rad", "loop", "mqtt"}
    assert doc["vehicle_id"] == VEHICLE and doc["seq"] == 1 and doc["t_s"] == 12.5 and doc["mode"] == "OFFBOARD"
    assert doc["vn_mps"] is None and doc["ve_mps"] == -0.1 and doc["target_vn_mps"] == 0.0
    assert doc["loop"] == {"ticks": 500, "overruns": 1, "lateness_p99_ms": None}
    assert set(doc["mqtt"]) == {"telemetry_dropped", "commands", "commands_dropped", "refused", "reconnects"}
    assert service._snapshot()["seq"] == 2
    assert json.loads(dumps(doc, indent=None))["z_m"] is None  # what MQTT publishes: strict JSON, NaN as null


def test_a_full_incoming_queue_counts_what_aiomqtt_discards():
    from flightctl.service.mqtt import MqttService, parse_mqtt_url

    service = MqttService(parse_mqtt_url("mqtt://127.0.0.1:1"), VEHICLE, {}, dict, lambda payload: {})
    queue = service._incoming_queue(2)
    queue.put_nowait("a")
    queue.put_nowait("b")
    with pytest.raises(asyncio.QueueFull):  # aiomqtt catches it, logs and discards the message
        queue.put_nowait("c")
    assert service.stats["commands_dropped"] == 1 and queue.qsize() == 2


def test_status_says_whether_commands_are_authenticated_and_warns_once_without_a_key():
    plain_port, keyed_port = FakePort(), FakePort(snapshot(controller="pid"))
    plain, keyed = live_service(plain_port), live_service(keyed_port, key=KEY)
    assert plain.mqtt.status_doc() == {"vehicle_id": VEHICLE, "version": __version__, "controller": "rmismc",
                                       "gains": "sitl_hexa960", "commands": "unauthenticated"}
    assert keyed.mqtt.status_doc()["commands"] == "authenticated" and keyed.mqtt.status_doc()["controller"] == "pid"

    async def no_broker():
        return None

    async def start(service):
        service.mqtt.run = no_broker  # only the start of the service: no broker in a unit test
        await service.run()
        await service.run()  # a second start does not warn again

    for service in (plain, keyed):
        asyncio.run(start(service))
    assert plain_port.said == ["MQTT commands are unauthenticated: anyone who can publish to flightctl/veh1/cmd "
                               "can command this vehicle (use --command-key)"]
    assert keyed_port.said == []


def test_live_service_refuses_a_checker_for_another_vehicle():
    with pytest.raises(ValueError, match="veh2"):
        LiveService(FakePort(), parse_mqtt_url("mqtt://127.0.0.1"), VEHICLE,
                    CommandChecker(ENVELOPE, vehicle_id="veh2"), "hexa960")


def test_mqtt_service_refuses_a_ca_for_a_plain_url():
    with pytest.raises(MqttUrlError, match="mqtts://"):
        MqttService(parse_mqtt_url("mqtt://u:secret@127.0.0.1"), VEHICLE, {}, dict, dict, tls_ca="/ca.pem")


# ---------------------------------------------------------------- fly --mqtt options


def test_mqtt_tls_needs_an_mqtts_url_and_the_error_hides_the_password(tmp_path, capsys):
    import typer

    from flightctl.commands.fly_cmd import _live_service

    ca = tmp_path / "ca.pem"
    ca.write_text("not checked here")
    gains = load_gains("sitl_hexa960")
    with pytest.raises(typer.Exit) as e:
        _live_service("mqtt://veh1:s3cret@127.0.0.1:1883", VEHICLE, ca, 10.0, None, gains, None, 0.5)
    assert e.value.exit_code == 2
    err = capsys.readouterr().err
    assert "--mqtt-tls needs an mqtts:// URL (got mqtt://veh1@127.0.0.1:1883)" in err
    assert "s3cret" not in err and len(err.strip().splitlines()) == 1


def test_live_service_factory_takes_a_port(tmp_path):
    from flightctl.commands.fly_cmd import _live_service

    key_file = tmp_path / "cmd.key"
    key_file.write_bytes(KEY)
    gains = load_gains("sitl_hexa960")
    makers, _targets = _live_service("mqtt://veh1:pw@127.0.0.1:1883", VEHICLE, None, 10.0, key_file, gains, None, 0.5)
    port = FakePort()
    service = makers[0](port)
    assert isinstance(service, LiveService) and service.port is port
    assert service.checker.vehicle_id == VEHICLE and service.checker.authenticated
    assert service.checker.envelope.leash == Leash.from_gains(gains)
    assert service.mqtt.status_doc()["commands"] == "authenticated"
    assert service.handler(sign_command({"id": 1, "command": "hold"}, KEY, time.time(), vehicle_id=VEHICLE))["ok"]
    for_veh2 = sign_command({"id": 2, "command": "hold"}, KEY, time.time(), vehicle_id="veh2")
    assert service.handler(for_veh2)["ok"] is False
    assert port.requests == [("command", Command(id=1, command="hold"))]


def test_an_open_loop_attitude_segment_is_not_taken_over_mqtt(checker, flight):
    mission = {"name": "tilt", "segment": [{"kind": "attitude", "duration_s": 0.5, "tilt_rad": [0.1, 0.0]}]}
    refused(check(checker, {"id": 9, "command": "mission", "mission": mission}, flight), "attitude", "open loop")
