"""The generic FMU builder: any CasADi model spec exports with the same command.

A second model (the Van der Pol oscillator, ``districtfr.fmus.vanderpol``) is built with ``cosim fmu build
--model``, passes ``fmpy validate``, and its co-simulation and model-exchange runs match an
independent integration (SciPy's DOP853 at tight tolerances) and the Modelica Reference FMU
``VanDerPol`` (same equations, written by the FMI project). The plant's measured-only variant
exposes inputs and measured outputs only.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

from districtfr.cosim.cli.main import main
from districtfr.models.twosite import PLANT
from districtfr.models.twosite.equations import STATE_NAMES

REF = Path(__file__).resolve().parents[2] / "shared" / "fmus" / "reference-fmus"


@pytest.fixture(scope="module")
def vdp_fmu(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("vdp") / "VanDerPolCasADi.fmu"
    assert main(["fmu", "build", "--model", "districtfr.fmus.vanderpol:model", "--output", str(out)]) == 0
    return out


def _oracle(t):
    sol = solve_ivp(lambda _, x: [x[1], (1 - x[0] ** 2) * x[1] - x[0]], (0.0, t[-1]), [2.0, 0.0],
                    method="DOP853", t_eval=t, rtol=1e-12, atol=1e-12)
    return sol.y[0]


def test_a_second_model_builds_with_the_same_command_and_validates(vdp_fmu, capsys):
    assert validate_fmu(str(vdp_fmu)) == []
    md = read_model_description(str(vdp_fmu))
    assert md.coSimulation.modelIdentifier == "VanDerPolCasADi"
    assert [v.name for v in md.modelVariables if v.causality == "input"] == ["u"]
    assert len(md.derivatives) == 2
    # the same command, again: up to date
    assert main(["fmu", "build", "--model", "districtfr.fmus.vanderpol:model", "--output", str(vdp_fmu)]) == 0
    assert "up to date" in capsys.readouterr().out


def test_second_model_cs_and_me_match_an_independent_integration(vdp_fmu):
    """CS (RK4, sub-step 1e-3 s: global error ~1e-10) and ME (fmpy's CVode) against DOP853 at
    1e-12, over 10 s through a limit-cycle transient; and against the Reference FMU VanDerPol."""
    t = np.arange(0.0, 10.0 + 1e-9, 0.1)
    ref = _oracle(t)
    cs = simulate_fmu(str(vdp_fmu), fmi_type="CoSimulation", stop_time=10.0, output_interval=0.1,
                      output=["y"])
    assert np.max(np.abs(cs["y"] - ref)) <= 1e-8
    me = simulate_fmu(str(vdp_fmu), fmi_type="ModelExchange", stop_time=10.0, output_interval=0.1,
                      output=["y"], relative_tolerance=1e-10)
    assert np.max(np.abs(me["y"] - ref)) <= 1e-5
    if (REF / "fmi2" / "VanDerPol.fmu").is_file():
        other = simulate_fmu(str(REF / "fmi2" / "VanDerPol.fmu"), fmi_type="ModelExchange",
                             stop_time=10.0, output_interval=0.1, output=["x0"],
                             relative_tolerance=1e-10)
        assert np.max(np.abs(other["x0"] - ref)) <= 1e-5  # the oracle agrees with the FMI project's


def test_two_generated_fmus_in_one_process_do_not_share_symbols(vdp_fmu, fmu_path):
    """Both binaries define model_rhs etc. internally; with only FMI symbols exported each FMU runs
    its own model (a clash would make one run the other's equations)."""
    from districtfr.cosim.plants.fmu import FMUPlant
    from districtfr.models.twosite.plant import PythonPlant
    vdp = simulate_fmu(str(vdp_fmu), fmi_type="CoSimulation", stop_time=1.0, output_interval=0.1,
                       output=["y"])
    with FMUPlant(PLANT, fmu_path) as plant:
        x = plant.step([0.6, 0.45], 2.0)
        vdp2 = simulate_fmu(str(vdp_fmu), fmi_type="CoSimulation", stop_time=1.0, output_interval=0.1,
                            output=["y"])
    py = PythonPlant()
    np.testing.assert_array_equal(x, py.step([0.6, 0.45], 2.0))
    np.testing.assert_array_equal(vdp["y"], vdp2["y"])


def test_measured_only_variant_exposes_inputs_and_measured_outputs(tmp_path):
    out = tmp_path / "M.fmu"
    assert main(["fmu", "build", "--measured-only", "--output", str(out)]) == 0
    assert validate_fmu(str(out)) == []
    md = read_model_description(str(out))
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    inputs = [v.name for v in md.modelVariables if v.causality == "input"]
    try:  # the instrument set of a real site, where the model defines it
        from districtfr.models.twosite.sensors import SIGNAL_NAMES
        expected = list(SIGNAL_NAMES)
    except ImportError:
        expected = ["y1_mw", "y2_mjps", "pressure_kpa"]
    assert inputs == ["u1", "u2"] and outputs == expected
    assert not set(STATE_NAMES) & set(outputs)
    assert len(md.derivatives) == 13  # still a model-exchange FMU with its 13 (local) states
    res = simulate_fmu(str(out), fmi_type="CoSimulation", stop_time=20.0, output_interval=2.0,
                       output=["pressure_kpa"])
    from districtfr.models.twosite.plant import PythonPlant
    assert abs(res["pressure_kpa"][-1] - PythonPlant().outputs()["pressure_kpa"]) <= 1e-9


def test_a_bad_model_reference_is_exit_2(capsys):
    assert main(["fmu", "build", "--model", "districtfr.fmus.nothing:model"]) == 2
    assert "districtfr.fmus.nothing" in capsys.readouterr().err


def test_second_model_as_fmi3_validates_and_equals_its_fmi2_build(vdp_fmu, tmp_path):
    out = tmp_path / "VanDerPolCasADi-fmi3.fmu"
    assert main(["fmu", "build", "--model", "districtfr.fmus.vanderpol:model", "--fmi-version", "3",
                 "--output", str(out)]) == 0
    assert validate_fmu(str(out)) == []
    a = simulate_fmu(str(vdp_fmu), fmi_type="CoSimulation", stop_time=5.0, output_interval=0.1, output=["y"])
    b = simulate_fmu(str(out), fmi_type="CoSimulation", stop_time=5.0, output_interval=0.1, output=["y"])
    np.testing.assert_array_equal(a["y"], b["y"])
