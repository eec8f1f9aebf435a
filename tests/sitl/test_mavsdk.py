"""End to end with MAVSDK-Python 4 (native binding): health, arm, takeoff, offboard roll, land.

MAVSDK's timeouts are wall-clock, so the SITL runs free at a moderate speed (4x), not lockstep.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")

pytestmark = pytest.mark.sitl

SPEED = 4.0


async def _first(agen, predicate, timeout_s: float):
    """First item of an async generator that satisfies predicate (wall timeout)."""
    async def run():
        async for item in agen:
            if predicate(item):
                return item
    try:
        return await asyncio.wait_for(run(), timeout_s)
    finally:
        await agen.aclose()


async def test_mavsdk_takeoff_offboard_roll_land(sitl_factory):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    sitl = sitl_factory(speed=SPEED, gcs=False)
    wall0 = time.monotonic()
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mav:
        await mav.add_any_connection(sitl.mavsdk_url)
        system = await mav.first_autopilot(10.0)
        assert system is not None, "no autopilot discovered"
        action, offboard, telem = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        try:
            health = await _first(telem.subscribe_health(),
                                  lambda h: h.is_global_position_ok and h.is_home_position_ok
                                  and h.is_armable, 15.0)
            assert health.is_local_position_ok
            await action.set_takeoff_altitude(5.0)
            for _ in range(20):                    # arming is refused while "settling"
                try:
                    await action.arm()
                    break
                except ActionError:
                    await asyncio.sleep(0.25)
            await _first(telem.subscribe_armed(), bool, 5.0)
            await action.takeoff()
            await _first(telem.subscribe_position(), lambda p: p.relative_altitude_m > 4.6, 20.0)
            await asyncio.sleep(3.0 / SPEED)       # settle in hold

            pos0 = await _first(telem.subscribe_position_velocity_ned(), lambda p: True, 5.0)
            hover = 0.31                           # roughly hover thrust at 5.96 kg
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, hover))
            await offboard.start()
            await offboard.set_attitude(Attitude(10.0, 0.0, 0.0, hover / math.cos(math.radians(10))))
            await asyncio.sleep(2.0 / SPEED)       # 2 s of simulated time
            pos1 = await _first(telem.subscribe_position_velocity_ned(), lambda p: True, 5.0)
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, hover))
            east_m = pos1.position.east_m - pos0.position.east_m
            north_m = pos1.position.north_m - pos0.position.north_m
            print(f"MAVSDK offboard roll 10 deg for 2 s: east {east_m:+.2f} m, north {north_m:+.2f} m,"
                  f" v_east {pos1.velocity.east_m_s:+.2f} m/s")
            assert east_m > 0.8, east_m
            assert abs(north_m) < 0.5 * east_m
            await offboard.stop()
            await action.land()
            await _first(telem.subscribe_in_air(), lambda a: not a, 30.0)
            try:
                await action.disarm()
            except ActionError:
                pass                               # already auto-disarmed after landing
            await _first(telem.subscribe_armed(), lambda a: not a, 10.0)
        finally:
            for plugin in (action, offboard, telem):
                plugin.destroy() if hasattr(plugin, "destroy") else None
    assert time.monotonic() - wall0 < 60.0
