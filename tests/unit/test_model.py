"""Eq. (5)-(6) and its ZOH discretisation against hand-checked numbers."""

import numpy as np
import pytest
from scipy.signal import cont2discrete

from flightctl.model import discretise, velocity_model, zoh


def test_matrices_match_table1_by_hand(paper_gains):
    m = velocity_model(paper_gains.model)
    # -1/T, -g/T, -2 C_v/m, 1/t_d with Table 1: T 0.27, g 9.81, C_v 0.01, m 5.96, t_d 0.2
    assert m.a[0, 0] == pytest.approx(-3.703704, rel=1e-6)
    assert m.a[1, 0] == pytest.approx(-36.333333, rel=1e-6)
    assert m.a[1, 1] == pytest.approx(-0.00335570, rel=1e-5)
    assert m.a[2, 1] == 1.0
    # the v_d row is a lag: +1/t_d on v, -1/t_d on v_d (the OCR prints +1/t_d twice)
    assert m.a[3, 2] == pytest.approx(5.0) and m.a[3, 3] == pytest.approx(-5.0)
    assert m.b[:, 0] == pytest.approx([0.93 / 0.27, 9.81 * 0.93 / 0.27, 0.0, 0.0])
    assert m.c.tolist() == [[1, 0, 0, 0], [0, 0, 0, 1]]


def test_zoh_scalar_is_exponential():
    phi, gamma = zoh(np.array([[-2.0]]), np.array([[3.0]]), 0.1)
    assert phi[0, 0] == pytest.approx(np.exp(-0.2))
    assert gamma[0, 0] == pytest.approx(3.0 / 2.0 * (1 - np.exp(-0.2)))


def test_discretise_agrees_with_scipy_signal(paper_gains):
    m = velocity_model(paper_gains.model)
    dm = discretise(m, 0.02)
    phi, gamma, *_ = cont2discrete((m.a, m.b, m.c, np.zeros((2, 1))), 0.02, method="zoh")
    assert np.allclose(dm.phi, phi, atol=1e-12)
    assert np.allclose(dm.gamma, gamma, atol=1e-12)


def test_mass_enters_only_through_drag(paper_gains):
    light = velocity_model(paper_gains.with_model(mass_kg=3.96).model)
    heavy = velocity_model(paper_gains.with_model(mass_kg=7.96).model)
    diff = light.a - heavy.a
    assert np.count_nonzero(diff) == 1 and diff[1, 1] != 0
    assert np.array_equal(light.b, heavy.b)
