"""COMMAND_LONG / COMMAND_INT, the parameter protocol and LOG_REQUEST_LIST, as PX4 answers them.

:class:`CommandHandler` turns commands into :class:`~sitl.autopilot.commander.Autopilot` calls and always
answers with a COMMAND_ACK (to the sender's address); parameters are exchanged as REAL32
PARAM_VALUEs. Replies go out on the link the request came in on. Hostile input (NaN/inf where
an integer is needed) is DENIED and counted as ``rx_nan``, never raised.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Callable

from ..autopilot.commander import Autopilot, mode_of_main_sub
from .codec import MAV
from .telemetry import MSG_IDS, NAMES_BY_ID, StreamScheduler, TelemetryEncoder

# commands whose first n parameters must be finite integers
# (MAVSDK sends NaN in unused parameters, e.g. ARM_DISARM param2: those stay allowed)
_INT_PARAMS = {MAV.MAV_CMD_DO_SET_MODE: 2, MAV.MAV_CMD_SET_MESSAGE_INTERVAL: 1,
               MAV.MAV_CMD_REQUEST_MESSAGE: 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM: 1}


def param_name(pid) -> str:
    if isinstance(pid, bytes):
        pid = pid.decode(errors="replace")
    return pid.split("\x00", 1)[0].strip()


class CommandHandler:
    def __init__(self, ap: Autopilot, telemetry: TelemetryEncoder, scheduler: StreamScheduler,
                 counters: Counter, statustext: Callable[[int, str], None]):
        self.ap = ap
        self.telemetry = telemetry
        self.scheduler = scheduler
        self.counters = counters
        self.statustext = statustext

    # ------------------------------------------------------------------ commands
    def _ack(self, link, addr: tuple, msg, command: int, result: int) -> None:
        link.send_msg_to(link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                     msg.get_srcComponent()), addr)

    def _send_message_to(self, link, addr: tuple, name: str) -> None:
        data = self.telemetry.encode(link.mav, name)
        if data is not None:
            link.send_to(data, addr)

    def on_command(self, link, msg, addr: tuple) -> None:
        cmd = msg.command
        if msg.get_type() == "COMMAND_INT":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                 msg.param7)
        ok, denied, temp, unsup = (MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_DENIED,
                                   MAV.MAV_RESULT_TEMPORARILY_REJECTED, MAV.MAV_RESULT_UNSUPPORTED)
        ap = self.ap
        int_params = _INT_PARAMS.get(cmd, 0)
        if int_params and not all(math.isfinite(v) and abs(v) < 2**31 for v in p[:int_params]):
            self.counters["rx_nan"] += 1                 # NaN/inf where an integer is needed
            self._ack(link, addr, msg, cmd, denied)
            return
        if cmd == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - 21196) < 0.5
            if p[0] >= 0.5:
                accepted, reason = ap.arm(force)
                res = ok if accepted else (temp if "settled" in reason else denied)
            else:
                accepted, _ = ap.disarm(force)
                res = ok if accepted else denied
        elif cmd == MAV.MAV_CMD_DO_SET_MODE:
            sub = p[2] if math.isfinite(p[2]) and abs(p[2]) < 256 else 0
            mode = mode_of_main_sub(p[1], sub) if int(p[0]) & 1 else None
            if mode is None:
                res = unsup
            else:
                res = ok if ap.set_mode(mode)[0] else denied
        elif cmd == MAV.MAV_CMD_NAV_TAKEOFF:
            res = ok if ap.takeoff(p[6] if math.isfinite(p[6]) else None)[0] else denied
        elif cmd == MAV.MAV_CMD_NAV_LAND:
            res = ok if ap.land()[0] else denied
        elif cmd == MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            res = ok if ap.rtl()[0] else denied
        elif cmd == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_interval(link, int(p[0]), p[1])
        elif cmd == MAV.MAV_CMD_REQUEST_MESSAGE:
            res = self._request_message(int(p[0]))
        elif cmd == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(link, addr, msg, cmd, ok)
            self._send_message_to(link, addr, "AUTOPILOT_VERSION")
            return
        elif cmd == MAV.MAV_CMD_GET_HOME_POSITION:
            res = self._request_message(MSG_IDS["HOME_POSITION"])
        else:
            res = unsup
        self._ack(link, addr, msg, cmd, res)
        if cmd == MAV.MAV_CMD_REQUEST_MESSAGE and res == ok:
            self._send_message_to(link, addr, NAMES_BY_ID[int(p[0])])

    def _set_interval(self, link, msg_id: int, interval_us: float) -> int:
        name = NAMES_BY_ID.get(msg_id)
        if name == "HEARTBEAT":
            return MAV.MAV_RESULT_FAILED        # PX4 keeps its heartbeat at 1 Hz (mavlink_receiver.cpp)
        if name is None or not self.scheduler.set_interval(
                link, name, interval_us, self.ap.t_s, self.ap.vehicle.dt_s):
            return MAV.MAV_RESULT_UNSUPPORTED
        return MAV.MAV_RESULT_ACCEPTED

    def _request_message(self, msg_id: int) -> int:
        if msg_id not in NAMES_BY_ID:
            return MAV.MAV_RESULT_UNSUPPORTED
        if NAMES_BY_ID[msg_id] in self.telemetry.withheld:
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED       # a sensor fault: no valid data
        return MAV.MAV_RESULT_ACCEPTED      # sent right after the ACK by on_command

    # ------------------------------------------------------------------ logs
    def on_log_request_list(self, link, msg, addr: tuple) -> None:
        """The SITL keeps no logs: one LOG_ENTRY with num_logs 0, the log protocol's "none" (PX4
        sends nothing at all then), so that ``flightctl logs list`` says "no logs" at once."""
        link.send_msg_to(link.mav.log_entry_encode(0, 0, 0, 0, 0), addr)

    # ------------------------------------------------------------------ parameters
    def send_param(self, link, addr: tuple, name: str, index: int) -> None:
        self.ap.refresh_readonly_params()
        params = self.ap.params
        link.send_msg_to(link.mav.param_value_encode(name.encode(), params[name],
                                                     MAV.MAV_PARAM_TYPE_REAL32,
                                                     len(params.names), index), addr)

    def on_param_request_list(self, link, msg, addr: tuple) -> None:
        for i, name in enumerate(self.ap.params.names):
            self.send_param(link, addr, name, i)

    def on_param_read(self, link, msg, addr: tuple) -> None:
        params = self.ap.params
        name = param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(params.names):
                name = params.names[msg.param_index]
            else:
                return
        if name in params:
            self.send_param(link, addr, name, params.index(name))

    def on_param_set(self, link, msg, addr: tuple) -> None:
        name = param_name(msg.param_id)
        if name not in self.ap.params:
            self.counters["rx_unknown_param"] += 1
            return
        if not self.ap.set_param(name, float(msg.param_value)):
            self.statustext(MAV.MAV_SEVERITY_WARNING, f"param {name}: rejected")
        # PX4 answers with the (possibly unchanged) current value
        self.send_param(link, addr, name, self.ap.params.index(name))
