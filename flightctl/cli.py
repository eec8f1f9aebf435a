"""The ``flightctl`` command line (typer).

Each command lives in its own module with a ``register(app)`` function, so that a command's
imports (matplotlib, pymavlink, pyulog) load only when the command is registered.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="flightctl",
    help="RM-ISMC velocity control for multirotors: design, simulate, identify, fly.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts are plain: "[pid]" is a gains-file section, not markup
)

def _version(value: bool) -> None:
    if value:
        from flightctl import __version__

        print(f"flightctl {__version__}")
        raise typer.Exit(0)


@app.callback()
def main(
    log_level: str = typer.Option("info", help="debug, info, warning or error: what the runtime's events log "
                                  "(one line each; plain, for journald, when stderr is not a terminal)"),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="print the version and exit"),
) -> None:
    """RM-ISMC velocity control for multirotors: design, simulate, identify, fly."""
    from flightctl import eventlog
    from flightctl.commands.common import fail

    if log_level not in eventlog.LEVELS:
        fail(f"--log-level must be one of {', '.join(eventlog.LEVELS)} (got {log_level!r})")
    eventlog.setup(log_level)


# module path of each command group; every module exposes register(app)
_COMMAND_MODULES = (
    "flightctl.commands.design_cmd",
    "flightctl.commands.fly_cmd",
    "flightctl.commands.serve_cmd",
    "flightctl.commands.mission_cmd",
    "flightctl.commands.watch_cmd",
    "flightctl.commands.faults_cmd",
    "flightctl.commands.logs_cmd",
    "flightctl.commands.tune_cmd",
    "flightctl.px4.command",
    "flightctl.ident.command",
)

for _name in _COMMAND_MODULES:
    importlib.import_module(_name).register(app)
