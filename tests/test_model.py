"""The symbolic model against reference values computed independently of this code.

Each reference value was computed independently of this code, from the paper authors' equations
(paper Eq. (1)) and physical parameters; matching it checks our transcription of the equations and the
derivation of the normalized coefficients from the physical parameters.
"""
import math

import casadi as ca
import numpy as np
import pytest

from districtfr.models.twosite.equations import outputs_function, rhs_function, symbolic_model
from districtfr.models.twosite.equilibrium import (
    equilibrium,
    equilibrium_at_input,
    equilibrium_line,
    input_limit_halfplanes,
    residual,
    steady_output_map,
)
from districtfr.models.twosite.params import TwoSiteParams, derived, numeric_names
from districtfr.models.twosite.structure import structure

P0 = TwoSiteParams()
p0 = P0.vector()


def test_derived_coefficients_match_the_reference():
    """w_r, p_r, t_h, k_Q, k_F from the physical parameters (reference values to their printed precision)."""
    D = derived(P0)
    assert D.w_r == pytest.approx(31.25, rel=1e-12)
    assert D.p_r == pytest.approx(4062.5, rel=1e-12)
    assert D.t_h1 == pytest.approx(15.4375, rel=1e-12)
    assert D.t_h3 == pytest.approx(6.4, rel=1e-12)
    assert D.k_Q == pytest.approx(8.360092, abs=1e-6)
    assert D.k_F == pytest.approx(8.0, rel=1e-12)
    # the closed forms, evaluated independently of Derived
    h_r = 800e3 / 4.16
    assert D.t_h1 == pytest.approx(1e6 * 3800 / (0.2**4 * h_r**2 * 4.16), rel=1e-12)
    assert D.t_h3 == pytest.approx(0.2**2 * 200 * 4.16 * h_r / 1e6, rel=1e-12)
    # "a 1 MJ/s total heat imbalance moves the mean pressure by 131.6 Pa/s"
    # d(mean p̃)/dt = imbalance / (2 t_h) in scaled units; times p_r gives Pa/s per MJ/s
    assert D.p_r / (2 * D.t_h1) == pytest.approx(131.6, abs=0.05)


def test_numeric_vector_field_matches_the_reference():
    """The vector field with the parameters' numbers substituted (reference values to 6 digits), at
    random states and inputs."""
    rng = np.random.default_rng(1)
    f = rhs_function()
    for _ in range(5):
        x = rng.uniform(-1, 1, 13)
        u = rng.uniform(0, 1, 2)
        s = 4.347826
        ref = [20 * (0.23 + 0.77 * u[0] - x[0]), 2.5 * (x[0] - x[1]), 10 * (x[1] - x[2]),
               20 * (0.23 + 0.77 * u[1] - x[3]), 2.5 * (x[3] - x[4]), 10 * (x[4] - x[5]),
               s * x[7],
               s * (1.948052 * (x[2] - 0.23) - 0.05 * x[7] - math.sin(x[6]) - 0.5 * math.sin(x[6] - x[8])),
               s * x[9],
               s * (0.779221 * (x[5] - 0.23) - 0.05 * x[9] + 0.5 * math.sin(x[6] - x[8]) - math.sin(x[8])),
               0.0647773 * (6 * x[1] - 2 - 8.360092 * x[12]),
               0.0647773 * (6 * x[4] - 5 + 8.360092 * x[12]),
               0.15625 * ((x[10] - x[11]) - 8 * x[12] ** 2)]
        np.testing.assert_allclose(np.asarray(f(x, u, p0)).ravel(), ref, rtol=2e-6, atol=2e-6)


def test_physical_friction_law_opposes_reversed_flow():
    """U·|U| differs from U·U only when U < 0, where it must decelerate the reversed flow less negatively."""
    f = rhs_function()
    x = np.zeros(13)
    x[12] = -0.3
    pa = TwoSiteParams().vector()
    pp = TwoSiteParams(friction_law="physical").vector()
    # equal pressures: friction alone acts; authors' U·U pushes the reversed flow further negative
    assert float(f(x, [0.5, 0.5], pa)[12]) == pytest.approx(-8 * 0.09 / 6.4)
    assert float(f(x, [0.5, 0.5], pp)[12]) == pytest.approx(+8 * 0.09 / 6.4)
    x[12] = 0.3
    assert float(f(x, [0.5, 0.5], pa)[12]) == float(f(x, [0.5, 0.5], pp)[12])


def test_nominal_equilibrium_matches_the_reference():
    x, u = equilibrium()
    np.testing.assert_allclose(u, [0.4992784993, 0.4184704185], atol=1e-10)
    np.testing.assert_allclose(x[0:3], 0.6144444444, atol=1e-10)
    np.testing.assert_allclose(x[3:6], 0.5522222222, atol=1e-10)
    assert x[6] == pytest.approx(0.6635229638, abs=1e-10)
    assert x[8] == pytest.approx(0.3942370152, abs=1e-10)
    assert x[7] == x[9] == 0.0
    assert x[10] == pytest.approx(0.1628157373, abs=1e-10)
    assert x[11] == pytest.approx(-0.1628157373, abs=1e-10)
    assert x[12] == pytest.approx(0.2017521606, abs=1e-10)
    y, yp = outputs_function()(x, p0)
    assert float(yp[0]) == pytest.approx(5.0, abs=1e-12)
    assert float(yp[1]) == pytest.approx(1.686667, abs=1e-6)
    assert float(yp[2]) == pytest.approx(780.0, abs=1e-12)
    assert np.max(np.abs(residual(x, u))) < 1e-13


def test_eigenvalues_at_equilibrium():
    """Jacobian eigenvalues (reference values): an exact zero (mean pressure integrates the imbalance) and 12 others."""
    m = symbolic_model()
    J = ca.Function("J", [m.x, m.u, m.p], [ca.jacobian(m.xdot, m.x)])
    x, u = equilibrium()
    ev = np.linalg.eigvals(np.array(J(x, u, p0)))
    ref = np.array([-20, -20, -10, -10, -2.5, -2.5, -0.25219 + 0.32501j, -0.25219 - 0.32501j,
                    -0.108696 + 5.871385j, -0.108696 - 5.871385j,
                    -0.108696 + 4.008964j, -0.108696 - 4.008964j, 0.0])
    for r in ref:  # each reference eigenvalue is matched by one of ours to the printed precision
        assert np.min(np.abs(ev - r)) < 1e-5, r
    assert np.min(np.abs(ev)) < 1e-12


@pytest.mark.parametrize("y1,R", [(0.8, 760.0), (1.0, 780.0), (1.2, 820.0)])
def test_equilibria_along_the_line(y1, R):
    """Every point on the equilibrium line, at any mean pressure, is an equilibrium of the full model."""
    x, u = equilibrium(y1, R)
    assert np.max(np.abs(residual(x, u))) < 1e-12
    _, yp = outputs_function()(x, p0)
    line = equilibrium_line()
    assert float(yp[0]) / 5.0 == pytest.approx(y1, abs=1e-12)
    assert float(yp[1]) == pytest.approx(line.c - line.a * y1, abs=1e-12)
    assert float(yp[2]) == pytest.approx(R, abs=1e-9)


def test_equilibrium_line_matches_the_reference():
    line = equilibrium_line()
    assert -line.a == pytest.approx(5.1333, abs=1e-4)
    assert line.c == pytest.approx(-3.4467, abs=1e-4)


def test_steady_map_agrees_with_full_model():
    """Quasi-steady (y1, y2) = M u + c against the full model's equilibrium outputs at those inputs."""
    M, c = steady_output_map()
    for y1 in (0.9, 1.0, 1.1):
        x, u = equilibrium(y1)
        _, yp = outputs_function()(x, p0)
        np.testing.assert_allclose(M @ u + c, [float(yp[0]) / 5.0, float(yp[1])], atol=1e-12)


def test_input_limit_lines_match_the_reference():
    hp = {h.label: h for h in input_limit_halfplanes(u_max=(0.6, 1.0))}
    hp1 = {h.label: h for h in input_limit_halfplanes()}
    # reference: u1 ≤ 0.6 ⇒ y2 + 3.85 y1 ≤ 6.351; u1 ≤ 1 ⇒ … ≤ 9.585; u1 ≥ 0 ⇒ … ≥ 1.5;
    #       u2 ≤ 1 ⇒ y2 ≥ 1.54 y1 − 1.734; u2 ≥ 0 ⇒ y2 ≤ 1.54 y1 + 1.5
    h = hp["u1 <= 0.6"]
    assert (h.a, h.b, h.c) == pytest.approx((3.85, 1.0, 6.351), abs=1e-9)
    h = hp1["u1 <= 1"]
    assert (h.a, h.b, h.c) == pytest.approx((3.85, 1.0, 9.585), abs=1e-9)
    h = hp1["u1 >= 0"]
    assert (h.a, h.b, h.c) == pytest.approx((-3.85, -1.0, -1.5), abs=1e-9)
    h = hp1["u2 <= 1"]
    assert (h.a, h.b, h.c) == pytest.approx((1.54, -1.0, 1.734), abs=1e-9)
    h = hp1["u2 >= 0"]
    assert (h.a, h.b, h.c) == pytest.approx((-1.54, 1.0, 1.5), abs=1e-9)


def test_point_B():
    """u1 ≤ 0.6 meets the equilibrium line at u = (0.6, 0.317749): 5.4532 MW, 2.1520 MJ/s."""
    x, u = equilibrium_at_input(0.6)
    assert u[1] == pytest.approx(0.317749, abs=1e-6)
    assert np.max(np.abs(residual(x, u))) < 1e-12
    _, yp = outputs_function()(x, p0)
    assert float(yp[0]) == pytest.approx(5.4532, abs=1e-4)
    assert float(yp[1]) == pytest.approx(2.1520, abs=1e-4)


def test_relative_degree_and_decoupling_matrix():
    """Detected (5, 4) and A(x) = [[14177.694 cos x7, 5671.0775 cos x9], [19.546369, −19.546369]]."""
    s = structure()
    assert s.normal_form.relative_degree == (5, 4)
    rng = np.random.default_rng(3)
    for _ in range(4):
        x = rng.uniform(-1, 1, 13)
        A, _ = s.decoupling(x, p0)
        ref = [[14177.694 * math.cos(x[6]), 5671.0775 * math.cos(x[8])], [19.546369, -19.546369]]
        np.testing.assert_allclose(np.array(A), ref, rtol=1e-7)
    x, _ = equilibrium()
    A, _ = s.decoupling(x, p0)
    assert np.linalg.det(np.array(A)) == pytest.approx(-3.2067e5, rel=1e-4)


def test_lie_derivatives_are_output_derivatives():
    """ξ₂ = dy1/dt and ξ₇ = dy2/dt along the flow: the Lie chain against a chord of the simulated outputs.

    Both outputs have relative degree ≥ 2, so their first derivatives do not depend on u. The chord
    over [0, dt] equals the derivative at dt/2 up to O(dt²) ≈ 1e-6 relative for dt = 1 ms.
    """
    from districtfr.models.twosite.plant import PythonPlant
    s = structure()
    x, u = equilibrium()
    x = x + np.r_[np.zeros(6), 0.05, 0.02, -0.03, 0.01, 0, 0, 0.01]
    dt = 1e-3
    z0, _ = s.phi(x, p0)
    end, mid = PythonPlant(x0=x, substep_s=1e-4), PythonPlant(x0=x, substep_s=1e-4)
    end.step(u, dt)
    mid.step(u, dt / 2)
    z1, _ = s.phi(end.x, p0)
    zm, _ = s.phi(mid.x, p0)
    assert (float(z1[0]) - float(z0[0])) / dt == pytest.approx(float(zm[1]), rel=1e-5, abs=1e-8)
    assert (float(z1[5]) - float(z0[5])) / dt == pytest.approx(float(zm[6]), rel=1e-5, abs=1e-8)


@pytest.mark.parametrize("bad,match", [
    ({"Q_L2": -1.0}, "Q_L2"), ({"t_v1": float("nan")}, "t_v1"), ({"e1": 0.0}, "e1"),
    ({"alpha1": 1.2}, "alpha1"), ({"friction_law": "quadratic"}, "friction_law"),
])
def test_bad_parameters_name_the_value(bad, match):
    with pytest.raises(ValueError, match=match):
        TwoSiteParams(**bad)


def test_unknown_parameter_names_listed():
    with pytest.raises(ValueError, match="bogus.*nope|nope.*bogus"):
        TwoSiteParams().replace(bogus=1.0, nope=2.0)


def test_parameter_vector_order():
    assert len(TwoSiteParams().vector()) == len(numeric_names()) == symbolic_model().p.shape[0]
    assert TwoSiteParams(friction_law="physical").vector()[-1] == 1.0
