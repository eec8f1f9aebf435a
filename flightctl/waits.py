"""Waiting on an :class:`asyncio.Event` with a time limit, one way everywhere.

With ``asyncio.timeout``, not ``asyncio.wait_for``: on Python 3.11 ``wait_for`` wraps the wait in a
task of its own each call, and a cancel that meets the wake-up is lost (the MQTT publisher once stayed
pending 2 s after its close cancelled it; a flight's pacer could tick on after a cancel).
"""

from __future__ import annotations

import asyncio


async def wait_set(event: asyncio.Event, timeout_s: float) -> bool:
    """Wait up to ``timeout_s`` for ``event``; whether it is set now (it may be set just as the
    time runs out: a busy event loop runs both in one turn)."""
    try:
        async with asyncio.timeout(max(0.0, timeout_s)):
            await event.wait()
    except TimeoutError:
        pass
    return event.is_set()
