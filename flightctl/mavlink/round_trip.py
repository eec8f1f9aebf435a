"""The offboard link's round trip, measured with TIMESYNC (as MAVSDK does; the runtime asks at 5 Hz).

A request (``tc1 = 0``) carries our clock in ``ts1`` (ns); PX4, and the in-repo SITL, answer with
``tc1`` = their clock and ``ts1`` echoed, so ``now - ts1`` is the round trip on our clock. The
clock is the flight's: the vehicle's in lockstep (its time stamps, ms: the requests a lockstep
tick sends to release a step count too), the monotonic wall clock otherwise. Pure bookkeeping:
the caller sends what :meth:`RoundTrip.request` gives and hands answers to :meth:`answered`.

What the control law makes of it (:func:`flightctl.design.with_link_delay`): the round trip over
the flight's best one is dead time the identification did not see.
"""

from __future__ import annotations

import statistics
from collections import deque

from flightctl.mavlink import codec

PENDING = 64  # requests remembered: an answer to an older one is too late to mean anything
WINDOW = 5  # the round trip is the median of the latest answers (one late datagram is not the link)


class RoundTrip:
    def __init__(self, window: int = WINDOW):
        self._pending: deque[int] = deque(maxlen=PENDING)
        self._recent: deque[float] = deque(maxlen=window)
        self.best_s: float | None = None  # the flight's shortest round trip (what the design knows)
        self.answers = 0
        self.unknown = 0  # answers to no request of ours (another client's, a duplicate)

    def stamp(self, ts1_ns: int) -> None:
        """A request stamped ``ts1_ns`` went out (e.g. a lockstep tick's own)."""
        self._pending.append(int(ts1_ns))

    def request(self, now_s: float, lockstep: bool):
        """The TIMESYNC request to send now (stamped on the flight's clock)."""
        ms = round(now_s * 1000.0)
        msg = codec.timesync_request(ms) if lockstep else codec.timesync_request_ns(round(now_s * 1e9))
        self.stamp(msg.ts1)
        return msg

    def answered(self, ts1_ns: int, now_s: float) -> None:
        try:
            self._pending.remove(int(ts1_ns))
        except ValueError:
            self.unknown += 1
            return
        rtt = max(0.0, now_s - ts1_ns / 1e9)
        self.answers += 1
        self._recent.append(rtt)
        self.best_s = rtt if self.best_s is None else min(self.best_s, rtt)

    @property
    def rtt_s(self) -> float | None:
        """The median of the latest round trips (s), None before the first answer."""
        return statistics.median(self._recent) if self._recent else None

    @property
    def excess_s(self) -> float:
        """How much longer the link takes now than at its best this flight (s)."""
        rtt = self.rtt_s
        return 0.0 if rtt is None or self.best_s is None else rtt - self.best_s
