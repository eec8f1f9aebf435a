"""A small Foxglove WebSocket client (protocol ``foxglove.websocket.v1``) over the ``websockets``
package, written from the protocol's specification, for the tests: it takes the server's
``serverInfo`` and ``advertise`` (JSON text frames), subscribes to topics (``subscribe``) and
decodes the binary Message Data frames (opcode 0x01, subscription id u32 LE, log time u64 LE ns,
payload).

It offers both names of the protocol, ``foxglove.websocket.v1`` and ``foxglove.sdk.v1``, as the
Foxglove app does: foxglove-sdk's server (0.30) speaks the same protocol under the new name and
refuses a handshake that offers only the old one (HTTP 400), which :func:`misbehave` records.
"""

from __future__ import annotations

import asyncio
import json
import struct
import time
from dataclasses import dataclass, field

import websockets

SUBPROTOCOL = "foxglove.websocket.v1"
SUBPROTOCOL_SDK = "foxglove.sdk.v1"  # the same protocol, renamed by foxglove-sdk
SUBPROTOCOLS = [SUBPROTOCOL, SUBPROTOCOL_SDK]
OP_MESSAGE_DATA = 0x01


@dataclass
class Received:
    server_info: dict | None = None
    channels: dict[str, dict] = field(default_factory=dict)  # topic -> advertised channel
    subscribed_at_s: float | None = None  # monotonic
    messages: dict[str, list[tuple[int, dict]]] = field(default_factory=dict)  # topic -> [(log time ns, doc)]
    closed: str = ""
    subprotocol: str | None = None  # the one the server chose


async def connect(url: str, timeout_s: float):
    """Connect (retrying while the server is not up yet) with the Foxglove subprotocol."""
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            return await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=5)
        except (OSError, websockets.exceptions.InvalidHandshake, asyncio.TimeoutError):
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.05)


async def watch(url: str, topics: list[str], timeout_s: float, connect_timeout_s: float = 60.0) -> Received:
    """Connect, subscribe to ``topics`` once advertised, and collect their messages until the server
    closes the connection (the flight ended) or ``timeout_s``."""
    got = Received()
    ws = await connect(url, connect_timeout_s)
    got.subprotocol = ws.subprotocol
    subs: dict[int, str] = {}
    t_end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < t_end:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.01, t_end - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, str):
                doc = json.loads(frame)
                if doc.get("op") == "serverInfo":
                    got.server_info = doc
                elif doc.get("op") == "advertise":
                    for ch in doc["channels"]:
                        got.channels[ch["topic"]] = ch
                    wanted = [{"id": len(subs) + i + 1, "channelId": got.channels[t]["id"]}
                              for i, t in enumerate(t for t in topics if t in got.channels and t not in subs.values())]
                    if wanted:
                        for s in wanted:
                            subs[s["id"]] = next(t for t, ch in got.channels.items() if ch["id"] == s["channelId"])
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": wanted}))
                        got.subscribed_at_s = got.subscribed_at_s or time.monotonic()
                continue
            if frame[0] != OP_MESSAGE_DATA:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = subs[sub_id]
            got.messages.setdefault(topic, []).append((log_time, json.loads(frame[13:])))
    except websockets.exceptions.ConnectionClosed as exc:
        got.closed = f"closed ({exc.__class__.__name__})"
    finally:
        await ws.close()
    return got


async def misbehave(url: str, connect_timeout_s: float = 60.0) -> list[str]:
    """What a broken viewer does: garbage text and binary frames, unknown ops, a subscription to a
    channel that does not exist, a handshake without the subprotocol, and a connection dropped
    without a close frame. Returns what happened, for the test's message."""
    log = []
    ws = await connect(url, connect_timeout_s)
    await ws.recv()  # serverInfo: the server is talking to us
    for junk in ("{{{ not json", json.dumps({"op": "no-such-op"}), json.dumps({"op": "subscribe"}),
                 json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": 999999}]}),
                 json.dumps({"op": "unsubscribe", "subscriptionIds": [12345]})):
        await ws.send(junk)
    await ws.send(b"\x02\xff\xff\xff\xff garbage binary")
    await ws.send(bytes(range(256)) * 8)
    log.append("garbage sent")
    ws.transport.abort()  # no close frame: the TCP connection just goes
    log.append("dropped")
    for name, offered in (("no subprotocol", None), ("only foxglove.websocket.v1", [SUBPROTOCOL])):
        try:
            plain = await websockets.connect(url, subprotocols=offered, open_timeout=5)
            log.append(f"{name}: accepted as {plain.subprotocol!r}")
            await plain.close()
        except (OSError, websockets.exceptions.InvalidHandshake) as exc:
            log.append(f"{name}: refused ({exc.__class__.__name__}: {str(exc)[:80]})")
    for _ in range(5):  # connect and go, repeatedly
        quick = await connect(url, 5)
        await quick.close()
    log.append("5 quick connections")
    return log
