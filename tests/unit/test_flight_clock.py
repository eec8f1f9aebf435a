"""The flight clock (lockstep: the vehicle's clock, batch by batch) and the take-off retried like
arming, driven by a scripted vehicle whose clock advances only when a batch is stepped."""

from __future__ import annotations

import asyncio

from flightctl.flight_clock import LockstepClock, WallClock
from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.offboard import CommandRefused, Offboard
from flightctl.mavlink.telemetry import Telemetry


class FakeWall:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_a_pause_ends_at_the_next_batch_and_a_sleep_is_vehicle_time():
    vehicle = {"t": 0.0}
    wall = FakeWall()
    clock = LockstepClock(lambda: vehicle["t"], wall)
    woke: list[float] = []

    async def scenario():
        async def sleeper():
            await clock.sleep(0.1)
            woke.append(vehicle["t"])

        task = asyncio.create_task(sleeper())
        for _ in range(10):  # ten 20 ms batches, each a turn of the loop apart
            await asyncio.sleep(0)
            vehicle["t"] = round(vehicle["t"] + 0.02, 6)
            wall.t += 0.001  # (lockstep is ~20x real time: the wall clock barely moves)
            clock.on_batch()
            await asyncio.sleep(0)
        await asyncio.wait_for(task, 1.0)

    asyncio.run(scenario())
    assert woke == [0.1]  # the batch that reached 0.1 s of vehicle time, not 0.1 s of wall time
    assert clock.now() == vehicle["t"]


def test_until_wakes_only_at_the_batch_where_its_condition_holds():
    """The decisions of ``while not cond(): await pause()``, looked at in on_batch: a batch that
    leaves the condition false wakes nobody; one whose condition raises wakes the waiter, which
    meets the error itself; with no batches the wall poll still looks again."""
    vehicle = {"t": 0.0}
    wall = FakeWall()
    clock = LockstepClock(lambda: vehicle["t"], wall, poll_wall_s=0.01)
    looked: list[float] = []
    steps = {"task": 0}

    def reached_0_1() -> bool:
        looked.append(vehicle["t"])
        return vehicle["t"] >= 0.1

    calls = {"broken": 0}

    def broken() -> bool:  # false when the waiter first looks, then a bug of its own
        calls["broken"] += 1
        if calls["broken"] > 1:
            raise ZeroDivisionError("the condition's own bug")
        return False

    async def scenario():
        async def waiter():
            await clock.until(reached_0_1)
            steps["task"] = vehicle["t"]

        task = asyncio.create_task(waiter())
        await asyncio.sleep(0)
        for _ in range(8):
            vehicle["t"] = round(vehicle["t"] + 0.02, 6)
            clock.on_batch()
            await asyncio.sleep(0)
            await asyncio.sleep(0)
        await asyncio.wait_for(task, 1.0)
        assert not clock._conditions  # nobody left waiting
        failing = asyncio.create_task(clock.until(broken))
        await asyncio.sleep(0)
        assert not failing.done()
        clock.on_batch()
        try:
            await asyncio.wait_for(failing, 1.0)
        except ZeroDivisionError:
            pass
        else:
            raise AssertionError("the condition's error did not reach its waiter")
        silent = {"ok": False}
        quiet = asyncio.create_task(clock.until(lambda: silent["ok"]))
        await asyncio.sleep(0.02)  # no batch: the wall poll looks again
        silent["ok"] = True
        await asyncio.wait_for(quiet, 1.0)

    asyncio.run(scenario())
    assert steps["task"] == 0.1
    assert looked == [0.0, 0.02, 0.04, 0.06, 0.08, 0.1, 0.1]  # each batch once, and the waiter's own look at the end


def test_without_batches_the_wall_clock_counts_after_the_grace():
    wall = FakeWall()
    clock = LockstepClock(lambda: 5.0, wall, grace_wall_s=1.0)
    clock.on_batch()
    wall.t += 0.5
    assert clock.now() == 5.0
    wall.t += 2.0  # 2.5 s without a batch: 1.5 s beyond the grace
    assert clock.now() == 6.5
    clock.on_batch()  # the batches resume: the time counted stays (the clock never goes back)
    assert clock.now() == 6.5


class RefusingVehicle:
    """Answers ARM and TAKEOFF: the take-off denied ``denials`` times, the first time after an
    auto-disarm (as a SITL that disarmed before the take-off, COM_DISARM_PRFLT)."""

    def __init__(self, tm: Telemetry, denials: int):
        self.tm, self.denials, self.log = tm, denials, []
        self.armed = False
        self._heartbeat()

    def _heartbeat(self) -> None:
        self.tm.heartbeat = codec.Heartbeat(1, MAV.MAV_AUTOPILOT_PX4, MAV.MAV_TYPE_HEXAROTOR, self.armed, "AUTO.LOITER")

    def send(self, msg) -> None:
        if msg.get_type() != "COMMAND_LONG":
            return
        if msg.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = True
            self.log.append("arm")
            self.tm.acks[msg.command] = MAV.MAV_RESULT_ACCEPTED
        elif msg.command == MAV.MAV_CMD_NAV_TAKEOFF:
            if self.denials > 0:
                self.denials -= 1
                self.log.append("takeoff denied")
                self.tm.statustext.append("Takeoff denied: disarm")
                self.armed = False  # it disarmed on its own before the take-off came
                self.tm.acks[msg.command] = MAV.MAV_RESULT_DENIED
            else:
                self.log.append("takeoff")
                self.tm.acks[msg.command] = MAV.MAV_RESULT_ACCEPTED
        self._heartbeat()


def _offboard(denials: int):
    tm = Telemetry(system_id=1, component_id=1)
    v = RefusingVehicle(tm, denials)
    said: list[str] = []
    clock = WallClock()
    clock.pause = _no_wait  # the vehicle answers at once: no need to wait on any clock
    clock.sleep = lambda s: _no_wait()
    return Offboard(v.send, tm, lambda: 1, say=said.append, flight_clock=clock), v, said


async def _no_wait() -> None:
    await asyncio.sleep(0)


def test_a_take_off_denied_is_retried_and_the_vehicle_armed_again_first():
    off, v, said = _offboard(denials=2)
    asyncio.run(off.take_off(30.0))
    assert v.log == ["arm", "takeoff denied", "arm", "takeoff denied", "arm", "takeoff"]
    assert said[0] == "takeoff refused (Takeoff denied: disarm); retrying in 0.5 s"


def test_a_take_off_denied_for_the_whole_timeout_is_one_line():
    off, v, said = _offboard(denials=10**6)
    off.flight_clock.now = iter(float(k) for k in range(10**6)).__next__  # a second per look
    try:
        asyncio.run(off.take_off(10.0))
    except CommandRefused as exc:
        assert str(exc) == "takeoff refused for 10 s (Takeoff denied: disarm)"
    else:
        raise AssertionError("a take-off denied for good was not refused")
