"""Which design RM-ISMC flies (flightctl/runtime/design_schedule.py): the hover variant in a hold
(``[kalman] hover_r_v``), back on the first non-zero target; the link's excess delay in steps;
each design made once."""

from __future__ import annotations

import numpy as np
import pytest

from flightctl.design import LINK_DELAY_TOLERATED_S, design, hover_variant, with_link_delay
from flightctl.gains import load_gains
from flightctl.runtime.design_schedule import HOVER_AFTER_S, DesignSchedule
from flightctl.runtime.flight_control import FlightControl, TickInput

DT = 0.02


@pytest.fixture(scope="module")
def px4_design():
    d = design(load_gains("px4_sih_hex"))
    assert d.gains.kalman.hover_r_v == 30.0  # the shipped file's
    return d


def test_the_hover_variant_changes_the_filter_gain_only(px4_design):
    d = px4_design
    h = hover_variant(d)
    assert h.gains.kalman.r == (d.gains.kalman.r[0], d.gains.kalman.hover_r_v)
    assert np.array_equal(h.reference.a_m, d.reference.a_m) and np.array_equal(h.surface.s, d.surface.s)
    assert h.surface.delta == d.surface.delta and h.law.feedforward == d.law.feedforward
    assert h.delay.ticks == d.delay.ticks
    assert not np.allclose(h.kalman_m, d.kalman_m)
    # the velocity measured counts for less: its column of the filter's gain is smaller
    assert np.all(np.abs(h.kalman_m[:, 1]) < np.abs(d.kalman_m[:, 1]) + 1e-12)
    assert hover_variant(design(load_gains("sitl_hexa960_feedforward"))) is None  # no hover_r_v: no schedule


def test_a_held_zero_target_hovers_after_a_second_and_the_next_target_leaves_at_once(px4_design):
    s = DesignSchedule.for_design(px4_design)
    assert s.update(0.0, 5.0, 0.0, DT) is None and not s.hovering  # tracking: the flight's own design
    t0 = 10.0
    for k in range(int(round(HOVER_AFTER_S / DT))):  # the stop: still the flight's design
        assert s.update(t0 + k * DT, 0.0, 0.0, DT) is None
    hover = s.update(t0 + HOVER_AFTER_S, 0.0, 0.0, DT)
    assert hover is not None and s.hovering and hover.gains.kalman.r[1] == 30.0
    assert s.update(t0 + 5.0, 0.0, 0.0, DT) is None  # it stays
    back = s.update(t0 + 5.02, 0.3, 0.0, DT)  # the first tick of a new target
    assert back is px4_design and not s.hovering
    # a zero target again starts the second over; the hover design is not made twice
    for k in range(int(round(HOVER_AFTER_S / DT))):
        assert s.update(20.0 + k * DT, 0.0, 0.0, DT) is None
    assert s.update(20.0 + HOVER_AFTER_S, 0.0, 0.0, DT) is hover


def test_without_hover_r_v_only_the_link_moves_the_design():
    d = design(load_gains("sitl_hexa960_feedforward"))
    s = DesignSchedule.for_design(d)
    assert s.hover is None
    assert all(s.update(k * DT, 0.0, 0.0, DT) is None for k in range(200)) and not s.hovering
    assert s.update(4.0, 0.0, 0.025, DT) is None  # a tick of excess (under the 40 ms step): jitter
    late = s.update(4.02, 0.0, 0.1, DT)
    assert late is not None and s.link_delay_s == pytest.approx(0.1)
    assert late.surface.delta > d.surface.delta and late.delay.ticks == d.delay.ticks  # flown through, unpredicted
    assert s.update(4.04, 0.0, 0.12, DT) is None  # moved less than a step
    assert s.update(4.06, 0.0, 0.0, DT) is d  # the link back at its best: the flight's own design
    assert s.update(4.08, 0.0, 0.1, DT) is late  # made once


def test_hover_and_the_link_delay_combine(px4_design):
    s = DesignSchedule.for_design(px4_design)
    s.update(0.0, 0.0, 0.0, DT)
    h = s.update(HOVER_AFTER_S, 0.0, 0.0, DT)
    both = s.update(HOVER_AFTER_S + DT, 0.0, 0.3, DT)
    predicted_ticks = round((0.3 - LINK_DELAY_TOLERATED_S) / DT)
    assert both.gains.kalman.r == h.gains.kalman.r and both.delay.ticks == h.delay.ticks + predicted_ticks
    assert both.surface.delta == pytest.approx(with_link_delay(h, 0.3).surface.delta)
    assert s.update(HOVER_AFTER_S + 2 * DT, 1.0, 0.3, DT).gains.kalman.r == px4_design.gains.kalman.r


def test_swapping_in_the_hover_filter_is_bumpless(px4_design):
    fc = FlightControl(px4_design, "rmismc", hover_thrust=0.5)
    inp = TickInput(0.01, -0.02, 0.3, 0.05, -0.03, 0.0, -5.0, True, 0.0, 0.0)
    fc.engage(inp)
    for _ in range(100):
        fc.tick(inp)
    stay = fc.with_design(px4_design).tick(inp)
    swapped = fc.with_design(hover_variant(px4_design)).tick(inp)
    # the same estimate, reference and integral: the first command differs only by the filter's update
    assert abs(swapped.roll_sp_rad - stay.roll_sp_rad) < 0.01 and abs(swapped.pitch_sp_rad - stay.pitch_sp_rad) < 0.01
