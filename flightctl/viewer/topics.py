"""The flight's topics for Foxglove and ``flight.mcap``: names, JSON schemas and messages. Pure.

One tick's record row (:func:`flightctl.runtime.record.tick_row`) becomes one JSON message on
each topic. Every field is named as the record's column it comes from, so that the topics
together hold all the columns and :mod:`flightctl.viewer.mcap_record` can rebuild the record
from ``flight.mcap`` alone; each message also carries ``tick`` (the row's index in the record,
0-based), which joins the topics back into rows.

The messages are made from the CSV row's text (the cells the record wrote), so no float is
formatted twice and the MCAP holds exactly the CSV's values: numbers are JSON numbers written as
in the CSV, text is quoted, an empty cell or a non-finite number is ``null``.
"""

from __future__ import annotations

import json
import re

from flightctl.runtime.record import COLUMNS

PREFIX = "/flightctl"
TEXT_FIELDS = frozenset({"mode", "state", "velocity_source"})

# topic -> its fields (record columns, and the two equivalent-control values); the order is the
# order of the issue: velocity / target / reference per axis, attitude and setpoint, sliding
# variable and equivalent control, the estimate, altitude and thrust, flight state, loop health
TOPICS: dict[str, tuple[str, ...]] = {
    f"{PREFIX}/velocity/forward": ("t_s", "v_fwd_mps", "target_fwd_mps", "ref_fwd_v_mps"),
    f"{PREFIX}/velocity/right": ("t_s", "v_right_mps", "target_right_mps", "ref_right_v_mps"),
    f"{PREFIX}/velocity/ned": ("t_s", "vn_mps", "ve_mps", "vd_mps", "target_vn_mps", "target_ve_mps",
                               "velocity_fresh", "velocity_age_s", "velocity_source", "velocity_gated"),
    f"{PREFIX}/attitude": ("t_s", "roll_rad", "pitch_rad", "yaw_rad", "roll_sp_rad", "pitch_sp_rad", "yaw_sp_rad",
                           "tilt_limited"),
    f"{PREFIX}/sliding": ("t_s", "sigma_fwd", "sigma_right", "u_fwd_rad", "u_right_rad", "u_eq_fwd_rad",
                          "u_eq_right_rad"),
    f"{PREFIX}/estimate": ("t_s", "est_fwd_theta_rad", "est_fwd_a_mps2", "est_fwd_v_mps", "est_fwd_vd_mps",
                           "est_right_theta_rad", "est_right_a_mps2", "est_right_v_mps", "est_right_vd_mps"),
    f"{PREFIX}/altitude": ("t_s", "z_m", "x_m", "y_m", "thrust_norm", "hover_thrust"),
    f"{PREFIX}/state": ("t_s", "state", "mode", "airborne", "sent", "vehicle_time_s", "wall_s"),
    f"{PREFIX}/loop": ("t_s", "tick_lateness_s", "tick_period_s", "overruns", "skipped_periods", "latency_s",
                       "cpu_s"),
}
VELOCITY_TOPIC = f"{PREFIX}/velocity/forward"

_DESCRIPTIONS = {
    "t_s": "mission/state time (s): the vehicle's clock when the loop paces on it",
    "tick": "the row's index in the flight record (0-based): joins the topics into rows",
    "u_eq_fwd_rad": "equivalent control of the sliding-mode law, forward axis (rad); null for PID",
    "u_eq_right_rad": "equivalent control of the sliding-mode law, right axis (rad); null for PID",
}


def schema(topic: str) -> dict:
    """The JSON schema of ``topic``'s messages (Foxglove shows the fields by it)."""
    props: dict[str, dict] = {"tick": {"type": "integer", "description": _DESCRIPTIONS["tick"]}}
    for f in TOPICS[topic]:
        prop = {"type": ["string", "null"]} if f in TEXT_FIELDS else {"type": ["number", "null"]}
        if f in _DESCRIPTIONS:
            prop["description"] = _DESCRIPTIONS[f]
        props[f] = prop
    return {"title": "flightctl." + topic[len(PREFIX) + 1:].replace("/", "."), "type": "object",
            "properties": props, "required": ["tick", *TOPICS[topic]]}


def schema_name(topic: str) -> str:
    return schema(topic)["title"]


_NUMBER = re.compile(r"-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?")
_TEXT_CACHE: dict[str, str] = {}


def _json_cell(field: str, cell: str) -> str:
    """A record cell (its CSV text) as JSON text: a number as written (the CSV writes floats with
    repr, which is JSON's syntax for every finite float), text quoted, anything else null (an empty
    cell, ``nan``, ``inf``)."""
    if field in TEXT_FIELDS:
        quoted = _TEXT_CACHE.get(cell)
        if quoted is None:
            quoted = json.dumps(cell) if cell else "null"
            if len(_TEXT_CACHE) < 256:  # a handful of modes and states
                _TEXT_CACHE[cell] = quoted
        return quoted
    return cell if _NUMBER.fullmatch(cell) else "null"


def messages(tick: int, cells: list[str]) -> list[tuple[str, bytes]]:
    """One tick's record row (its cells in :data:`COLUMNS` order, as the CSV has them) as (topic,
    JSON bytes) for every topic. No float is formatted again: the cells are the CSV's text."""
    values = {f: _json_cell(f, c) for f, c in zip(COLUMNS, cells)}
    values["tick"] = str(tick)
    return [(topic, ("{" + ",".join([f'"{f}":{values.get(f, "null")}' for f in fields]) + "}").encode())
            for topic, fields in _FIELDS_WITH_TICK]


def log_time_ns(cells: list[str]) -> int:
    """The messages' log time: the vehicle's clock (PX4's boot time, as in its ULog), so a flight's
    MCAP and the autopilot's log line up in Foxglove; the tick's time where the vehicle's is unknown."""
    for i in (_VEHICLE_TIME, _T):
        try:
            x = float(cells[i])
        except (ValueError, IndexError):
            continue
        if 0.0 < x < 1e10:
            return int(round(x * 1e9))
    return 0


_ALL_FIELDS = tuple(dict.fromkeys(f for fields in TOPICS.values() for f in fields))
_VEHICLE_TIME, _T = COLUMNS.index("vehicle_time_s"), COLUMNS.index("t_s")
_FIELDS_WITH_TICK = tuple((topic, ("tick", *fields)) for topic, fields in TOPICS.items())
_missing = set(COLUMNS) - set(_ALL_FIELDS)
if _missing:  # every record column on some topic: flight.mcap alone rebuilds the record
    raise AssertionError(f"record columns on no topic: {sorted(_missing)}")
