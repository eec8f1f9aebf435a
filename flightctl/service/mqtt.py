"""The MQTT side of a flight (aiomqtt): status, telemetry, commands and acks (docs/mqtt.md).

A thin adapter: it takes telemetry as a snapshot (a dict) from the runtime, hands each command
payload to ``handle_command(payload) -> ack`` and publishes what comes back. It never blocks the
event loop for the control tick: telemetry and acks wait in bounded queues (the oldest dropped
and counted when the broker is slow), commands are handled one at a time with a yield between
them, and a lost broker is reconnected with back-off while the flight goes on.
"""

from __future__ import annotations

import asyncio
import collections
import json
import ssl
import time
from dataclasses import dataclass
from typing import Callable
from urllib.parse import unquote, urlsplit

import aiomqtt

from flightctl.jsonio import dumps
from flightctl.waits import wait_set

TOPIC_ROOT = "flightctl"
# commands waiting for the handler: a second of a 1000/s flood (the rate limit answers them in
# microseconds each); beyond it aiomqtt discards, and ``commands_dropped`` counts what it discarded
INCOMING_QUEUE = 1024


class _CountingQueue(asyncio.Queue):
    """aiomqtt's incoming queue, bounded, counting in ``stats`` what a full queue makes it discard."""

    def __init__(self, maxsize: int, stats: dict):
        super().__init__(maxsize)
        self.stats = stats

    def put_nowait(self, item) -> None:
        try:
            super().put_nowait(item)
        except asyncio.QueueFull:
            self.stats["commands_dropped"] += 1
            raise


class MqttUrlError(ValueError):
    """An MQTT URL that cannot be used (one line)."""


@dataclass(frozen=True)
class MqttUrl:
    host: str
    port: int
    username: str | None = None
    password: str | None = None
    tls: bool = False

    def __str__(self) -> str:  # never the password
        user = f"{self.username}@" if self.username else ""
        return f"{'mqtts' if self.tls else 'mqtt'}://{user}{self.host}:{self.port}"


def parse_mqtt_url(url: str) -> MqttUrl:
    """``mqtt://USER:PASS@HOST:PORT`` (1883 by default) or ``mqtts://...`` (TLS, 8883)."""
    parts = urlsplit(url)
    if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
        raise MqttUrlError(f"bad MQTT URL {_redact(url)!r}: expected mqtt://USER:PASS@HOST:PORT (or mqtts://)")
    try:
        port = parts.port or (8883 if parts.scheme == "mqtts" else 1883)
    except ValueError:
        raise MqttUrlError(f"bad MQTT URL {_redact(url)!r}: the port must be a number in 1-65535") from None
    return MqttUrl(parts.hostname, port, unquote(parts.username) if parts.username else None,
                   unquote(parts.password) if parts.password else None, parts.scheme == "mqtts")


def _redact(url: str) -> str:
    parts = urlsplit(url)
    if parts.password:
        return url.replace(f":{parts.password}@", ":***@")
    return url


def topic(vehicle_id: str, leaf: str) -> str:
    return f"{TOPIC_ROOT}/{vehicle_id}/{leaf}"


def check_vehicle_id(vehicle_id: str) -> str:
    """A vehicle id is one topic level: letters, digits, ``-`` and ``_`` (no wildcards, no ``/``)."""
    if not (1 <= len(vehicle_id) <= 64) or not all(c.isalnum() or c in "-_" for c in vehicle_id):
        raise MqttUrlError(f"bad --vehicle-id {vehicle_id!r}: 1-64 letters, digits, '-' or '_'")
    return vehicle_id


class MqttService:
    """``status``: the retained online message (a dict, or a callable read at each connect, so the
    status a reconnect publishes is current); ``snapshot()``: one telemetry message;
    ``handle_command(payload)``: the ack of a command (checked and applied by the caller)."""

    def __init__(self, url: MqttUrl, vehicle_id: str, status: dict | Callable[[], dict], snapshot: Callable[[], dict],
                 handle_command: Callable[[bytes], dict], telemetry_hz: float = 10.0, tls_ca: str | None = None,
                 queue_size: int = 50, say: Callable[[str], None] = lambda text: None):
        if tls_ca is not None and not url.tls:  # a CA for a plain connection would only look secure
            raise MqttUrlError(f"a TLS CA needs an mqtts:// URL (got {url})")
        self.url = url
        self.vehicle_id = vehicle_id
        self.status = status
        self.snapshot = snapshot
        self.handle_command = handle_command
        self.period_s = 1.0 / telemetry_hz
        self.tls_ca = tls_ca
        self.say = say
        self._telemetry: collections.deque = collections.deque(maxlen=queue_size)
        self._acks: collections.deque = collections.deque(maxlen=INCOMING_QUEUE)  # an ack for each waiting command
        self._ack_in_flight: dict | None = None  # the ack being published
        self._wake = asyncio.Event()
        self._closing = asyncio.Event()
        self.stats = {"connected": False, "reconnects": 0, "telemetry_sent": 0, "telemetry_dropped": 0,
                      "commands": 0, "commands_dropped": 0, "acks_sent": 0, "acks_dropped": 0, "last_error": ""}

    # -- the connection ------------------------------------------------------------------------
    def _client(self) -> aiomqtt.Client:
        offline = json.dumps({"vehicle_id": self.vehicle_id, "online": False})
        tls_context = None
        if self.url.tls:
            tls_context = ssl.create_default_context(cafile=self.tls_ca)
        return aiomqtt.Client(self.url.host, self.url.port, username=self.url.username, password=self.url.password,
                              identifier=f"flightctl-{self.vehicle_id}", keepalive=10, timeout=5.0,
                              will=aiomqtt.Will(topic(self.vehicle_id, "status"), offline, qos=1, retain=True),
                              tls_context=tls_context, max_queued_incoming_messages=INCOMING_QUEUE,
                              queue_type=self._incoming_queue)

    def _incoming_queue(self, maxsize: int = 0) -> _CountingQueue:
        return _CountingQueue(maxsize, self.stats)

    async def run(self) -> None:
        """Until cancelled or :meth:`close`: connect, serve, and reconnect with back-off (0.5 s to 8 s)."""
        backoff = 0.5
        while not self._closing.is_set():
            try:
                async with self._client() as client:
                    self.stats["connected"], backoff = True, 0.5
                    self.say(f"MQTT connected to {self.url} as {self.vehicle_id}")
                    await client.publish(topic(self.vehicle_id, "status"), dumps(
                        {**self.status_doc(), "online": True, "t_unix_s": time.time()}, indent=None), qos=1,
                        retain=True)
                    await client.subscribe(topic(self.vehicle_id, "cmd"), qos=0)
                    await self._serve(client)
                    return
            except aiomqtt.MqttError as exc:
                self.stats["last_error"] = str(exc)
            self.stats["connected"] = False
            if self._closing.is_set():
                return
            self.stats["reconnects"] += 1
            await wait_set(self._closing, backoff)
            backoff = min(2.0 * backoff, 8.0)

    async def _serve(self, client: aiomqtt.Client) -> None:
        tasks = [asyncio.create_task(self._commands(client)), asyncio.create_task(self._publisher(client)),
                 asyncio.create_task(self._closing.wait())]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t.exception() is not None:
                    raise t.exception()
            for t in tasks:  # closing: no more commands taken, no more telemetry
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            # the acks still waiting go out first: an abort ends the flight within a few ticks, and its
            # ack is the operator's only word that it was taken (it was lost to this close in CI)
            pending = [self._ack_in_flight] if self._ack_in_flight is not None else []
            pending += list(self._acks)
            self._acks.clear()
            for doc in pending:
                await self._send_ack(client, doc)
            self._ack_in_flight = None
            # and the goodbye (retained), so the fleet sees a clean "offline", not the will
            await client.publish(topic(self.vehicle_id, "status"), json.dumps(
                {"vehicle_id": self.vehicle_id, "online": False, "t_unix_s": time.time()}), qos=1, retain=True)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def close(self) -> None:
        self._closing.set()

    def status_doc(self) -> dict:
        """The status as published at the next connect (before ``online`` and ``t_unix_s``)."""
        return dict(self.status() if callable(self.status) else self.status)

    # -- in and out ----------------------------------------------------------------------------
    async def _commands(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            payload = message.payload if isinstance(message.payload, bytes) else str(message.payload).encode()
            self.stats["commands"] += 1
            self._queue(self._acks, self.handle_command(payload), "acks_dropped")
            await asyncio.sleep(0)  # one command at a time: a flood cannot hold the event loop

    async def _publisher(self, client: aiomqtt.Client) -> None:
        next_s = time.monotonic()
        while True:
            now = time.monotonic()
            if now >= next_s:
                self._queue(self._telemetry, self.snapshot(), "telemetry_dropped")
                next_s = max(next_s + self.period_s, now)  # no burst after a stall
            while self._acks:
                self._ack_in_flight = self._acks.popleft()  # sent again at close if this publish is cut short
                await self._send_ack(client, self._ack_in_flight)
                self._ack_in_flight = None
            while self._telemetry:
                await client.publish(topic(self.vehicle_id, "telemetry"), dumps(self._telemetry.popleft(), indent=None),
                                     qos=0, timeout=2.0)
                self.stats["telemetry_sent"] += 1
            self._wake.clear()
            await wait_set(self._wake, next_s - time.monotonic())

    async def _send_ack(self, client: aiomqtt.Client, doc: dict) -> None:
        await client.publish(topic(self.vehicle_id, "ack"), dumps(doc, indent=None), qos=0, timeout=2.0)
        self.stats["acks_sent"] += 1

    def _queue(self, queue: collections.deque, item: dict, dropped: str) -> None:
        if len(queue) == queue.maxlen:
            self.stats[dropped] += 1  # the oldest goes: the broker is slower than we produce
        queue.append(item)
        self._wake.set()
