"""What flightctl tells its operator while it runs: the ``logging`` module, one line per event.

On a terminal the lines are coloured (rich) for a human; anywhere else (journald under systemd, a
pipe, a file) they are plain ``LEVEL logger: message`` lines with no colour, boxes or wrapping,
so that ``journalctl -u flightctl`` and a grep read them. The level is ``--log-level`` (debug,
info, warning, error). Tables and reports a command prints are not events and stay on the
console (stderr).
"""

from __future__ import annotations

import logging
import sys

LEVELS = ("debug", "info", "warning", "error")
ROOT = "flightctl"


def setup(level: str = "info", stream=None) -> logging.Logger:
    """Route flightctl's loggers to ``stream`` (stderr) at ``level``; idempotent."""
    if level not in LEVELS:
        raise ValueError(f"log level must be one of {', '.join(LEVELS)} (got {level!r})")
    stream = sys.stderr if stream is None else stream
    logger = logging.getLogger(ROOT)
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
    if _is_terminal(stream):
        from rich.console import Console
        from rich.logging import RichHandler

        handler: logging.Handler = RichHandler(console=Console(file=stream), show_path=False, markup=False,
                                               rich_tracebacks=False, log_time_format="%H:%M:%S")
        handler.setFormatter(logging.Formatter("%(message)s"))
    else:
        handler = logging.StreamHandler(stream)
        handler.setFormatter(_OneLine("%(levelname)s %(name)s: %(message)s"))
    logger.addHandler(handler)
    logger.setLevel(level.upper())
    logger.propagate = False
    return logger


def get(name: str) -> logging.Logger:
    """``flightctl.<name>``: a part's logger."""
    return logging.getLogger(f"{ROOT}.{name}")


def _is_terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class _OneLine(logging.Formatter):
    """One event, one line: a message's line breaks (a reason quoting input) never split it."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return text.replace("\r", "\\r").replace("\n", "\\n")
