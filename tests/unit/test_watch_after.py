"""watch_after: what the vehicle did on its own after flightctl let go, driven by a scripted vehicle
whose clock advances as it is read (no SITL, no wall-clock wait beyond the poll's 10 ms)."""

from __future__ import annotations

from types import SimpleNamespace

from pymavlink.dialects.v20.common import MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_ON_GROUND

from flightctl.runs import TOUCHDOWN_DISARM_WAIT_S, watch_after


class LandingVehicle:
    """In AUTO.LAND from 1 m: touches down at ``touchdown_s``, disarms ``disarm_after_s`` later
    (None: never); its clock advances 0.1 s at each read of it."""

    def __init__(self, touchdown_s: float, disarm_after_s: float | None):
        self.touchdown_s, self.disarm_after_s = touchdown_s, disarm_after_s
        self._t = 0.0
        self.mode = "AUTO.LAND"
        self.attitude = SimpleNamespace(roll_rad=0.01, pitch_rad=0.0)
        self.tm = self

    @property
    def vehicle_time_s(self) -> float:
        self._t += 0.1
        return self._t

    @property
    def position(self):
        return SimpleNamespace(z_m=-max(0.0, 1.0 - self._t / self.touchdown_s))

    @property
    def landed_state(self) -> int:
        return MAV_LANDED_STATE_ON_GROUND if self._t >= self.touchdown_s else MAV_LANDED_STATE_IN_AIR

    @property
    def armed(self) -> bool:
        return self.disarm_after_s is None or self._t < self.touchdown_s + self.disarm_after_s


def test_a_watch_ending_between_touchdown_and_disarm_waits_for_the_disarm():
    after = watch_after(LandingVehicle(touchdown_s=7.5, disarm_after_s=2.0), 8.0)
    assert after["landed"] and not after["armed"] and after["safe"], after
    assert 9.0 < after["watched_s"] < 8.0 + TOUCHDOWN_DISARM_WAIT_S


def test_a_landed_vehicle_that_never_disarms_is_not_safe():
    after = watch_after(LandingVehicle(touchdown_s=3.0, disarm_after_s=None), 8.0)
    assert after["landed"] and after["armed"] and not after["safe"], after
    assert after["watched_s"] >= 8.0 + TOUCHDOWN_DISARM_WAIT_S - 0.5


def test_airborne_in_the_landing_mode_is_safe_and_watched_no_longer():
    after = watch_after(LandingVehicle(touchdown_s=60.0, disarm_after_s=2.0), 8.0)
    assert not after["landed"] and after["armed"] and after["safe"], after
    assert after["watched_s"] < 8.5
