"""The tune's step 4: does the vehicle fly the verification as the identified model predicts?

Pure (a flight record's mission rows and a prediction in, figures out). The flown velocity is
compared with the predicted one tick by tick over the whole profile (both axes), and the step's
rise time t90 and the sine's tracking error each with their prediction. The gains are verified
only when every figure is inside its bound (:data:`BOUNDS`) and the flight ended as planned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightctl.metrics import rise_time_s

# the bounds (from the spread measured on the SITL's three hexacopters and PX4 SIH hex and quad,
# docs/tune.md): the flown profile within this fraction of its peak target of the prediction (RMS)
MAX_REL_RMS_DIFF = 0.15
T90_REL_TOL = 0.35  # t90 flown within 35 % of the predicted one, plus one T90_ABS_TOL_S
T90_ABS_TOL_S = 0.3
# the flown rise counts from the first time it comes within this fraction of the step of the 90 % line:
# a response that comes that close and dips (a brake at the end of a tilt-limited acceleration; PX4 SIH
# hex: 2.68 of 2.70 m/s at 1.07 s, then 2.32, 90 % at 1.76 s against 1.04 s predicted) has risen
T90_SLACK = 0.02
SINE_RMS_TOL = 1.6  # the sine's RMS error at most this times the predicted one, plus SINE_ABS_TOL_MPS
SINE_ABS_TOL_MPS = 0.1


@dataclass(frozen=True)
class Verification:
    rms_diff_mps: float  # RMS |v_flown - v_predicted| over the profile (vector)
    peak_target_mps: float
    t90_flown_s: float
    t90_predicted_s: float
    sine_rms_flown_mps: float
    sine_rms_predicted_mps: float
    steady_rms_flown_mps: float
    steady_rms_predicted_mps: float
    flight_ok: bool
    flight_end: str

    @property
    def rel_rms_diff(self) -> float:
        return self.rms_diff_mps / self.peak_target_mps if self.peak_target_mps > 0 else math.inf

    def problems(self) -> list[str]:
        out = []
        if not self.flight_ok:
            out.append(f"the verification flight did not end as planned ({self.flight_end})")
        if not self.rel_rms_diff <= MAX_REL_RMS_DIFF:
            out.append(f"flown and predicted differ by {self.rms_diff_mps:.2f} m/s RMS, {self.rel_rms_diff:.0%} of the "
                       f"{self.peak_target_mps:g} m/s profile (bound {MAX_REL_RMS_DIFF:.0%})")
        t90_tol = T90_REL_TOL * self.t90_predicted_s + T90_ABS_TOL_S
        if not abs(self.t90_flown_s - self.t90_predicted_s) <= t90_tol:
            out.append(f"step t90 flown {self.t90_flown_s:.2f} s against {self.t90_predicted_s:.2f} s predicted "
                       f"(bound +/- {t90_tol:.2f} s)")
        sine_bound = SINE_RMS_TOL * self.sine_rms_predicted_mps + SINE_ABS_TOL_MPS
        if not self.sine_rms_flown_mps <= sine_bound:
            out.append(f"sine RMS error flown {self.sine_rms_flown_mps:.3f} m/s against {self.sine_rms_predicted_mps:.3f} "
                       f"predicted (bound {sine_bound:.3f})")
        return out

    @property
    def ok(self) -> bool:
        return not self.problems()

    def summary(self) -> dict:
        return {"verified": self.ok, "problems": self.problems(), "rms_diff_mps": self.rms_diff_mps,
                "rel_rms_diff": self.rel_rms_diff, "bound_rel_rms_diff": MAX_REL_RMS_DIFF,
                "t90_flown_s": self.t90_flown_s, "t90_predicted_s": self.t90_predicted_s,
                "sine_rms_flown_mps": self.sine_rms_flown_mps, "sine_rms_predicted_mps": self.sine_rms_predicted_mps,
                "steady_rms_flown_mps": self.steady_rms_flown_mps,
                "steady_rms_predicted_mps": self.steady_rms_predicted_mps,
                "flight_ok": self.flight_ok, "flight_end": self.flight_end}


def _interp(t_from: np.ndarray, t_to: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.interp(t_to, t_from, x, left=np.nan, right=np.nan)


def _step_window(t: np.ndarray, target: np.ndarray) -> tuple[float, float, float]:
    """(start, end, value) of the first non-zero constant target (the profile's step)."""
    on = np.nonzero(np.abs(target) > 1e-6)[0]
    if on.size == 0:
        return math.nan, math.nan, 0.0
    i = on[0]
    value = target[i]
    j = i
    while j + 1 < len(target) and abs(target[j + 1] - value) < 1e-9:
        j += 1
    return float(t[i]), float(t[j]), float(value)


def compare(flown: dict[str, np.ndarray], predicted: dict[str, np.ndarray], flight_ok: bool,
            flight_end: str, steady_window_s: float = 3.0) -> Verification:
    """``flown``: :func:`flightctl.run_metrics.load_mission_rows` of the verification record;
    ``predicted``: :func:`flightctl.tune.designer.predict` of the same mission."""
    t = flown["t_s"]
    if t.size < 10:
        nan = math.nan
        return Verification(nan, 0.0, nan, nan, nan, nan, nan, nan, False, flight_end or "no mission flown")
    pv = {k: _interp(predicted["t_s"], t, predicted[k]) for k in ("vn_mps", "ve_mps")}
    diff = np.hypot(flown["vn_mps"] - pv["vn_mps"], flown["ve_mps"] - pv["ve_mps"])
    rms_diff = float(np.sqrt(np.nanmean(diff ** 2)))
    peak = float(np.nanmax(np.hypot(predicted["target_vn_mps"], predicted["target_ve_mps"])))
    # the step (north) and the sine (east) of the verification profile
    t0, t1, step = _step_window(predicted["t_s"], predicted["target_vn_mps"])
    in_step = (t >= t0) & (t <= t1)
    t90_f = rise_time_s(t[in_step], flown["vn_mps"][in_step], step, 0.9 - T90_SLACK, t0) if step else math.nan
    t90_p = rise_time_s(t[in_step], pv["vn_mps"][in_step], step, 0.9, t0) if step else math.nan
    steady = in_step & (t >= t1 - steady_window_s)
    steady_f = float(np.sqrt(np.nanmean((step - flown["vn_mps"][steady]) ** 2))) if step else math.nan
    steady_p = float(np.sqrt(np.nanmean((step - pv["vn_mps"][steady]) ** 2))) if step else math.nan
    sine = np.abs(_interp(predicted["t_s"], t, predicted["target_ve_mps"])) > 0
    if np.any(sine):
        r = flown["target_ve_mps"][sine]
        sine_f = float(np.sqrt(np.nanmean((r - flown["ve_mps"][sine]) ** 2)))
        sine_p = float(np.sqrt(np.nanmean((r - pv["ve_mps"][sine]) ** 2)))
    else:
        sine_f = sine_p = math.nan
    return Verification(rms_diff, peak, t90_f, t90_p, sine_f, sine_p, steady_f, steady_p, flight_ok, flight_end)
