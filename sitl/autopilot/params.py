"""The SITL's parameter table (PX4 names where PX4 has the parameter).

All parameters are exchanged as MAV_PARAM_TYPE_REAL32 (values are plain floats on the wire, so
no PX4 bytewise int encoding is needed); integer-like ones are rounded where they are used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    default: float
    lo: float
    hi: float
    doc: str


# name -> spec; MPC_* defaults are overwritten from the vehicle file at start-up
PARAM_SPECS: dict[str, ParamSpec] = {
    "COM_OF_LOSS_T": ParamSpec(1.0, 0.0, 60.0, "offboard setpoint timeout (s, sim time)"),
    "COM_OBL_RC_ACT": ParamSpec(0.0, 0.0, 4.0,
                                "offboard-loss action: 0 hold then land after SIM_OBL_LAND_T, "
                                "4 land at once"),
    "SIM_OBL_LAND_T": ParamSpec(5.0, 0.0, 600.0,
                                "after an offboard-loss hold, land after this many s (0: never)"),
    "NAV_DLL_ACT": ParamSpec(0.0, 0.0, 3.0, "data-link (heartbeat) loss action: 0 off, "
                             "1 hold, 2 RTL, 3 land"),
    "COM_DL_LOSS_T": ParamSpec(10.0, 1.0, 300.0, "no peer HEARTBEAT for this long (s, sim time): "
                               "data link lost"),
    "COM_DISARM_LAND": ParamSpec(2.0, -1.0, 20.0, "auto-disarm after landing (s, <0 off)"),
    "COM_DISARM_PRFLT": ParamSpec(10.0, -1.0, 60.0, "auto-disarm if no take-off (s, <0 off)"),
    "MIS_TAKEOFF_ALT": ParamSpec(2.5, 0.5, 100.0, "take-off altitude above home (m)"),
    "RTL_RETURN_ALT": ParamSpec(30.0, 2.0, 150.0, "return altitude above home (m)"),
    "MPC_TKO_SPEED": ParamSpec(1.5, 0.1, 5.0, "take-off climb speed (m/s)"),
    "MPC_LAND_SPEED": ParamSpec(0.7, 0.1, 3.0, "landing descent speed (m/s)"),
    "MPC_XY_VEL_MAX": ParamSpec(12.0, 0.5, 30.0, "max horizontal speed (m/s)"),
    "MPC_Z_VEL_MAX_UP": ParamSpec(3.0, 0.5, 10.0, "max climb speed (m/s)"),
    "MPC_Z_VEL_MAX_DN": ParamSpec(1.5, 0.5, 10.0, "max descent speed (m/s)"),
    "MPC_TILTMAX_AIR": ParamSpec(45.0, 5.0, 89.0, "max tilt in position control (deg)"),
    "MPC_THR_HOVER": ParamSpec(0.4, 0.05, 0.95, "initial hover thrust (normalized)"),
    "MPC_XY_VEL_P_ACC": ParamSpec(1.8, 0.0, 20.0, "horizontal velocity P (1/s)"),
    "MPC_XY_VEL_I_ACC": ParamSpec(0.4, 0.0, 20.0, "horizontal velocity I (1/s^2)"),
    "MPC_XY_VEL_D_ACC": ParamSpec(0.2, 0.0, 10.0, "horizontal velocity D (-)"),
    "SIM_PAYLOAD": ParamSpec(0.0, 0.0, 1.0, "1: attach the vehicle file's payload now"),
    "SIM_MASS_KG": ParamSpec(0.0, 0.0, 100.0, "current simulated mass (read only)"),
    "SIM_HOVER_THR": ParamSpec(0.0, 0.0, 1.0, "current hover-thrust estimate (read only)"),
}
READ_ONLY = {"SIM_MASS_KG", "SIM_HOVER_THR"}


class ParamStore:
    """Ordered name -> float store with range checks (index order is stable for PARAM_VALUE)."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self._values = {k: s.default for k, s in PARAM_SPECS.items()}
        self.names = list(PARAM_SPECS)
        for k, v in (overrides or {}).items():
            self._values[k] = float(v)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def index(self, name: str) -> int:
        return self.names.index(name)

    def set(self, name: str, value: float) -> bool:
        """Set a parameter; False if unknown, read-only, not finite or out of range."""
        spec = PARAM_SPECS.get(name)
        if spec is None or name in READ_ONLY or not math.isfinite(value):
            return False
        if not spec.lo <= value <= spec.hi:
            return False
        self._values[name] = float(value)
        return True

    def set_internal(self, name: str, value: float) -> None:
        """Update a value the simulation owns (read-only ones, start-up defaults)."""
        self._values[name] = float(value)
