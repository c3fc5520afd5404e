"""The Python plant: the authors' golden trajectory, integrator convergence, pause/resume, bad input."""
import numpy as np
import pytest

from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams
from districtfr.models.twosite.plant import PythonPlant, simulate_inputs, substeps
from tests.golden import golden, golden_inputs, replay


def test_reproduces_authors_simulink_run():
    """Replaying the golden inputs reproduces the authors' y1, y2, y3 within 1e-4 over all 2,580 s.

    The reference is an independent implementation (their Simulink model, variable-step solver);
    a correct model is expected to agree to about 1e-5, and we reach ≈1.3e-6 (the rounding of
    their printed equilibrium inputs sets that floor). 1e-4 is the acceptance bound.
    """
    t, y = replay()
    g = golden()
    assert t[0] == -180.0 and t[-1] == 2400.0
    for i, col in enumerate(("y1_pu", "y2_MJps", "y3_scaled")):
        err = np.max(np.abs(y[:, i] - g[col].to_numpy()))
        assert err < 1e-4, (col, err)
        assert err < 1e-5, (col, err)  # the expected agreement of a correct transcription


def test_integrator_convergence_order_and_accuracy():
    """Halving the RK4 sub-step: the 2,580-s trajectory changes by < 1e-7 at the default 0.01 s, and the
    change shrinks ≈16× per halving (order 4) in the asymptotic range."""
    u = golden_inputs()
    X = {h: simulate_inputs(u, 2.0, substep_s=h) for h in (0.04, 0.02, 0.01, 0.005)}
    d = {h: np.max(np.abs(X[h] - X[h / 2])) for h in (0.04, 0.02, 0.01)}
    assert d[0.01] < 1e-7  # the stated accuracy in models/twosite/plant.py
    for h in (0.04, 0.02):
        order = np.log2(d[h] / d[h / 2])
        assert 3.7 < order < 4.3, (h, order)


def test_pause_and_resume_equals_uninterrupted_run():
    u = golden_inputs()[:200]
    full = simulate_inputs(u, 2.0)
    plant = PythonPlant()
    for k in range(120):
        plant.step(u[k], 2.0)
    snap = plant.get_state()
    other = PythonPlant()  # a fresh instance resumed from the snapshot
    other.set_state(snap)
    for k in range(120, 200):
        other.step(u[k], 2.0)
    np.testing.assert_array_equal(other.x, full[-1])
    assert other.t_s == pytest.approx(400.0)


def test_equilibrium_is_stationary_for_any_parameters():
    """Starting at the equilibrium of modified parameters, the plant stays there (to integration round-off)."""
    P = TwoSiteParams(Q_L2=5.5, e1=5000.0)
    x, u = equilibrium(1.05, 800.0, P)
    plant = PythonPlant(P, x0=x)
    for _ in range(50):
        plant.step(u, 2.0)
    np.testing.assert_allclose(plant.x, x, atol=1e-11)


def test_outputs_in_physical_units():
    y = PythonPlant().outputs()
    assert y["y1_mw"] == pytest.approx(5.0)
    assert y["y2_mjps"] == pytest.approx(1.686667, abs=1e-6)
    assert y["pressure_kpa"] == pytest.approx(780.0)


def test_substeps_rule():
    assert substeps(2.0, 0.01) == 200
    assert substeps(2.0, 0.03) == 67
    assert substeps(0.001, 0.01) == 1


@pytest.mark.parametrize("u,match", [((np.nan, 0.4), "u1=nan"), ((0.5, np.inf), "u2=inf")])
def test_nan_input_is_an_error(u, match):
    with pytest.raises(ValueError, match=match):
        PythonPlant().step(u, 2.0)


@pytest.mark.parametrize("dt", [0.0, -2.0, float("nan")])
def test_non_positive_step_is_an_error(dt):
    with pytest.raises(ValueError, match="dt_s"):
        PythonPlant().step((0.5, 0.4), dt)


def test_bad_substep_and_state():
    with pytest.raises(ValueError, match="substep_s"):
        PythonPlant(substep_s=0.0)
    with pytest.raises(ValueError, match="13 finite"):
        PythonPlant(x0=np.full(13, np.nan))


def test_time_from_integer_step_count():
    """t = t0 + k·dt: 0.1-s steps summed 1,000 times drift from 100.0; the plant's clock must not."""
    plant = PythonPlant(t0_s=-180.0)
    for _ in range(1000):
        plant.step((0.5, 0.42), 0.1)
    assert plant.t_s == -180.0 + 1000 * 0.1


def test_feedforward_law_on_the_paper_reference_reproduces_the_golden_inputs():
    """The authors' open-loop law (districtfr.controllers.feedforward) on the paper's RegD reference built by
    the master's reference (held at nominal before t = 0) gives the inputs recorded in their
    Simulink run, 1,290 steps, to round-off: the open-loop scenario is their run."""
    from districtfr.cosim.bench.plant import open_loop_inputs
    np.testing.assert_allclose(open_loop_inputs(), golden_inputs(), rtol=0, atol=1e-12)
