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

# module path of each command group; every module exposes register(app)
_COMMAND_MODULES = (
    "flightctl.commands.design_cmd",
    "flightctl.commands.fly_cmd",
    "flightctl.commands.mission_cmd",
    "flightctl.commands.watch_cmd",
    "flightctl.commands.faults_cmd",
    "flightctl.px4.command",
    "flightctl.ident.command",
)

for _name in _COMMAND_MODULES:
    importlib.import_module(_name).register(app)
