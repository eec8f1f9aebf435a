"""``--foxglove [HOST:]PORT``: where the Foxglove WebSocket server listens."""

from __future__ import annotations

DEFAULT_HOST = "127.0.0.1"  # PORT alone: this machine only; 0.0.0.0:PORT for a ground station's Foxglove


class ListenError(ValueError):
    """A listen address that cannot be used (one line)."""


def parse_listen(text: str) -> tuple[str, int]:
    """``8765``, ``0.0.0.0:8765``, ``[::1]:8765`` -> (host, port); port 0 asks for any free one."""
    raw = text.strip()
    host, sep, port_text = raw.rpartition(":")
    if not sep:
        host, port_text = DEFAULT_HOST, raw
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not host or any(c.isspace() for c in host) or "/" in host:
        raise ListenError(f"bad --foxglove {text!r}: expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765")
    try:
        port = int(port_text)
    except ValueError:
        raise ListenError(f"bad --foxglove {text!r}: the port must be a number in 0-65535") from None
    if not 0 <= port <= 65535:
        raise ListenError(f"bad --foxglove {text!r}: the port must be a number in 0-65535")
    return host, port
