"""``flightctl serve --config FILE``: the companion service (flightctl/service/serve.py)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import typer

from flightctl.commands.common import fail


def register(app: typer.Typer) -> None:
    @app.command("serve")
    def serve_command(
        config: Path = typer.Option(..., "--config", help="the service's TOML file (docs/serve.md); every key also "
                                    "as FLIGHTCTL_<SECTION>_<KEY>; secrets only from files"),
    ) -> None:
        """Run as the companion computer's service: connect, wait for the pilot to select OFFBOARD, fly
        (live MQTT commands or the configured mission), hand back, wait again; SIGTERM hands back and exits 0."""
        from flightctl import eventlog
        from flightctl.gains import GainsError
        from flightctl.leash import Leash, mission_problem
        from flightctl.service.commands import CommandKeyError
        from flightctl.service.config import ConfigError, load_config
        from flightctl.service.mqtt import MqttUrlError
        from flightctl.service.serve import Service
        from flightctl.viewer.hub import FoxgloveServerError

        try:
            cfg = load_config(config)
            if cfg.log.level != "info":
                eventlog.setup(cfg.log.level)
            service = Service(cfg)
            if service.mission is not None:
                problem = mission_problem(service.mission, Leash.from_gains(service.gains), service.max_tilt_rad)
                if problem:
                    raise ConfigError(f"{config}: [vehicle] mission: {problem}")
        except (ConfigError, GainsError, CommandKeyError, MqttUrlError, ValueError, FoxgloveServerError) as exc:
            fail(str(exc))
        raise typer.Exit(int(asyncio.run(service.run())))
