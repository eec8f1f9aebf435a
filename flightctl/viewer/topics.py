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
import operator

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
    f"{PREFIX}/autopilot_target": ("t_s", "autopilot_roll_sp_rad", "autopilot_pitch_sp_rad", "autopilot_thrust",
                                   "autopilot_target_age_s"),
    f"{PREFIX}/sliding": ("t_s", "sigma_fwd", "sigma_right", "u_fwd_rad", "u_right_rad", "u_eq_fwd_rad",
                          "u_eq_right_rad"),
    f"{PREFIX}/estimate": ("t_s", "est_fwd_theta_rad", "est_fwd_a_mps2", "est_fwd_v_mps", "est_fwd_vd_mps",
                           "est_right_theta_rad", "est_right_a_mps2", "est_right_v_mps", "est_right_vd_mps",
                           "hover_filter"),
    f"{PREFIX}/altitude": ("t_s", "z_m", "x_m", "y_m", "thrust_norm", "hover_thrust", "target_vu_mps", "ref_vu_mps",
                           "sigma_z", "u_z"),
    f"{PREFIX}/state": ("t_s", "state", "mode", "airborne", "sent", "vehicle_time_s", "wall_s"),
    f"{PREFIX}/loop": ("t_s", "tick_lateness_s", "tick_period_s", "overruns", "skipped_periods", "latency_s",
                       "cpu_s", "link_rtt_s", "link_delay_s"),
}
VELOCITY_TOPIC = f"{PREFIX}/velocity/forward"

_DESCRIPTIONS = {
    "t_s": "mission/state time (s): the vehicle's clock when the loop paces on it",
    "tick": "the row's index in the flight record (0-based): joins the topics into rows",
    "u_eq_fwd_rad": "equivalent control of the sliding-mode law, forward axis (rad); null for PID",
    "u_eq_right_rad": "equivalent control of the sliding-mode law, right axis (rad); null for PID",
    "ref_vu_mps": "the vertical RM-ISMC's reference climb rate (m/s, up); null for the altitude PI",
    "sigma_z": "the vertical RM-ISMC's sliding variable; null for the altitude PI",
    "u_z": "the collective sent relative to the hover thrust (thrust / hover - 1)",
    "target_vu_mps": "the altitude hold's climb-rate target (m/s, up)",
    "link_rtt_s": "the offboard link's round trip (s, TIMESYNC, median of the latest 5; the vehicle's clock in lockstep)",
    "link_delay_s": "the dead time RM-ISMC's predictor carries beyond its design's (s): the link's excess delay",
    "hover_filter": "1 while RM-ISMC flies its hover filter ([kalman] hover_r_v: a zero target held 2 s), else 0",
    "autopilot_target_age_s": "age of the autopilot's ATTITUDE_TARGET on this tick (s, the vehicle's clock)",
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


_NUMBER_START = frozenset("-0123456789")
_DIGITS = frozenset("0123456789")


def _quote(cell: str) -> str:
    return json.dumps(cell) if cell else "null"


def messages(tick: int, cells: list[str]) -> list[tuple[str, bytes]]:
    """One tick's record row (its cells in :data:`COLUMNS` order, as the CSV has them) as (topic,
    JSON bytes) for every topic. No float is formatted again: the cells are the CSV's text.

    A numeric cell goes into the JSON as written: the record's writer writes floats with repr
    (JSON's syntax for every finite float), ints, and fixed-point formats; what it writes that JSON
    has no number for (``nan``, ``inf``, ``-inf``, an empty cell, ``True``) starts or ends with
    something other than a digit, and becomes null."""
    start, digits = _NUMBER_START, _DIGITS
    json_cells = [c if c and c[0] in start and c[-1] in digits else "null" for c in cells]
    for i in _TEXT_INDEXES:
        json_cells[i] = _quote(cells[i]) if i < len(cells) else "null"
    json_cells.append(str(tick))
    return [(topic, (template % pick(json_cells)).encode()) for topic, template, pick in _TEMPLATES]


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
_TEXT_INDEXES = tuple(i for i, c in enumerate(COLUMNS) if c in TEXT_FIELDS)


def _template(fields: tuple[str, ...]) -> tuple[str, operator.itemgetter]:
    """The topic's JSON with a %s per field, and what picks its fields' JSON text out of a row's
    (the tick's text last, after the columns)."""
    names = ("tick", *fields)
    text = "{" + ",".join(f'"{f}":%s' for f in names) + "}"
    index = [len(COLUMNS) if f == "tick" else COLUMNS.index(f) for f in names]
    return text, operator.itemgetter(*index)


_TEMPLATES = tuple((topic, *_template(fields)) for topic, fields in TOPICS.items())
_missing = set(COLUMNS) - set(_ALL_FIELDS)
if _missing:  # every record column on some topic: flight.mcap alone rebuilds the record
    raise AssertionError(f"record columns on no topic: {sorted(_missing)}")
