"""Which horizontal velocity feeds the filter this tick: riding through an RTK dropout.

RTK (LOCAL_POSITION_NED) is the velocity the model was fitted for. Under a bridge or beside a
building its fix drops for a second or two; then the filter first predicts on the attitude
alone (``bridge_s``), then takes GPS_RAW_INT's velocity (a standalone fix, noisier but current),
and the altitude loop holds its learnt collective, since z is as old as the RTK fix. The failsafe
monitors decide from the ages reported here when to give up (``PositionLost``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

GPS_FIX_3D = 3


@dataclass(frozen=True)
class Selected:
    vn_mps: float
    ve_mps: float
    fresh: bool  # a new sample of the chosen source since the last tick
    source: str  # rtk, gps, or none (the filter predicts)
    rtk_age_s: float  # since the newest RTK sample (vehicle time when pacing on it, else wall)
    velocity_age_s: float  # since the newest sample of any source used
    vertical_valid: bool  # z and vd (RTK only) are current


class VelocitySelector:
    """``primary``: ``local`` (RTK, with GPS as the bridge) or ``gps`` (GPS_RAW_INT only)."""

    def __init__(self, primary: str = "local", bridge_s: float = 0.3, gps_max_age_s: float = 0.5,
                 say: Callable[[str], None] = lambda text: None):
        self.primary = primary
        self.bridge_s = bridge_s
        self.gps_max_age_s = gps_max_age_s
        self.say = say
        self.source = "rtk" if primary == "local" else "gps"
        self._last_t = {"rtk": -math.inf, "gps": -math.inf}  # sample times already used, per source
        self._last_used_s = -math.inf  # when (this clock) a sample of any source was last used
        self._held = (0.0, 0.0)

    def select(self, tm, now_s: float, wall_s: float, vehicle_clock: bool) -> Selected:
        p, g = tm.position, tm.gps
        rtk_age = (tm.vehicle_time_s - p.time_boot_s) if vehicle_clock else (wall_s - tm.position_wall_s)
        gps_ok = g is not None and g.fix_type >= GPS_FIX_3D and wall_s - tm.gps_wall_s <= self.gps_max_age_s
        if self.primary == "gps":
            source = "gps" if g is not None else "none"
        elif rtk_age <= self.bridge_s:
            source = "rtk"
        else:
            source = "gps" if gps_ok else "none"
        if source != self.source:
            self.say(f"velocity from {source} (RTK {rtk_age:.2f} s old)" if source != "rtk"
                     else f"RTK velocity back after {self._gap(now_s):.2f} s")
            self.source = source
        fresh = False
        if source == "rtk":
            vn, ve, t = p.vn_mps, p.ve_mps, p.time_boot_s
        elif source == "gps":
            vn, ve, t = g.vn_mps, g.ve_mps, g.time_boot_s
        else:
            vn, ve, t = *self._held, None
        if t is not None and t > self._last_t[source]:
            self._last_t[source], fresh = t, True
            self._last_used_s = now_s
        self._held = (vn, ve)
        return Selected(vn, ve, fresh, source, rtk_age, self._gap(now_s), rtk_age <= self.bridge_s)

    def _gap(self, now_s: float) -> float:
        return now_s - self._last_used_s if self._last_used_s > -math.inf else 0.0
