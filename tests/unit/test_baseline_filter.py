"""The baselines' filter on a tick without a new velocity sample updates on the attitude alone, and
must keep the commands still in flight: it used to reset its estimate with ``reset(x)``, which also
zeroed the command buffer of a design with a dead time (``px4_sih_hex``), so the prediction over the
dead time started from nothing. (RM-ISMC's hot path never did.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flightctl.design import design
from flightctl.gains import load_gains
from flightctl.runtime.flight_control import AxisLoop

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def px4_design():
    d = design(load_gains(REPO / "gains" / "px4_sih_hex.toml"))
    assert d.delay.delay_s > 0  # commands in flight
    return d


@pytest.mark.parametrize("kind", ["pid", "lqr-ismc"])
def test_an_attitude_only_update_keeps_the_commands_in_flight(px4_design, kind):
    loop = AxisLoop(px4_design, kind)
    loop.reset(0.0, 0.0, 1.0)
    for k in range(30):
        loop.tick(0.01 * k, 0.05 * k, True, 1.0)
        loop.predict(0.02 * k)
    in_flight = loop._kf.ub.copy()
    assert np.any(in_flight != 0.0)
    x_prior = loop._kf.x
    loop.tick(0.5, 0.0, False, 1.0)  # no velocity this tick
    assert np.array_equal(loop._kf.ub, in_flight)
    assert np.allclose(loop.estimate, x_prior + px4_design.kalman_m[:, 0] * (0.5 - x_prior[0]), atol=1e-12)
