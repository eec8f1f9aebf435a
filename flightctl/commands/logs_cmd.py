"""``flightctl logs list|fetch``: the vehicle's logs over MAVLink's log protocol (what
QGroundControl's Log Download uses), from the companion computer (:mod:`flightctl.mavlink.logs`)."""

from __future__ import annotations

import asyncio
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from flightctl.commands.common import console, fail, new_run_dir, print_json
from flightctl.exits import ExitCode
from flightctl.mavlink.codec import COMPANION_COMPONENT_ID

logs_app = typer.Typer(help="The vehicle's logs (PX4's ULogs) over MAVLink: list them, download one.",
                       no_args_is_help=True, rich_markup_mode=None)

_CONNECT_HELP = ("udp://:14540, udpin://HOST:PORT, udpout://HOST:PORT, tcp://HOST:PORT, tcpin://HOST:PORT, "
                 "serial:///dev/ttyACM0:921600 or /dev/ttyACM0")


def _check(connect: str, baud, system_id, component_id, target_system, connect_timeout: float, signing_key_file):
    """Bad options fail in one line (exit 2) before anything is opened; the signing key, if any."""
    from flightctl.mavlink.link import LinkError, parse_url
    from flightctl.mavlink.signing import SigningKeyError, load_key

    try:
        parse_url(connect, baud)
    except LinkError as exc:
        fail(str(exc))
    for name, value in (("--system-id", system_id), ("--component-id", component_id),
                        ("--target-system", target_system)):
        if value is not None and not 1 <= value <= 255:
            fail(f"{name} must be in [1, 255] (got {value})")
    if not 0.5 <= connect_timeout <= 3600:
        fail(f"--connect-timeout must be in [0.5, 3600] s (got {connect_timeout:g})")
    if signing_key_file is None:
        return None
    try:
        return load_key(signing_key_file)
    except SigningKeyError as exc:
        fail(str(exc))


def _run(connect: str, job, **session):
    """Open a :class:`~flightctl.mavlink.logs.LogSession`, run ``job(session)``; a vehicle that
    never answers (or stops answering) exits 4 with the reason, a link that cannot open 2."""
    from flightctl.mavlink.link import LinkError
    from flightctl.mavlink.logs import LogError, LogSession

    async def main():
        async with LogSession(connect, **session) as s:
            return await job(s)

    try:
        return asyncio.run(main())
    except LogError as exc:
        fail(str(exc), ExitCode.NOT_FLOWN)
    except LinkError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"link {connect}: {exc.strerror or exc}")
    except KeyboardInterrupt:  # the download's part file is already removed (fetch cleans up on cancellation)
        print("flightctl: interrupted", file=sys.stderr)
        raise typer.Exit(130) from None


def _size_text(size_bytes: int) -> str:
    return f"{size_bytes / 1e6:.1f} MB" if size_bytes >= 100_000 else f"{size_bytes / 1e3:.1f} kB"


# the options both commands share (typer reads them from each signature)
def _connect_option():
    return typer.Option("udpin://0.0.0.0:14540", help=_CONNECT_HELP)


@logs_app.command("list")
def logs_list(
    connect: str = _connect_option(),
    baud: Optional[int] = typer.Option(None, help="serial baud rate where the URL gives none (default 115200)"),
    system_id: Optional[int] = typer.Option(None, help="our MAVLink system id (default: the vehicle's)"),
    component_id: int = typer.Option(COMPANION_COMPONENT_ID, help="our MAVLink component id (191: onboard computer)"),
    target_system: Optional[int] = typer.Option(None, help="the vehicle's system id when several share the link "
                                                "(default: the first HEARTBEAT)"),
    signing_key_file: Optional[Path] = typer.Option(None, "--signing-key", help="MAVLink 2 signing key file"),
    connect_timeout: float = typer.Option(10.0, help="seconds to wait for the vehicle's HEARTBEAT"),
    as_json: bool = typer.Option(False, "--json", help="the list as one JSON document on stdout"),
) -> None:
    """The vehicle's logs: id, time (UTC) and size of each (LOG_REQUEST_LIST)."""
    from flightctl.mavlink.logs import entry_doc, utc_text

    key = _check(connect, baud, system_id, component_id, target_system, connect_timeout, signing_key_file)

    async def job(s):
        return s.tm.system_id, await s.client.list_logs()

    vehicle, logs = _run(connect, job, connect_timeout_s=connect_timeout, system_id=system_id,
                         component_id=component_id, target_system=target_system, baud=baud, signing_key=key)
    if as_json:
        print_json({"connect": connect, "vehicle_system_id": vehicle, "num_logs": len(logs),
                    "logs": [entry_doc(e) for e in logs]})
    if not logs:
        console.print(f"no logs on system {vehicle}")
        return
    from rich.table import Table

    t = Table(title=f"logs on system {vehicle}")
    for col in ("id", "time (UTC)", "size"):
        t.add_column(col)
    for e in logs:
        t.add_row(str(e.log_id), utc_text(e.time_utc_s) or "-", _size_text(e.size_bytes))
    console.print(t)


@logs_app.command("fetch")
def logs_fetch(
    log_id: Optional[int] = typer.Argument(None, metavar="[ID]", help="the log's id (from logs list)"),
    last: bool = typer.Option(False, "--last", help="the newest log (by time) instead of an ID"),
    out: Optional[Path] = typer.Option(None, "--out", help="folder for the log (new or empty; default "
                                       "runs/<time>-logs)"),
    connect: str = _connect_option(),
    baud: Optional[int] = typer.Option(None, help="serial baud rate where the URL gives none (default 115200)"),
    system_id: Optional[int] = typer.Option(None, help="our MAVLink system id (default: the vehicle's)"),
    component_id: int = typer.Option(COMPANION_COMPONENT_ID, help="our MAVLink component id (191: onboard computer)"),
    target_system: Optional[int] = typer.Option(None, help="the vehicle's system id when several share the link "
                                                "(default: the first HEARTBEAT)"),
    signing_key_file: Optional[Path] = typer.Option(None, "--signing-key", help="MAVLink 2 signing key file"),
    connect_timeout: float = typer.Option(10.0, help="seconds to wait for the vehicle's HEARTBEAT"),
    as_json: bool = typer.Option(False, "--json", help="what was downloaded as one JSON document on stdout"),
) -> None:
    """Download one log (LOG_REQUEST_DATA) into DIR/<id>-<YYYYmmdd-HHMMSS>.ulg: checked against the
    listed size, never a partial file under that name, never over an existing file."""
    from flightctl.mavlink.logs import log_file_name, newest

    if (log_id is None) == (not last):
        fail("give a log ID or --last (one of them)")
    if log_id is not None and not 0 <= log_id <= 0xFFFF:
        fail(f"log ID must be in [0, 65535] (got {log_id})")
    key = _check(connect, baud, system_id, component_id, target_system, connect_timeout, signing_key_file)
    existed = out is not None and out.exists()
    folder = new_run_dir(out, "logs")
    shown = [0.0]

    def progress(done: int, size: int) -> None:
        now = time.monotonic()
        if now - shown[0] >= 2.0 or done == size:
            shown[0] = now
            console.print(f"  {done / size * 100 if size else 100:5.1f} % of {_size_text(size)}")

    async def job(s):  # fail() inside ends the session (its link closed) and the command
        logs = await s.client.list_logs()
        if not logs:
            fail(f"system {s.tm.system_id} has no logs", ExitCode.NOT_FLOWN)
        if last:
            entry = newest(logs)
        else:
            entry = next((e for e in logs if e.log_id == log_id), None)
            if entry is None:
                fail(f"log {log_id} is not on the vehicle (its ids: {', '.join(str(e.log_id) for e in logs)})")
        if s.armed:
            console.print(f"the vehicle is armed: log {entry.log_id} may still be growing; the download stops at "
                          f"the {entry.size_bytes} bytes listed")
        console.print(f"fetching log {entry.log_id} ({_size_text(entry.size_bytes)}) from system {s.tm.system_id}")
        dest = folder / log_file_name(entry)
        try:
            return await s.client.fetch(entry, dest, progress=progress), s.tm.system_id
        except OSError as exc:  # the folder (full, unwritable), not the link: the --out given (exit 2)
            fail(f"{dest}: {exc.strerror or exc}")

    try:
        result, vehicle = _run(connect, job, connect_timeout_s=connect_timeout, system_id=system_id,
                               component_id=component_id, target_system=target_system, baud=baud, signing_key=key)
    except typer.Exit:
        _remove_if_empty(folder, existed)
        raise
    if as_json:
        print_json({"connect": connect, "vehicle_system_id": vehicle, "out": str(folder), **result.doc()})
    console.print(f"fetched log {result.log_id}: {result.path} ({result.size_bytes} bytes) in {result.seconds:.1f} s, "
                  f"{result.throughput_kB_s:.0f} kB/s ({result.requests} requests, {result.rerequests} for lost "
                  "datagrams)", soft_wrap=True)  # one line: the path stays whole for copying


def _remove_if_empty(folder: Path, existed: bool) -> None:
    """A failed download leaves no run folder it made (an --out that was there stays)."""
    if not existed:
        try:
            folder.rmdir()
        except OSError:
            pass


def register(app: typer.Typer) -> None:
    app.add_typer(logs_app, name="logs")
