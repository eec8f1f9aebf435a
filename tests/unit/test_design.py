"""Steps 2-4 of the design and Method B against the paper's numbers and textbook oracles."""

import json

import numpy as np
import pytest
import scipy.linalg

from hypothesis import given, settings
from hypothesis import strategies as st

from flightctl.design import (
    PAPER_LQR_F,
    DesignError,
    dare_doubling,
    design,
    design_summary,
    kalman_gain,
    reference_gains,
    reference_model_matrix,
    REFERENCE_OUTPUT,
)
from flightctl.model import DiscreteModel, input_invariant


def test_k1_and_k2_within_paper_tolerance(paper_design):
    ref = paper_design.reference
    assert ref.k1 == pytest.approx(0.0814, rel=0.01)
    for ours, paper in zip(ref.k2, [-0.1424, -0.0880, -0.0586]):
        assert ours == pytest.approx(paper, rel=0.02)
    # eq. (12) has no exact solution: the residual is reported and non-zero
    assert ref.residual > 1.0


def test_k2_is_the_least_squares_solution_of_eq12(paper_design):
    a3, b3 = paper_design.model.a3, paper_design.model.b3
    a_m = paper_design.reference.a_m
    k2 = paper_design.reference.k2
    base = np.linalg.norm(b3 @ k2[None, :] - (a_m - a3))
    rng = np.random.default_rng(0)
    for _ in range(20):  # any perturbation of K2 makes the residual worse
        k = k2 + 1e-3 * rng.standard_normal(3)
        assert np.linalg.norm(b3 @ k[None, :] - (a_m - a3)) > base


def test_reference_model_has_the_notes_poles_and_unit_dc_gain(paper_design):
    ref = paper_design.reference
    assert sorted(np.linalg.eigvals(ref.a_m).real) == pytest.approx([-15.0, -2.0, -1.0])
    assert ref.steady_state(5.0)[2] == pytest.approx(5.0)  # eq. (13): Y_m -> r
    # discrete version settles to the same
    x = np.zeros(3)
    for _ in range(2500):  # 50 s: the slowest pole is -1 1/s
        x = ref.phi_m @ x + ref.gamma_m[:, 0] * 5.0
    assert x == pytest.approx(ref.steady_state(5.0), abs=1e-9)


def test_reference_gains_scalar_oracle():
    # one-state A_m = -2, B3 = 4: K1 = -(1/(-2) * 4)^-1 = 0.5
    k1, k2, residual = reference_gains(np.array([[-1.0]]), np.array([[4.0]]), np.array([[-2.0]]), np.array([[1.0]]))
    assert k1 == pytest.approx(0.5)
    assert k2 == pytest.approx([-0.25])
    assert residual == pytest.approx(0.0, abs=1e-15)


def test_g_matches_table2(paper_design):
    assert paper_design.lqr.g == pytest.approx([0.003, 0.0293, 0.0], abs=5e-5)


def test_lqr_gain_acts_like_the_papers_on_the_physical_manifold(paper_design):
    f = paper_design.lqr.f_reduced
    g = paper_design.gains.model.gravity_mps2
    paper_theta = PAPER_LQR_F[0] + g * PAPER_LQR_F[1]
    assert f[0] == pytest.approx(paper_theta, rel=0.01)
    assert f[1] == pytest.approx(PAPER_LQR_F[2], rel=0.01)
    # and it stabilises the reduced plant it was designed on
    p = paper_design.gains.model
    a2 = np.array([[-1 / p.t_att_s, 0], [g, -2 * p.c_v / p.mass_kg]])
    b2 = np.array([[p.k_att / p.t_att_s], [0]])
    assert np.max(np.linalg.eigvals(a2 - b2 @ f[None, :]).real) < 0


def test_sliding_surface_poles_stable_and_sigma_invariant(paper_design):
    s = paper_design.surface
    assert s.sb == pytest.approx(-0.5268 * 0.93 / 0.27 + 0.3255 * 9.81 * 0.93 / 0.27)
    assert s.authority_rad == pytest.approx(1.6 / s.sb)
    assert np.all(s.poles.real < 0) and len(s.poles) == 3
    a_eq = s.a_s - s.b_s @ (s.s[None, :] @ s.a_s) / s.sb
    assert np.allclose(s.s @ a_eq, 0.0, atol=1e-12)  # sigma' = 0 under u_eq


def test_scalar_kalman_against_closed_form():
    # x+ = a x + w (q), z = x + v (r): P = a^2 P r/(P + r) + q, i.e. the positive root of
    # P^2 + (r - a^2 r - q) P - q r = 0; gain M = P/(P + r)
    a, q, r = 0.9, 0.5, 2.0
    dm = DiscreteModel(np.array([[a]]), np.array([[1.0]]), np.array([[1.0]]), 0.1)
    k = kalman_gain(dm, q, (r,))
    bq = r - a * a * r - q
    p_exact = (-bq + np.sqrt(bq * bq + 4 * q * r)) / 2
    assert k.p[0, 0] == pytest.approx(p_exact)
    assert k.m[0, 0] == pytest.approx(p_exact / (p_exact + r))
    assert k.radius == pytest.approx(a * (1 - p_exact / (p_exact + r)))


def _full_radius(d) -> float:
    return float(np.max(np.abs(np.linalg.eigvals((np.eye(4) - d.kalman_m @ d.discrete.h) @ d.discrete.phi))))


def test_kalman_gain_solves_the_riccati_equation(paper_design):
    d = paper_design.discrete
    p, m = paper_design.kalman_p, paper_design.kalman_m
    q = d.gamma @ d.gamma.T * 0.1
    r = np.diag([0.1, 10.0])
    # designed on the three excited states, P still solves the paper's full 4-state equation
    p_next = d.phi @ (p - p @ d.h.T @ np.linalg.inv(d.h @ p @ d.h.T + r) @ d.h @ p) @ d.phi.T + q
    assert np.allclose(p_next, p, rtol=1e-8, atol=1e-12)
    assert np.allclose(m, p @ d.h.T @ np.linalg.inv(d.h @ p @ d.h.T + r))
    # strictly stable on what it estimates; the invariant direction is held (|lambda| = 1 exactly)
    assert paper_design.kalman.holds_invariant and paper_design.kalman.radius < 0.99
    assert _full_radius(paper_design) == pytest.approx(1.0, abs=1e-9)


def test_input_noise_cannot_move_the_invariant_and_the_filter_keeps_it(paper_design):
    """z = g theta - a - d v is untouched by Phi, Gamma and M: an estimate that starts on the
    physical manifold (z = 0) stays there, whatever the measurements."""
    z, basis = input_invariant(paper_design.model)
    d = paper_design.discrete
    assert np.allclose(z @ paper_design.model.a, 0.0, atol=1e-12) and abs(z @ paper_design.model.b[:, 0]) < 1e-12
    assert np.allclose(z @ d.phi, z, atol=1e-12) and abs(z @ d.gamma[:, 0]) < 1e-12
    assert np.allclose(z @ paper_design.kalman_m, 0.0, atol=1e-14)
    assert np.allclose(z @ basis, 0.0)
    rng = np.random.default_rng(1)
    x = np.zeros(4)
    for _ in range(5000):
        y = rng.normal(size=2)
        x = d.phi @ x + d.gamma[:, 0] * rng.normal()
        x = x + paper_design.kalman_m @ (y - d.h @ x)
    assert abs(z @ x) < 1e-9


# the paper's file and the variants the issue names: k_att 0.8-1.2, T 0.2-0.35 s, 3.96-10.82 kg
_VARIANTS = [(k, t, m) for k in (0.8, 0.93, 1.0, 1.2) for t in (0.2, 0.27, 0.35) for m in (3.96, 5.96, 10.82)]


@pytest.mark.parametrize("k_att,t_att_s,mass_kg", _VARIANTS)
def test_paper_variants_design_and_both_solvers_agree(paper_gains, k_att, t_att_s, mass_kg):
    """The design must not depend on rounding: the well-posed reduced problem is solved the same
    by scipy's pencil method and by doubling, and a 1e-12 nudge of the inputs (a different BLAS,
    CPU or summation order) moves M by no more than 1e-9."""
    g = paper_gains.with_model(k_att=k_att, t_att_s=t_att_s, mass_kg=mass_kg)
    d = design(g)
    assert d.kalman.holds_invariant and d.kalman.radius < 0.995 and d.warnings == ()
    _, basis = input_invariant(d.model)
    left = np.linalg.pinv(basis)
    phi, h = left @ d.discrete.phi @ basis, d.discrete.h @ basis
    q = left @ (d.discrete.gamma @ d.discrete.gamma.T * g.kalman.q) @ left.T
    r = np.diag(g.kalman.r)
    theirs = scipy.linalg.solve_discrete_are(phi.T, h.T, q, r)
    ours = dare_doubling(phi.T, h.T, q, r)
    assert np.allclose(ours, theirs, rtol=1e-8, atol=1e-12)
    rng = np.random.default_rng(int(k_att * 1000 + t_att_s * 100 + mass_kg))
    for _ in range(3):
        nudged = g.with_model(**{name: getattr(g.model, name) * (1 + 1e-12 * rng.standard_normal())
                                 for name in ("k_att", "t_att_s", "mass_kg", "c_v", "t_d_s")})
        assert np.allclose(design(nudged).kalman_m, d.kalman_m, rtol=0, atol=1e-9)
    # K1, K2 and G do not involve the filter: the paper's numbers stay where they were
    if (k_att, t_att_s, mass_kg) == (0.93, 0.27, 5.96):
        assert d.reference.k1 == pytest.approx(0.0813, abs=1e-4)
        assert d.lqr.g == pytest.approx([0.003, 0.0293, 0.0], abs=5e-5)


def test_paper_gain_is_the_limit_of_the_full_filter(paper_design):
    """The 4-state Riccati recursion of the paper, run long, approaches the same M (the invariant
    direction's covariance decays like 1/k, which is why solvers of the full DARE are fragile)."""
    d = paper_design.discrete
    q = d.gamma @ d.gamma.T * 0.1
    r = np.diag([0.1, 10.0])
    p = np.eye(4)
    for _ in range(20000):
        s_inv = np.linalg.inv(d.h @ p @ d.h.T + r)
        p = d.phi @ (p - p @ d.h.T @ s_inv @ d.h @ p) @ d.phi.T + q
    m = p @ d.h.T @ np.linalg.inv(d.h @ p @ d.h.T + r)
    assert np.allclose(m, paper_design.kalman_m, rtol=0, atol=2e-3)


def test_deviated_model_s1_designs(paper_gains):
    # scipy's DARE refuses the full 4-state s1 problem on some machines; the design must not
    d = design(paper_gains.with_model(k_att=0.8, t_att_s=0.3, mass_kg=5.0))
    assert d.kalman.radius < 1.0


def test_authority_check_flags_sih_like_drag(paper_gains):
    # docs/paper-corrections.md: with 1 N/(m/s) per kg of drag the paper's c = 1.6 cannot hold 5 m/s
    sih = paper_gains.with_model(k_att=1.06, t_att_s=0.26, mass_kg=1.0, c_v=0.5)
    import dataclasses

    sih = dataclasses.replace(sih, envelope=dataclasses.replace(sih.envelope, max_speed_mps=5.0, mass_range_kg=(1.0, 1.815)),
                              kalman=dataclasses.replace(sih.kalman, disturbance_q=0.05))
    d = design(sih)
    assert not d.authority.ok
    assert any("switching authority" in w and "raise c" in w for w in d.warnings)
    assert 3.0 < d.authority.suggested_c < 5.0  # the notes found c = 4 works
    fixed = design(dataclasses.replace(sih, ismc=dataclasses.replace(sih.ismc, c=d.authority.suggested_c)))
    assert fixed.authority.ok


def test_disturbance_noise_designs_on_all_four_states(paper_gains):
    """An acceleration disturbance excites z too: the full 4-state DARE is then well posed and
    the filter estimates every state (strictly stable, no invariant held)."""
    import dataclasses

    fixed = design(dataclasses.replace(paper_gains, kalman=dataclasses.replace(paper_gains.kalman, disturbance_q=0.01)))
    assert not fixed.kalman.holds_invariant
    assert fixed.kalman.radius == pytest.approx(_full_radius(fixed)) and fixed.kalman.radius < 0.999
    assert fixed.warnings == ()


def test_paper_design_has_enough_authority(paper_design):
    assert paper_design.authority.ok
    assert paper_design.warnings == ()


def test_summary_is_json(paper_design):
    s = json.loads(json.dumps(design_summary(paper_design)))
    assert s["K1"] == pytest.approx(paper_design.reference.k1)
    assert len(s["M"]) == 4 and len(s["M"][0]) == 2
    assert reference_model_matrix((-15, -40, -3, -2)).tolist() == s["reference_model"]["A_m"]
    assert REFERENCE_OUTPUT.tolist() == s["reference_model"]["C_m"]


_VALID = st.fixed_dictionaries({
    "mass_kg": st.floats(0.5, 30.0), "k_att": st.floats(0.5, 1.5), "t_att_s": st.floats(0.05, 1.0),
    "c_v": st.floats(0.0, 5.0), "t_d_s": st.floats(0.01, 0.5),
})


@settings(max_examples=60, deadline=None)
@given(model=_VALID, k_m=st.lists(st.floats(-60.0, -0.2), min_size=4, max_size=4),
       s=st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4), c=st.floats(0.1, 10.0))
def test_property_random_valid_parameters_design_or_refuse(paper_gains, model, k_m, s, c):
    """Any valid parameter set gives a stable design, or a clear one-line refusal."""
    import dataclasses

    from flightctl.gains import GainsError, gains_from_dict, gains_to_dict

    doc = gains_to_dict(paper_gains)
    doc["model"].update(model)
    doc["reference_model"]["k_m"] = k_m
    doc["ismc"].update(s=s, c=c)
    try:
        g = gains_from_dict(doc, "random.toml")
        d = design(g)
    except (GainsError, DesignError) as exc:
        text = str(exc)
        assert text and "\n" not in text
        return
    assert np.all(d.surface.poles.real < 0)
    assert d.kalman.radius < 1.0  # strictly stable on what it estimates
    assert _full_radius(d) <= 1 + 1e-9  # and the held invariant never grows
    assert np.all(np.linalg.eigvals(d.reference.a_m).real < 0)
    assert np.isfinite(d.reference.k1) and np.all(np.isfinite(d.reference.k2))


def test_unstable_surface_is_refused(paper_gains):
    import dataclasses

    bad = dataclasses.replace(paper_gains, ismc=dataclasses.replace(paper_gains.ismc, s=(-0.5268, 0.3255, -0.9954, 0.5511)))
    with pytest.raises(DesignError, match=r"\[ismc\] s gives unstable sliding dynamics"):
        design(bad)
