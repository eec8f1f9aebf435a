"""systemd's notify protocol (sd_notify(3)), without a dependency: one datagram per message on
``$NOTIFY_SOCKET``. ``READY=1`` once the vehicle answers, ``STATUS=`` lines for ``systemctl
status``, ``WATCHDOG=1`` from the control loop's own health, ``STOPPING=1`` on the way out.

Outside systemd (no ``NOTIFY_SOCKET``) every call does nothing and says so by returning False.
"""

from __future__ import annotations

import os
import socket
from typing import Mapping


class SystemdNotifier:
    def __init__(self, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        address = env.get("NOTIFY_SOCKET", "")
        if address.startswith("@"):  # an abstract socket
            address = "\0" + address[1:]
        self.address = address or None
        self._sock: socket.socket | None = None
        # WATCHDOG_USEC is for us only if WATCHDOG_PID (when set) is our pid (sd_watchdog_enabled(3))
        pid = env.get("WATCHDOG_PID")
        usec = env.get("WATCHDOG_USEC")
        ours = pid is None or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 1e6 if usec and usec.isdigit() and int(usec) > 0 and ours else None
        self.sent = 0
        self.errors = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    @property
    def ping_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1: half the unit's WatchdogSec, as sd_watchdog_enabled(3) advises."""
        return None if self.watchdog_s is None else self.watchdog_s / 2.0

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=value`` lines as one datagram; never raises (a service must not die of it)."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                # non-blocking: a manager slow to read must never stall the event loop the control loop runs on
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
            self._sock.sendto("\n".join(lines).encode("utf-8", "replace"), self.address)
        except OSError:  # (BlockingIOError: its queue is full; the message is dropped, counted)
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> bool:
        return self.notify("READY=1", f"STATUS={status}")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str) -> bool:
        return self.notify("STOPPING=1", f"STATUS={status}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
