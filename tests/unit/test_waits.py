"""flightctl.waits.wait_set: an event's wait with a time limit (the pacer's, the MQTT side's, serve's)."""

from __future__ import annotations

import asyncio

import pytest

from flightctl.waits import wait_set


async def test_set_before_during_and_never():
    ev = asyncio.Event()
    assert await wait_set(ev, 0.01) is False  # the time ran out
    asyncio.get_running_loop().call_soon(ev.set)
    assert await wait_set(ev, 5.0) is True  # woken, long before the limit
    assert await wait_set(ev, -1.0) is True  # already set: a past limit still says so


async def test_a_cancel_that_meets_the_wake_up_is_not_lost():
    """The task is cancelled in the same turn as the event is set: the cancel wins (3.11's
    wait_for returned the event's result instead, and the cancelled task ran on)."""
    ev = asyncio.Event()
    task = asyncio.create_task(wait_set(ev, 5.0))
    await asyncio.sleep(0)  # waiting now
    ev.set()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
