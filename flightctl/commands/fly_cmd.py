"""``flightctl fly``: fly a mission (or a constant velocity) over MAVLink with RM-ISMC."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Optional

import typer

from flightctl.commands.common import console, fail, new_run_dir, print_json
from flightctl.control.base import CONTROLLERS
from flightctl.builtin_missions import NAMES as MISSION_NAMES
from flightctl.gains import GainsError, builtin_gains_names, load_gains, resolve_gains
from flightctl.mavlink.codec import COMPANION_COMPONENT_ID


def register(app: typer.Typer) -> None:
    @app.command("fly")
    def fly_command(
        connect: str = typer.Option("udpin://0.0.0.0:14540", help="udp://:14540, udpin://HOST:PORT, udpout://HOST:PORT, "
                                    "tcp://HOST:PORT, tcpin://HOST:PORT, serial:///dev/ttyACM0:921600 or /dev/ttyACM0"),
        baud: Optional[int] = typer.Option(None, help="serial baud rate where the URL gives none (default 115200)"),
        flow_control: str = typer.Option("none", help="serial: none, or rtscts (hardware flow control: TELEM ports "
                                         "wire CTS/RTS)"),
        gains: Path = typer.Option(Path("hexa960"), help="gains file: a path, or a shipped name ("
                                   + ", ".join(builtin_gains_names()) + ")"),
        controller: str = typer.Option("rmismc", help=f"one of {', '.join(CONTROLLERS)}"),
        mission: Optional[str] = typer.Option(None, help="mission TOML file, or a shipped mission ("
                                              + ", ".join(MISSION_NAMES) + ")"),
        velocity: Optional[str] = typer.Option(None, help="VN,VE: hold this NED velocity (m/s) for --duration"),
        duration: float = typer.Option(10.0, help="seconds of --velocity"),
        engage: str = typer.Option("auto", help="auto: flightctl takes OFFBOARD (with --takeoff, or on an armed, "
                                   "airborne vehicle); pilot: stream, wait until the pilot or a ground station selects "
                                   "OFFBOARD, never arm or change the mode"),
        takeoff: Optional[float] = typer.Option(None, help="arm and take off to this altitude (m) first (--engage auto)"),
        land: bool = typer.Option(True, help="land when the mission ends (--engage auto; a pilot lands it)"),
        clock: str = typer.Option("wall", help="wall (50 Hz real time), vehicle (pace on time_boot_ms), lockstep (our SITL)"),
        out: Optional[Path] = typer.Option(None, "--out", help="run folder for flight.csv, flight.mcap and flight.tlog "
                                           "(new or empty; default runs/<time>-fly)"),
        system_id: Optional[int] = typer.Option(None, help="our MAVLink system id (default: the vehicle's)"),
        component_id: int = typer.Option(COMPANION_COMPONENT_ID, help="our MAVLink component id (191: onboard computer)"),
        target_system: Optional[int] = typer.Option(None, help="the vehicle's system id when several share the link "
                                                    "(default: the first HEARTBEAT)"),
        max_tilt: Optional[float] = typer.Option(None, help="tilt limit (rad; default the gains file's [ismc] u_max_rad)"),
        tilt_rate: float = typer.Option(4.0, help="tilt rate limit (rad/s)"),
        velocity_source: str = typer.Option("local", help="local (LOCAL_POSITION_NED) or gps (GPS_RAW_INT)"),
        hover_thrust: Optional[float] = typer.Option(None, help="initial hover thrust (default: MPC_THR_HOVER or 0.5)"),
        px4_velocity: bool = typer.Option(False, "--px4-velocity", help="fly the mission with PX4's own velocity controller"),
        follow_link_delay: bool = typer.Option(True, "--follow-link-delay/--no-follow-link-delay",
                                               help="carry the link's round trip (TIMESYNC, 5 Hz) beyond its best "
                                               "this flight into RM-ISMC's predictor"),
        live: bool = typer.Option(True, help="print progress once a second (stderr)"),
        realtime: int = typer.Option(0, help="SCHED_FIFO priority for the loop (1-99; needs root/CAP_SYS_NICE); 0 = normal"),
        gcs: Optional[str] = typer.Option(None, help="a ground station to share the vehicle link with (any URL form, "
                                          "e.g. udpout://127.0.0.1:14550, or udpin://0.0.0.0:14550 for whoever "
                                          "connects): it sees everything and may change the mode, not steer"),
        trim_streams: Optional[bool] = typer.Option(None, "--trim-streams/--no-trim-streams",
                                                    help="stop the vehicle streams flightctl never reads (default: "
                                                    "only without --gcs); every changed rate is restored at exit"),
        signing_key_file: Optional[Path] = typer.Option(None, "--signing-key", help="MAVLink 2 signing: the 32-byte "
                                                        "secret key file (or PX4's mavlink-signing-key.bin); sign ours, "
                                                        "drop unsigned frames"),
        connect_timeout: float = typer.Option(30.0, help="seconds to wait for the vehicle's HEARTBEAT and estimate"),
        arm_timeout: float = typer.Option(60.0, help="--takeoff: seconds to keep retrying arming the vehicle refuses"),
        mqtt: Optional[str] = typer.Option(None, help="mqtt://USER:PASS@HOST:PORT (or mqtts://): telemetry, status and "
                                           "live commands (docs/mqtt.md); without --mission/--velocity, hover and "
                                           "follow commands"),
        vehicle_id: Optional[str] = typer.Option(None, help="this vehicle's MQTT id (topics flightctl/ID/...)"),
        mqtt_tls: Optional[Path] = typer.Option(None, help="CA certificate to trust for mqtts://"),
        telemetry_hz: float = typer.Option(10.0, help="MQTT telemetry rate (Hz)"),
        command_key: Optional[Path] = typer.Option(None, help="HMAC-SHA256 key file: only authenticated commands "
                                                   "are accepted (docs/mqtt.md)"),
        foxglove: Optional[str] = typer.Option(None, "--foxglove", help="[HOST:]PORT: a Foxglove WebSocket server "
                                               "with the flight's topics live (PORT alone: 127.0.0.1; "
                                               "docs/foxglove.md)"),
        mcap: bool = typer.Option(True, "--mcap/--no-mcap", help="write flight.mcap beside flight.csv (the same "
                                  "topics, for Foxglove afterwards)"),
        fetch_ulog: bool = typer.Option(False, "--fetch-ulog", help="after the flight, once the vehicle is disarmed, "
                                        "download its newest log (PX4's ULog) into the run folder as autopilot.ulg"),
        as_json: bool = typer.Option(False, "--json", help="print the flight's summary as JSON on stdout"),
    ) -> None:
        """Fly horizontal velocity with RM-ISMC (or a baseline) in OFFBOARD over MAVLink."""
        from flightctl.mavlink.link import LinkError, parse_url
        from flightctl.mavlink.signing import SigningKeyError, load_key
        from flightctl.mission import (MissionError, constant_velocity, load_mission, resolve_mission,
                                       velocity_command_problem)
        from flightctl.runs import fly, fly_command_summary
        from flightctl.runtime.app import FlyOptions
        from flightctl.leash import Leash, mission_problem
        from flightctl.runtime.engagement import ENGAGE_MODES
        from flightctl.runtime.flight_control import Limits

        if controller not in CONTROLLERS:
            fail(f"unknown controller {controller!r} (choose from {', '.join(CONTROLLERS)})")
        if engage not in ENGAGE_MODES:
            fail(f"--engage must be {' or '.join(ENGAGE_MODES)} (got {engage!r})")
        if engage == "pilot" and takeoff is not None:
            fail("--takeoff arms and takes off: with --engage pilot the pilot does (give one or the other)")
        if trim_streams and gcs is not None:
            fail("--trim-streams: the link is shared with a ground station (--gcs), which needs those streams")
        if flow_control not in ("none", "rtscts"):
            fail(f"--flow-control must be none or rtscts (got {flow_control!r})")
        if clock not in ("wall", "vehicle", "lockstep"):
            fail(f"--clock must be wall, vehicle or lockstep (got {clock!r})")
        if velocity_source not in ("local", "gps"):
            fail(f"--velocity-source must be local or gps (got {velocity_source!r})")
        if not 0.5 <= connect_timeout <= 3600:
            fail(f"--connect-timeout must be in [0.5, 3600] s (got {connect_timeout:g})")
        if not 1.0 <= arm_timeout <= 600:
            fail(f"--arm-timeout must be in [1, 600] s (got {arm_timeout:g})")
        if max_tilt is not None and not 0.05 <= max_tilt <= 1.0:
            fail(f"--max-tilt must be in [0.05, 1.0] rad (got {max_tilt:g})")
        for name, value, lo in (("--system-id", system_id, 1), ("--component-id", component_id, 1),
                                ("--target-system", target_system, 1)):
            if value is not None and not lo <= value <= 255:
                fail(f"{name} must be in [{lo}, 255] (got {value})")
        try:
            parse_url(connect, baud)
            g = load_gains(gains)
            if mission and velocity:
                fail("give --mission or --velocity, not both")
            if mission:
                m = load_mission(resolve_mission(mission))
            elif velocity or not mqtt:
                vn, ve = (float(x) for x in (velocity or "0,0").split(","))
                m = constant_velocity(vn, ve, duration)
            else:
                m = None  # live: hover and follow commands
        except (GainsError, MissionError, LinkError) as exc:
            fail(str(exc))
        except ValueError:
            fail(f"bad --velocity {velocity!r}: use VN,VE in m/s")
        if max_tilt is None:
            max_tilt = g.ismc.u_max_rad  # the tilt the controller was designed to command, as `mission run` flies
        if m is not None:
            problem = mission_problem(m, Leash.from_gains(g), max_tilt) or velocity_command_problem(m, px4_velocity)
            if problem:
                fail(f"{problem} (--gains {gains})")
        signing_key = None
        if signing_key_file is not None:
            try:
                signing_key = load_key(signing_key_file)
            except SigningKeyError as exc:
                fail(str(exc))
        if gcs is not None:
            try:
                parse_url(gcs)
            except LinkError as exc:
                fail(f"--gcs: {exc}")
        listen = None
        if foxglove is not None:
            from flightctl.viewer.listen import ListenError, parse_listen

            try:
                listen = parse_listen(foxglove)
            except ListenError as exc:
                fail(str(exc))
        companions, targets = [], m
        if mqtt is not None:
            companions, targets = _live_service(mqtt, vehicle_id, mqtt_tls, telemetry_hz, command_key, g, m, max_tilt)
        record = new_run_dir(out, "fly")
        opts = FlyOptions(url=connect, controller=controller, takeoff_alt_m=takeoff, land_at_end=land, clock=clock,
                          record_dir=record, limits=Limits(max_tilt_rad=max_tilt, max_tilt_rate_rad_s=tilt_rate),
                          velocity_source=velocity_source, hover_thrust=hover_thrust, live=live,
                          velocity_command=px4_velocity, follow_link_delay=follow_link_delay,
                          realtime_priority=realtime, system_id=system_id,
                          component_id=component_id, target_system=target_system, baud=baud,
                          flow_control=flow_control, gcs_url=gcs, signing_key=signing_key,
                          connect_timeout_s=connect_timeout, arm_timeout_s=arm_timeout, engage=engage,
                          trim_streams=trim_streams, fetch_ulog=fetch_ulog, mcap=mcap, foxglove=listen)
        from flightctl.viewer.hub import FoxgloveServerError

        try:
            summary = fly(opts, g, targets, console=console, companions=companions)
        except (LinkError, FoxgloveServerError) as exc:
            fail(str(exc))
        except OSError as exc:
            fail(f"link {connect}: {exc.strerror or exc}")
        # run.json (the same document as --json): `flightctl report` reads a fly run like any other
        summary = fly_command_summary(opts, resolve_gains(gains), m, summary)
        if as_json:
            print_json(summary)
        console.print(f"flight ended: {summary['exit_reason']} (exit {summary['exit_code']}); record {record}")
        raise typer.Exit(summary["exit_code"])


def _live_service(url: str, vehicle_id, tls_ca, telemetry_hz: float, command_key, gains, mission, max_tilt: float):
    """(the MQTT companion, the live targets) for ``fly --mqtt``; bad options fail in one line."""
    from flightctl.runtime.targets import LiveTargets, MissionTargets
    from flightctl.service.commands import CommandChecker, CommandKeyError, Envelope, load_command_key
    from flightctl.service.live import LiveService
    from flightctl.service.mqtt import MqttUrlError, check_vehicle_id, parse_mqtt_url

    if not vehicle_id:
        fail("--mqtt needs --vehicle-id ID (the topics are flightctl/ID/...)")
    try:
        parsed = parse_mqtt_url(url)
        vid = check_vehicle_id(vehicle_id)
        key = load_command_key(command_key) if command_key is not None else None
    except (MqttUrlError, CommandKeyError) as exc:
        fail(str(exc))
    if tls_ca is not None and not parsed.tls:
        # a CA with a plain URL would connect unencrypted while the operator believes it is TLS
        fail(f"--mqtt-tls needs an mqtts:// URL (got {parsed})")
    if tls_ca is not None and not tls_ca.is_file():
        fail(f"--mqtt-tls {tls_ca}: no such file")
    if not 0.2 <= telemetry_hz <= 50:
        fail(f"--telemetry-hz must be in [0.2, 50] (got {telemetry_hz:g})")
    checker = CommandChecker(Envelope.from_gains(gains, max_tilt), key=key, vehicle_id=vid)

    def make(port):  # port: the flight's FlightPort (flightctl.runtime.port), the service's only view of it
        return LiveService(port, parsed, vid, checker, gains.name, telemetry_hz, str(tls_ca) if tls_ca else None)

    return [make], LiveTargets(MissionTargets(mission) if mission is not None else None)
