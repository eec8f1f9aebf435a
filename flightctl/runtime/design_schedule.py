"""Which design RM-ISMC flies this tick: the flight's own or its hover variant, each with the
link's excess delay carried in. Pure bookkeeping (no clock of its own, no I/O): the control loop
asks :meth:`DesignSchedule.update` each mission tick and swaps the law's design (bumplessly,
:meth:`~flightctl.runtime.flight_control.FlightControl.with_design`) when it answers one.

- **The link's delay** (:func:`flightctl.design.with_link_delay`): the round trip's excess over the
  flight's best, in steps of ``LINK_DELAY_STEP_S`` (smaller moves are jitter, not a slower link).
- **Hover** (``[kalman] hover_r_v``, :func:`flightctl.design.hover_variant`): once the target has been
  zero velocity for ``HOVER_AFTER_S``, the filter that trusts the velocity measurement less (an
  estimator's slow error is then most of what the measurement says: PX4 SIH's EKF2, docs/design.md);
  the first tick with a non-zero target goes back, before the reference has moved, so steps, stops
  and tracking are always flown with the flight's own filter.
"""

from __future__ import annotations

import math

from flightctl.design import Design, hover_variant, with_link_delay

LINK_DELAY_STEP_S = 0.04  # the design is re-made when the link's excess delay moved this much (two ticks)
LINK_DELAY_MAX_S = 0.5  # beyond this the link is not a delay to predict over but a failing link
HOVER_AFTER_S = 2.0  # a zero target held this long (the stop and its tail are flown) is a hover
HOVER_TARGET_MPS = 1e-9  # a target below this is zero: a hold, not a slow target


class DesignSchedule:
    """``base``: the flight's design; ``hover``: its hover variant (None: no schedule, the gains
    file has no ``hover_r_v``). Designs are made once per (phase, delay) and kept."""

    def __init__(self, base: Design, hover: Design | None = None):
        self.base = base
        self.hover = hover
        self.link_delay_s = 0.0  # the link's dead time beyond the design's that the law is flown through
        self.hovering = False  # the hover variant is flown
        self._zero_since_s: float | None = None
        self._made: dict[tuple[bool, float], Design] = {(False, 0.0): base}
        if hover is not None:
            self._made[(True, 0.0)] = hover

    @classmethod
    def for_design(cls, base: Design) -> "DesignSchedule":
        return cls(base, hover_variant(base))

    def update(self, now_s: float, target_mps: float, link_excess_s: float, dt_s: float) -> Design | None:
        """The design to fly from this tick if it changed, else None. ``target_mps``: the target's
        horizontal speed; ``link_excess_s``: the round trip over the flight's best (s)."""
        delay = self._delay(link_excess_s, dt_s)
        hovering = self._hovering(now_s, target_mps)
        if delay == self.link_delay_s and hovering == self.hovering:
            return None
        self.link_delay_s, self.hovering = delay, hovering
        key = (hovering, round(delay, 6))
        if key not in self._made:
            self._made[key] = with_link_delay(self.hover if hovering else self.base, delay)
        return self._made[key]

    def _delay(self, link_excess_s: float, dt_s: float) -> float:
        want = round(min(max(link_excess_s, 0.0), LINK_DELAY_MAX_S) / dt_s) * dt_s
        if want < LINK_DELAY_STEP_S - 1e-9:
            want = 0.0  # a tick of jitter is not a slower link
        return self.link_delay_s if abs(want - self.link_delay_s) < LINK_DELAY_STEP_S - 1e-9 else want

    def _hovering(self, now_s: float, target_mps: float) -> bool:
        if self.hover is None or not math.isfinite(target_mps) or abs(target_mps) >= HOVER_TARGET_MPS:
            self._zero_since_s = None
            return False
        if self._zero_since_s is None:
            self._zero_since_s = now_s
        return now_s - self._zero_since_s >= HOVER_AFTER_S - 1e-9
