"""The hover loop's output sensitivity to an error in the velocity it is given
(:func:`flightctl.simulate.noise_sensitivity`), against the textbook: Bode's sensitivity integral
(discrete time: the mean of ln|S| over 0 to Nyquist is the sum of ln|p| over the open loop's unstable
poles, so never below 0: what the loop removes at some frequency it adds at another), integral action
(S -> 0 at low frequency), nothing the loop can follow at high frequency (S -> 1), and where the
shipped PX4 file pays for its low-frequency rejection: an area of |S| > 1 at 0.3-2 Hz, where EKF2's
error still has power (docs/design.md, "The steady RMS floor")."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flightctl.design import design, hover_variant
from flightctl.gains import load_gains
from flightctl.simulate import linearised_closed_loop, noise_sensitivity

REPO = Path(__file__).resolve().parents[2]
NYQUIST_HZ = 25.0  # 50 Hz loop


@pytest.fixture(scope="module")
def designs():
    d = design(load_gains(REPO / "gains" / "px4_sih_hex.toml"))
    return {"motion": d, "hold": hover_variant(d)}


@pytest.mark.parametrize("phase", ["motion", "hold"])
def test_bode_sensitivity_integral_and_the_ends(designs, phase):
    d = designs[phase]
    assert np.max(np.abs(linearised_closed_loop(d))) < 1.0  # the theorem is for a stable closed loop
    n = 4000
    f = (np.arange(n) + 0.5) * NYQUIST_HZ / n  # midpoints over (0, Nyquist)
    ln_s = np.log(np.abs(noise_sensitivity(d, f)["seen"]))
    below, above = -np.mean(np.minimum(ln_s, 0.0)), np.mean(np.maximum(ln_s, 0.0))
    print(phase, "area of ln|S| below 0: %.4f, above: %.4f" % (below, above))
    assert above >= 0.99 * below > 0.003, (below, above)  # >= 1 exactly; 1 % for the quadrature
    low, high = (np.abs(noise_sensitivity(d, hz)["seen"][0]) for hz in (0.01, 20.0))
    assert low < 0.05 and high == pytest.approx(1.0, abs=0.02), (low, high)


def test_the_motion_filter_pays_at_1_hz_the_hold_filter_at_a_third_of_it_with_a_tenth_of_the_tilt(designs):
    f = np.linspace(0.05, 5.0, 400)
    out = {k: noise_sensitivity(d, f) for k, d in designs.items()}
    peak = {k: (float(np.max(np.abs(o["seen"]))), float(f[np.argmax(np.abs(o["seen"]))])) for k, o in out.items()}
    print(peak)
    assert 1.8 < peak["motion"][0] < 2.6 and 0.6 < peak["motion"][1] < 1.4, peak
    assert 1.2 < peak["hold"][0] < peak["motion"][0] and 0.2 < peak["hold"][1] < 0.5, peak
    tilt_1hz = {k: abs(noise_sensitivity(d, 1.0)["theta"][0]) for k, d in designs.items()}
    assert tilt_1hz["hold"] < 0.15 * tilt_1hz["motion"], tilt_1hz
    # what the hold gives up for it: at 0.1-0.2 Hz it passes more of the error than the motion filter
    slow = {k: abs(noise_sensitivity(d, 0.15)["seen"][0]) for k, d in designs.items()}
    assert slow["hold"] > 2 * slow["motion"], slow
