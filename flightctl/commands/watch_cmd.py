"""``flightctl watch --mqtt URL``: every vehicle on the broker, live (or one ``--json`` snapshot).

A fleet of a thousand at 10 Hz is ten thousand messages a second: the collector (paho-mqtt's
network thread) keeps only each vehicle's newest payload (no parsing as they come,
:class:`flightctl.service.fleet.FleetSeen`), and rows are made, sorted, filtered and paged only
when shown (:mod:`flightctl.service.fleet`).
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Optional

import typer

from flightctl.commands.common import console, fail, print_json
from flightctl.service.fleet import DEFAULT_STALE_S, SORT_KEYS, FleetSeen, fleet_row, rows, select  # noqa: F401

REFRESH_S = 0.25  # the live table's refresh


class WatchError(Exception):
    """The broker could not be watched (one line)."""


def _collect(url, seconds: float | None, on_update: Callable[[FleetSeen, threading.Lock], None] | None = None,
             connect_timeout_s: float = 5.0) -> FleetSeen:
    """Listen for ``seconds`` (None: until interrupted); ``on_update(seen, lock)`` every REFRESH_S.

    paho-mqtt's own network thread reads the socket (aiomqtt reads one packet per event-loop turn:
    ~2,000 messages a second, a fifth of a 1,000-vehicle fleet); each message is one dict store."""
    import paho.mqtt.client as paho

    seen, lock = FleetSeen(), threading.Lock()
    connected, refused = threading.Event(), []
    clock = time.monotonic
    client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"flightctl-watch-{time.monotonic_ns()}")
    if url.username:
        client.username_pw_set(url.username, url.password)
    if url.tls:
        client.tls_set()

    def on_connect(c, userdata, flags, reason, properties):
        if reason.is_failure:
            refused.append(str(reason))
        else:
            c.subscribe([("flightctl/+/status", 1), ("flightctl/+/telemetry", 0)])
        connected.set()

    def on_message(c, userdata, msg):
        with lock:
            seen.take(msg.topic, msg.payload, clock())

    client.on_connect, client.on_message = on_connect, on_message
    try:
        client.connect(url.host, url.port, keepalive=30)
    except (OSError, ValueError) as exc:
        raise WatchError(f"MQTT {url}: {getattr(exc, 'strerror', None) or exc}") from None
    client.loop_start()
    try:
        if not connected.wait(connect_timeout_s) or refused:
            raise WatchError(f"MQTT {url}: {refused[0] if refused else 'no answer from the broker'}")
        end = None if seconds is None else clock() + seconds
        while end is None or clock() < end:
            time.sleep(REFRESH_S if end is None else min(REFRESH_S, max(0.0, end - clock())))
            if on_update is not None:
                on_update(seen, lock)
    finally:
        client.loop_stop()
        client.disconnect()
    return seen


def _table(seen: FleetSeen, lock: threading.Lock, sort: str, state: str | None, stale_only: bool, page: int,
           page_size: int, stale_s: float):
    from rich.table import Table

    with lock:
        all_rows = rows(seen, time.time(), time.monotonic(), stale_s)
    shown, info = select(all_rows, sort, state, True if stale_only else None, page, page_size)
    states = ", ".join(f"{k} {v}" for k, v in info["by_state"].items())
    t = Table(title=f"flightctl fleet: {info['total']} vehicles ({states}; {info['stale']} stale); "
                    f"page {info['page']}/{info['pages']} of {info['matching']} shown by {sort}")
    for col in ("id", "online", "state", "mode", "v N/E (m/s)", "target N/E", "alt (m)", "controller", "loop p99 (ms)",
                "age (s)"):
        t.add_column(col)

    def f(x, spec="+5.2f"):
        return "-" if not isinstance(x, (int, float)) else format(x, spec)

    for r in shown:
        loop = r["loop"] if isinstance(r["loop"], dict) else {}
        age = f(r["received_age_s"], ".1f")
        t.add_row(r["vehicle_id"], "yes" if r["online"] else "no", r["state"] or "-", r["mode"] or "-",
                  f"{f(r['vn_mps'])} / {f(r['ve_mps'])}", f"{f(r['target_vn_mps'])} / {f(r['target_ve_mps'])}",
                  f(None if not isinstance(r["z_m"], (int, float)) else -r["z_m"], ".1f"), r["controller"] or "-",
                  f(loop.get("lateness_p99_ms"), ".2f"), f"{age} STALE" if r["stale"] else age,
                  style="dim" if r["stale"] else None)
    return t


def register(app: typer.Typer) -> None:
    @app.command("watch")
    def watch_command(
        mqtt: str = typer.Option(..., help="mqtt://USER:PASS@HOST:PORT of the fleet's broker"),
        as_json: bool = typer.Option(False, "--json", help="one snapshot as JSON on stdout, then exit"),
        seconds: float = typer.Option(2.0, "--for", help="with --json: how long to listen for the snapshot (s)"),
        sort: str = typer.Option("id", help=f"order: {', '.join(SORT_KEYS)} (age: the stalest first; lateness: "
                                 "the worst loop p99 first)"),
        state: Optional[str] = typer.Option(None, help="only vehicles in this flight state (mission, waiting, ...; "
                                            "offline: those whose status says so)"),
        stale_only: bool = typer.Option(False, "--stale", help="only the stale ones (no telemetry for --stale-s, or "
                                        "offline)"),
        stale_s: float = typer.Option(DEFAULT_STALE_S, help="no telemetry for this long (s): stale"),
        page: int = typer.Option(1, help="which page (1-based)"),
        page_size: Optional[int] = typer.Option(None, help="vehicles per page (default: all with --json, 40 live)"),
    ) -> None:
        """Every vehicle on the broker: online, state, mode, velocity vs target, loop health (sorted, filtered,
        paged; stale ones marked)."""
        from flightctl.service.mqtt import MqttUrlError, parse_mqtt_url

        try:
            url = parse_mqtt_url(mqtt)
        except MqttUrlError as exc:
            fail(str(exc))
        if not 0.1 <= seconds <= 600:
            fail(f"--for must be in [0.1, 600] s (got {seconds:g})")
        if sort not in SORT_KEYS:
            fail(f"--sort must be one of {', '.join(SORT_KEYS)} (got {sort!r})")
        if not 0.1 <= stale_s <= 3600:
            fail(f"--stale-s must be in [0.1, 3600] s (got {stale_s:g})")
        if page < 1 or (page_size is not None and not 1 <= page_size <= 100_000):
            fail("--page must be >= 1 and --page-size in [1, 100000]")
        try:
            if as_json:
                t0 = time.monotonic()
                seen = _collect(url, seconds)
                shown, info = select(rows(seen, time.time(), time.monotonic(), stale_s), sort, state,
                                     True if stale_only else None, page, page_size)
                print_json({"broker": str(url), "listened_s": time.monotonic() - t0, "messages": seen.messages,
                            **info, "vehicles": shown})
                return
            from rich.live import Live

            size = page_size or 40
            with Live(console=console, refresh_per_second=4) as live:
                _collect(url, None, lambda s, lock: live.update(_table(s, lock, sort, state, stale_only, page, size,
                                                                       stale_s)))
        except WatchError as exc:
            fail(str(exc))
        except KeyboardInterrupt:
            pass
