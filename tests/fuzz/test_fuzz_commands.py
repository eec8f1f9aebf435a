"""MQTT command payloads under hostile content: ``CommandChecker.check`` with and without a key.

tests/unit/test_commands.py has its own hypothesis tests; these run under the fuzz profiles
(hundreds in CI, 10,000 in the bench) with nastier input: bytes across the size limit, invalid
UTF-8 and lone surrogates, NaN/Infinity/1e999, integers past a double and past Python's digit
limit, duplicate fields, nesting far past the depth limit, damaged valid commands, inline
missions with hostile segments; from anywhere around the leash; with a key, correctly
authenticated hostile inner commands, tampered MACs, wrong keys, stale times, replays and
commands signed for another vehicle (or for none).

Invariants: ``check`` answers every payload with a Command or a one-line Refusal (never the
``internal`` category, which would be a bug in the checker), the ack is strict JSON, the
stats add up, and whatever is accepted is inside the envelope (speeds, steady tilt, hold time,
missions, the leash from where the vehicle is) and, with a key, was signed for this vehicle.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math

from hypothesis import event, given
from hypothesis import strategies as st

from flightctl.gains import load_gains
from flightctl.leash import mission_reach_m, velocity_reach_m
from flightctl.service.commands import (
    CATEGORIES,
    HOLD_RANGE_S,
    MAX_REASON_CHARS,
    Command,
    CommandChecker,
    Envelope,
    FlightView,
    Refusal,
    ack,
)

from .conftest import REPO, fuzz_settings, fuzz_target
from .toml_docs import damaged_text

KEY = bytes(range(40, 80))
VEHICLE = "veh1"
NOW_UNIX_S = 1_765_790_000.0
ENVELOPE = Envelope.from_gains(load_gains(REPO / "gains" / "hexa960.toml"), max_tilt_rad=0.35)

NAMES = st.sampled_from(["id", "command", "vn_mps", "ve_mps", "hold_s", "name", "mission", "controller",
                         "segment", "kind", "duration_s", "velocity_ned_mps", "axis", "amplitude_mps", "period_s",
                         "position_ned_m", "kp_per_s", "max_speed_mps", "ts", "nonce", "signed", "hmac", "x"])
COMMAND_NAMES = st.sampled_from(["velocity", "hold", "land", "mission", "abort", "controller", "hover", "", "VELOCITY"])
HOSTILE = [math.nan, math.inf, -math.inf, 0, -0.0, -1, 1e308, 5e-324, 10**400, -(10**400), 2**63, 2**64, True,
           None, "", "nan", "velocity", "rmismc", "pid", "steps", "hover", "\u0000", "\ud800", "a\nb"]
SCALARS = (st.sampled_from(HOSTILE) | st.floats() | st.integers(-(2**80), 2**80) | st.booleans() | st.none()
           | st.text(max_size=40) | COMMAND_NAMES)
JSONISH = st.recursive(SCALARS, lambda kids: st.lists(kids, max_size=5) | st.dictionaries(
    NAMES | st.text(max_size=6), kids, max_size=6), max_leaves=30)
SEGMENT = st.fixed_dictionaries(
    {"kind": st.sampled_from(["velocity", "sine", "hold", "position", "jump"]), "duration_s": SCALARS},
    optional={k: JSONISH for k in ["velocity_ned_mps", "axis", "amplitude_mps", "period_s", "position_ned_m",
                                   "kp_per_s", "max_speed_mps", "x"]})
INLINE_MISSION = st.fixed_dictionaries({"segment": st.lists(SEGMENT, max_size=4) | SCALARS},
                                       optional={"name": SCALARS, "x": SCALARS})
COMMANDISH = st.fixed_dictionaries(
    {"id": SCALARS, "command": COMMAND_NAMES},
    optional={"vn_mps": SCALARS, "ve_mps": SCALARS, "hold_s": SCALARS, "name": SCALARS,
              "mission": INLINE_MISSION | JSONISH, "controller": SCALARS, "x": JSONISH})
GOOD = [{"id": 1, "command": "velocity", "vn_mps": 2.0, "ve_mps": -1.0, "hold_s": 2.0},
        {"id": "m", "command": "mission", "name": "steps"},
        {"id": 3, "command": "mission", "mission": {"name": "box", "segment": [
            {"kind": "velocity", "duration_s": 5, "velocity_ned_mps": [2.0, 0.0]},
            {"kind": "sine", "duration_s": 10, "axis": "east", "amplitude_mps": 1.5, "period_s": 5.0}]}},
        {"id": 4, "command": "controller", "controller": "pid"}, {"id": 5, "command": "land"}]


def _text(value) -> str:
    """JSON text of anything (NaN and Infinity included, lone surrogates kept)."""
    return json.dumps(value, default=repr)


@st.composite
def json_text(draw) -> str:
    kind = draw(st.sampled_from(["commandish", "commandish", "jsonish", "good", "damaged", "deep", "dup", "hugeint"]))
    if kind == "commandish":
        return _text(draw(COMMANDISH))
    if kind == "jsonish":
        return _text(draw(JSONISH))
    good = _text(draw(st.sampled_from(GOOD)))
    if kind == "good":
        return good
    if kind == "damaged":
        return draw(damaged_text(good)).decode("utf-8", "surrogatepass")
    if kind == "deep":
        depth = draw(st.sampled_from([31, 32, 33, 100, 5000, 100_000]))
        inner = "[" * depth + "]" * depth if draw(st.booleans()) else '{"a":' * depth + "1" + "}" * depth
        return '{"id": 1, "command": "hold", "x": ' + inner + "}"
    if kind == "dup":
        return '{"id": 1, "command": "velocity", "vn_mps": 1, "vn_mps": 99, "ve_mps": 0}'
    digits = draw(st.sampled_from([17, 309, 400, 4300, 4301, 7000]))
    return '{"id": 1, "command": "velocity", "vn_mps": ' + "9" * digits + ', "ve_mps": 0}'


@st.composite
def payload(draw, signed: bool) -> bytes:
    kind = draw(st.sampled_from(["json", "json", "json", "bytes", "big", "wrapper", "authentic", "authentic"]
                                if signed else ["json", "json", "json", "bytes", "big"]))
    if kind == "authentic":  # a well-formed command, correctly signed, fresh: the checker's happy path
        inner = dict(draw(st.sampled_from(GOOD)), ts=NOW_UNIX_S + draw(st.floats(-20.0, 20.0)),
                     nonce=draw(st.text("0123456789abcdef", min_size=8, max_size=64)), vehicle_id=VEHICLE)
        text = _text(inner)
        mac = hmac.new(KEY, text.encode("utf-8"), hashlib.sha256).hexdigest()
        return _text({"signed": text, "hmac": mac}).encode("utf-8")
    if kind == "bytes":
        return draw(st.binary(max_size=300))
    if kind == "big":  # across the 8 KiB limit
        n = draw(st.sampled_from([8191, 8192, 8193, 20_000]))
        return ('{"id": 1, "command": "hold", "x": "' + "a" * max(0, n - 36) + '"}').encode()
    text = draw(json_text())
    if kind == "wrapper" or (signed and draw(st.booleans())):
        text = draw(signed_wrapper(text))
    return text.encode("utf-8", "surrogatepass")


@st.composite
def signed_wrapper(draw, inner_text: str) -> str:
    """``{"signed": ..., "hmac": ...}`` around a command: authentic (with ts and nonce added
    where the command is an object), or tampered, wrong-keyed, stale, badly formed."""
    try:
        inner = json.loads(inner_text)
    except (ValueError, RecursionError):
        inner = None
    if isinstance(inner, dict) and draw(st.integers(0, 3)) > 0:
        inner["ts"] = draw(st.sampled_from([NOW_UNIX_S, NOW_UNIX_S - 29.9, NOW_UNIX_S + 31, NOW_UNIX_S - 1e9, "x",
                                            math.nan, 10**400]) | st.floats(NOW_UNIX_S - 40, NOW_UNIX_S + 40))
        inner["nonce"] = draw(st.sampled_from(["n" * 8, "fuzznonce", "short", "x" * 65, 7, None])
                              | st.text(min_size=8, max_size=64))
        vehicle = draw(st.sampled_from([VEHICLE, VEHICLE, VEHICLE, "veh2", "", "VEH1", 1, None, "absent"]))
        if vehicle != "absent":
            inner["vehicle_id"] = vehicle
        inner_text = _text(inner)
    key = draw(st.sampled_from([KEY, KEY, KEY, bytes(32), KEY[::-1]]))
    mac = hmac.new(key, inner_text.encode("utf-8", "surrogatepass"), hashlib.sha256).hexdigest()
    how = draw(st.sampled_from(["ok", "ok", "ok", "flip", "short", "upper", "extra", "missing", "notstring"]))
    wrapper: dict = {"signed": inner_text, "hmac": mac}
    if how == "flip":
        wrapper["hmac"] = ("0" if mac[0] != "0" else "1") + mac[1:]
    elif how == "short":
        wrapper["hmac"] = mac[:63]
    elif how == "upper":
        wrapper["hmac"] = mac.upper()
    elif how == "extra":
        wrapper["id"] = 1
    elif how == "missing":
        del wrapper["hmac"]
    elif how == "notstring":
        wrapper["signed"] = inner
    return _text(wrapper)


OFFSETS = st.none() | st.tuples(st.floats(-250.0, 250.0), st.floats(-250.0, 250.0)) | st.sampled_from(
    [(0.0, 0.0), (199.0, 0.0), (0.0, -200.0), (math.nan, 0.0), (math.inf, 0.0)])
VIEWS = st.builds(FlightView, st.sampled_from(["mission", "mission", "priming", "done", "landing", ""]), st.booleans(),
                  st.sampled_from(["rmismc", "pid"]), OFFSETS)


def _check_answers(checker: CommandChecker, payloads: list[bytes], view: FlightView, mono: list[float]) -> list:
    results = []
    for i, p in enumerate(payloads):
        result = checker.check(p, NOW_UNIX_S, mono[i % len(mono)], view)
        assert checker.stats["internal"] == 0, f"internal error for {p[:200]!r}: {result}"
        assert isinstance(result, (Command, Refusal)), result
        results.append(result)
        doc = ack(result, NOW_UNIX_S)
        json.dumps(doc, allow_nan=False)
        if isinstance(result, Refusal):
            event("commands: Refusal")
            r = result.reason
            assert r and "\n" not in r and "\r" not in r and len(r) <= MAX_REASON_CHARS, r
            assert all(ch.isprintable() for ch in r), r
            assert result.id is None or isinstance(result.id, (str, int))
            continue
        event(f"commands: Command {result.command}")
        leash_m, start = ENVELOPE.leash.max_distance_m, view.start_ne_m
        if result.command == "velocity":
            speed = math.hypot(result.vn_mps, result.ve_mps)
            assert math.isfinite(result.vn_mps) and math.isfinite(result.ve_mps)
            assert speed <= ENVELOPE.max_speed_mps
            assert ENVELOPE.steady_tilt_rad(speed) <= ENVELOPE.max_tilt_rad
            assert HOLD_RANGE_S[0] <= result.hold_s <= HOLD_RANGE_S[1]
            assert velocity_reach_m(start, result.vn_mps, result.ve_mps, result.hold_s,
                                    ENVELOPE.max_tilt_rad) <= leash_m
        if result.command == "mission":
            assert result.mission is not None and result.mission.segments
            for seg in result.mission.segments:
                for speed in (math.hypot(*seg.velocity_ned_mps), abs(seg.amplitude_mps),
                              seg.max_speed_mps if seg.kind == "position" else 0.0):
                    assert speed <= ENVELOPE.max_speed_mps
                    assert ENVELOPE.steady_tilt_rad(speed) <= ENVELOPE.max_tilt_rad
            assert mission_reach_m(result.mission, ENVELOPE.max_tilt_rad, start_ne_m=start) <= leash_m
    s = checker.stats
    assert s["received"] == s["accepted"] + s["refused"] == len(payloads)
    assert sum(s[c] for c in CATEGORIES) == s["refused"]
    return results


@fuzz_settings("commands")
@given(payloads=st.lists(payload(signed=False), min_size=1, max_size=5), view=VIEWS,
       mono=st.lists(st.floats(0.0, 1e6), min_size=1, max_size=3))
@fuzz_target("commands")
def test_command_checker_answers_every_payload(payloads, view, mono):
    _check_answers(CommandChecker(ENVELOPE), payloads, view, mono)


@fuzz_settings("commands_signed")
@given(payloads=st.lists(payload(signed=True), min_size=1, max_size=5), view=VIEWS,
       mono=st.lists(st.floats(0.0, 1e6), min_size=1, max_size=3), replay=st.booleans())
@fuzz_target("commands_signed")
def test_signed_command_checker_answers_every_payload(payloads, view, mono, replay):
    checker = CommandChecker(ENVELOPE, key=KEY, max_nonces=3, vehicle_id=VEHICLE)
    if replay:  # the same bytes again: a replay must be refused, never accepted twice
        payloads = payloads + payloads[:1]
    results = _check_answers(checker, payloads, view, mono)
    # an authenticated payload is accepted at most once, however often it arrives
    accepted = [p for p, r in zip(payloads, results) if isinstance(r, Command)]
    assert len(accepted) == len(set(accepted)), "a replayed command was accepted"
    for p in accepted:  # and only ever one signed for this vehicle
        assert json.loads(json.loads(p)["signed"])["vehicle_id"] == VEHICLE
