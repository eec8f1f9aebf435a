"""The vehicle's message streams on flightctl's link: asked for at connect, put back at exit.

flightctl asks for ATTITUDE, LOCAL_POSITION_NED and ATTITUDE_TARGET at the loop rate and, on a
link no one else uses, stops the streams it never reads (PX4's onboard link sends ~420
messages/s, of which the runtime reads ~115: at PX4_SIM_SPEED_FACTOR 5 parsing the rest costs
more CPU than the controller). A ground station or mavlink-router on that link needs them (its
map, its HUD), so :meth:`StreamRates.restore` puts every rate flightctl changed back to the
autopilot's default (MAV_CMD_SET_MESSAGE_INTERVAL with interval 0, which PX4 implements as
"default rate") on every exit: a clean end, a failsafe and a crash alike.
"""

from __future__ import annotations

from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV

# streams PX4's onboard link sends that the runtime never reads (trimmed at connect, when allowed)
UNUSED_STREAMS = (MAV.MAVLINK_MSG_ID_HIGHRES_IMU, MAV.MAVLINK_MSG_ID_ODOMETRY, MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                  MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, MAV.MAVLINK_MSG_ID_ALTITUDE, MAV.MAVLINK_MSG_ID_DISTANCE_SENSOR,
                  MAV.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, MAV.MAVLINK_MSG_ID_VFR_HUD,
                  MAV.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT)
RESTORE_TIMEOUT_S = 0.3  # per command attempt (PX4 answers in a few ms)
RESTORE_BUDGET_S = 3.0  # all of them: a vehicle gone silent must not hold the exit up


class StreamRates:
    """The message intervals flightctl changed, and how to put them back."""

    def __init__(self, offboard):
        self.offboard = offboard
        self.changed: list[int] = []  # message ids, in the order asked
        self.restored: list[int] = []
        self.refused: list[int] = []  # the vehicle has no such stream (our SITL has no VFR_HUD, say)
        self.unanswered: list[int] = []

    def ask(self, message_id: int, rate_hz: float) -> None:
        """Ask for ``rate_hz`` (0: stop the stream); remembered for :meth:`restore`."""
        self.offboard.send(codec.message_interval(self.offboard.target(), message_id, rate_hz))
        if message_id not in self.changed:
            self.changed.append(message_id)

    async def restore(self, clock=None) -> None:
        """Every changed stream back to its default rate, each acknowledged (or given up on)."""
        clock = clock or self.offboard.clock
        t_end = clock() + RESTORE_BUDGET_S
        for message_id in self.changed:
            if message_id in self.restored:
                continue
            if clock() >= t_end:
                self.unanswered.append(message_id)
                continue
            result = await self.offboard.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, 0,
                                                 timeout_s=RESTORE_TIMEOUT_S, retries=2)
            if result == MAV.MAV_RESULT_ACCEPTED:
                self.restored.append(message_id)
            else:
                (self.unanswered if result is None else self.refused).append(message_id)

    def summary(self) -> dict:
        name = _message_name
        return {key: [name(m) for m in ids] for key, ids in (
            ("changed", self.changed), ("restored", self.restored), ("refused", self.refused),
            ("unanswered", self.unanswered))}


def _message_name(message_id: int) -> str:
    entry = MAV.mavlink_map.get(message_id)
    return entry.msgname if entry is not None else str(message_id)
