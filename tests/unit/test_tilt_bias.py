"""The attitude loop's tilt bias (``[kalman] tilt_bias_tau_s``): an attitude loop that loses a fixed
share of every command (a weak motor's torque it cannot trim) is learnt and fed forward by the
runtime's RM-ISMC, and the law then holds its target where it otherwise stays off it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flightctl.control.fast import RmIsmcAxisTick
from flightctl.design import design
from flightctl.gains import GainsError, gains_from_dict, gains_to_dict, load_gains

OFFSET_RAD = 0.1  # the attitude loop flies u + 0.1 rad from 5 s on


def fly(gains, seconds=30.0, target_mps=2.0):
    """The fast tick on eq. (3)'s attitude loop with the offset, a tan(theta) airframe with the file's
    drag and the RTK lag: (t, v, u_bias)."""
    d = design(gains)
    m, dt = gains.model, d.dt_s
    ax = RmIsmcAxisTick(d)
    ax.start([0.0, 0.0, 0.0, 0.0], 0.0, 0.0)
    theta = v = vd = 0.0
    drag = 2.0 * m.c_v / m.mass_kg
    out = []
    for k in range(int(seconds / dt)):
        t = k * dt
        u = ax.tick(theta, vd, target_mps)
        offset = OFFSET_RAD if t > 5.0 else 0.0
        for _ in range(10):
            h = dt / 10
            theta += (m.k_att * (u + offset) - theta) * h / m.t_att_s
            v += (m.gravity_mps2 * math.tan(theta) - drag * v) * h
            vd += (v - vd) * h / m.t_d_s
        out.append((t, v, ax.u_bias_rad))
    return np.array(out)


@pytest.mark.parametrize("name", ["sitl_hexa960_feedforward", "px4_sih_hex"])
def test_the_tilt_bias_is_learnt_and_fed_forward(name):
    base = load_gains(name)
    off, on = (dataclasses.replace(base, kalman=dataclasses.replace(base.kalman, tilt_bias_tau_s=tau)) for tau in (0.0, 1.0))
    r_off, r_on = fly(off), fly(on)
    t = r_on[:, 0]
    assert r_on[-1, 2] == pytest.approx(OFFSET_RAD, abs=0.01)  # learnt: the command is sent that much less
    assert np.all(r_off[:, 2] == 0.0)
    late = t > 20.0
    err_off, err_on = (float(np.mean(np.abs(2.0 - r[late, 1]))) for r in (r_off, r_on))
    assert err_on < 0.005 and err_on < err_off, (err_on, err_off)  # measured 0.000 against 0.004 / 0.039
    assert float(np.mean(np.abs(2.0 - r_on[t > 5, 1]))) < float(np.mean(np.abs(2.0 - r_off[t > 5, 1])))


def test_the_time_constant_is_checked():
    doc = gains_to_dict(load_gains("sitl_hexa960_feedforward"))
    doc["kalman"]["tilt_bias_tau_s"] = -1.0
    with pytest.raises(GainsError, match=r"\[kalman\] tilt_bias_tau_s must be >= 0"):
        gains_from_dict(doc, "x.toml")


def test_the_tilt_bias_is_bounded_to_half_the_tilt_limit():
    g = load_gains("sitl_hexa960_feedforward")
    d = design(g)
    ax = RmIsmcAxisTick(d)
    ax.start([0.0, 0.0, 0.0, 0.0], 0.0, 0.0)
    for _ in range(500):  # an attitude always 0.3 rad beyond what the filter predicts (a stuck or failing vehicle)
        ax.tick(ax.x[0] + 0.3, 0.0, 0.0)
    assert ax.u_bias_rad == pytest.approx(0.5 * g.ismc.u_max_rad)
