"""``flightctl watch --mqtt URL``: every vehicle on the broker, live (or one ``--json`` snapshot)."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Optional

import typer

from flightctl.commands.common import console, fail, print_json


def fleet_row(vehicle_id: str, status: dict | None, telemetry: dict | None, now_unix_s: float) -> dict:
    """One vehicle as ``watch`` shows it: its retained status and its newest telemetry."""
    t = telemetry or {}
    age = now_unix_s - t["t_unix_s"] if "t_unix_s" in t else None
    return {"vehicle_id": vehicle_id, "online": bool(status and status.get("online")),
            "version": (status or {}).get("version"), "gains": (status or {}).get("gains"),
            "controller": t.get("controller", (status or {}).get("controller")),
            "state": t.get("state"), "mode": t.get("mode"), "armed": t.get("armed"),
            "vn_mps": t.get("vn_mps"), "ve_mps": t.get("ve_mps"),
            "target_vn_mps": t.get("target_vn_mps"), "target_ve_mps": t.get("target_ve_mps"),
            "z_m": t.get("z_m"), "loop": t.get("loop"), "telemetry_age_s": age}


async def _collect(url, seconds: float | None, on_update) -> dict:
    import aiomqtt

    status: dict[str, dict] = {}
    telemetry: dict[str, dict] = {}
    async with aiomqtt.Client(url.host, url.port, username=url.username, password=url.password,
                              identifier=f"flightctl-watch-{time.monotonic_ns()}", timeout=5.0) as client:
        await client.subscribe("flightctl/+/status", qos=1)
        await client.subscribe("flightctl/+/telemetry", qos=0)
        end = None if seconds is None else time.monotonic() + seconds
        messages = client.messages
        while end is None or time.monotonic() < end:
            timeout = None if end is None else max(0.0, end - time.monotonic())
            try:
                message = await asyncio.wait_for(anext(messages), timeout=timeout)
            except asyncio.TimeoutError:
                break
            parts = str(message.topic).split("/")
            try:
                doc = json.loads(message.payload)
            except (TypeError, ValueError):
                continue  # not ours
            if len(parts) != 3 or not isinstance(doc, dict):
                continue
            (status if parts[2] == "status" else telemetry)[parts[1]] = doc
            on_update(status, telemetry)
    return {"status": status, "telemetry": telemetry}


def _table(status: dict, telemetry: dict):
    from rich.table import Table

    now = time.time()
    t = Table(title=f"flightctl fleet ({len(set(status) | set(telemetry))} vehicles)")
    for col in ("id", "online", "state", "mode", "v N/E (m/s)", "target N/E", "alt (m)", "controller", "loop p99 (ms)",
                "age (s)"):
        t.add_column(col)

    def f(x, spec="+5.2f"):
        return "-" if x is None else format(x, spec)

    for vid in sorted(set(status) | set(telemetry)):
        r = fleet_row(vid, status.get(vid), telemetry.get(vid), now)
        loop = r["loop"] or {}
        t.add_row(vid, "yes" if r["online"] else "no", r["state"] or "-", r["mode"] or "-",
                  f"{f(r['vn_mps'])} / {f(r['ve_mps'])}", f"{f(r['target_vn_mps'])} / {f(r['target_ve_mps'])}",
                  f(None if r["z_m"] is None else -r["z_m"], ".1f"), r["controller"] or "-",
                  f(loop.get("lateness_p99_ms"), ".2f"), f(r["telemetry_age_s"], ".1f"))
    return t


def register(app: typer.Typer) -> None:
    @app.command("watch")
    def watch_command(
        mqtt: str = typer.Option(..., help="mqtt://USER:PASS@HOST:PORT of the fleet's broker"),
        as_json: bool = typer.Option(False, "--json", help="one snapshot as JSON on stdout, then exit"),
        seconds: float = typer.Option(2.0, "--for", help="with --json: how long to listen for the snapshot (s)"),
    ) -> None:
        """Every vehicle on the broker: online, state, mode, velocity vs target, loop health."""
        import aiomqtt

        from flightctl.service.mqtt import MqttUrlError, parse_mqtt_url

        try:
            url = parse_mqtt_url(mqtt)
        except MqttUrlError as exc:
            fail(str(exc))
        if not 0.1 <= seconds <= 600:
            fail(f"--for must be in [0.1, 600] s (got {seconds:g})")
        try:
            if as_json:
                got = asyncio.run(_collect(url, seconds, lambda s, t: None))
                now = time.time()
                ids = sorted(set(got["status"]) | set(got["telemetry"]))
                print_json({"broker": str(url), "vehicles": [fleet_row(v, got["status"].get(v), got["telemetry"].get(v),
                                                                        now) for v in ids]})
                return
            from rich.live import Live

            with Live(_table({}, {}), console=console, refresh_per_second=4) as live:
                asyncio.run(_collect(url, None, lambda s, t: live.update(_table(s, t))))
        except aiomqtt.MqttError as exc:
            fail(f"MQTT {url}: {exc}")
        except KeyboardInterrupt:
            pass
