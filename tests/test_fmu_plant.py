"""The fmpy adapter against the real plant FMU (fmus/TwoSiteDHC.fmu, built on demand).

References: the Python plant (same equations, same RK4 and sub-step inside fmi2DoStep), so the two
must agree to round-off; tests/test_fmu.py covers the FMU itself (fmpy validate, CVode).
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from districtfr.core.contract import Plant
from districtfr.cosim.plants.fmu import FMUInterfaceError, FMUPlant, FMUStepError, check_interface
from districtfr.models.twosite import PLANT
from districtfr.models.twosite.equations import STATE_NAMES
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams
from districtfr.models.twosite.plant import PythonPlant
from tests.data.renamed_fmu import RENAMES, make_renamed_fmu


@pytest.fixture(scope="session")
def renamed_fmu(fmu_path, tmp_path_factory) -> Path:
    return make_renamed_fmu(fmu_path, tmp_path_factory.mktemp("swapped") / "Renamed.fmu")


def _inputs(n=40, seed=3):
    rng = np.random.default_rng(seed)
    return np.column_stack([0.5 + 0.25 * np.sin(0.1 * np.arange(n)) + 0.02 * rng.standard_normal(n),
                            0.42 + 0.05 * rng.standard_normal(n)])


def test_satisfies_plant_protocol_and_matches_python_plant(fmu_path):
    """Same inputs through the FMU and the Python plant: same RK4 with the same sub-step, so the
    states agree to round-off (1e-12 over 80 s; the FMU's own acceptance bound is 1e-10)."""
    u = _inputs()
    with FMUPlant(PLANT, fmu_path) as fmu:
        assert isinstance(fmu, Plant)
        py = PythonPlant()
        fmu.reset(None, -10.0)
        py.reset(None, -10.0)
        np.testing.assert_array_equal(fmu.x, py.x)  # both start at the nominal equilibrium
        for k, uk in enumerate(u):
            xf, xp = fmu.step(uk, 2.0), py.step(uk, 2.0)
            np.testing.assert_allclose(xf, xp, rtol=0, atol=1e-12)
            assert fmu.t_s == -10.0 + (k + 1) * 2.0  # t = t0 + k·dt exactly, not a running sum
        for key in ("y1_mw", "y2_mjps", "pressure_kpa"):
            assert fmu.outputs()[key] == pytest.approx(py.outputs()[key], abs=1e-10)


def test_reset_sets_initial_state_and_parameters(fmu_path):
    x_b, _ = equilibrium(y1_pu=1.05, mean_pressure_kpa=800.0)
    with FMUPlant(PLANT, fmu_path, x0=x_b, t0_s=5.0) as fmu:
        np.testing.assert_array_equal(fmu.x, x_b)
        assert fmu.t_s == 5.0
        assert fmu.outputs()["pressure_kpa"] == pytest.approx(800.0, abs=1e-9)
        fmu.step([0.6, 0.3], 2.0)
        fmu.reset()  # back to the nominal equilibrium at t = 0 (a fresh instance)
        np.testing.assert_array_equal(fmu.x, equilibrium()[0])
        assert fmu.t_s == 0.0
    # a parameter override moves the default initial state to the new nominal equilibrium, exactly
    # as for the Python plant, and the FMU then stays there
    P = TwoSiteParams(Q_L2=5.5)
    with FMUPlant(PLANT, fmu_path, params_overrides={"Q_L2": 5.5}) as fmu:
        x0 = equilibrium(P=P)[0]
        np.testing.assert_array_equal(fmu.x, x0)
        u0 = equilibrium(P=P)[1]
        x = fmu.step(u0, 2.0)
        np.testing.assert_allclose(x, x0, atol=1e-9)


def test_state_get_set_round_trip(fmu_path):
    u = _inputs(10)
    with FMUPlant(PLANT, fmu_path) as fmu:
        for uk in u[:4]:
            fmu.step(uk, 2.0)
        snap = fmu.get_state()
        assert snap.serialized is not None  # the FMU declares canSerializeFMUstate
        ahead = [fmu.step(uk, 2.0) for uk in u[4:]]
        t_ahead = fmu.t_s
        fmu.set_state(snap)
        assert fmu.t_s == snap.t_s
        again = [fmu.step(uk, 2.0) for uk in u[4:]]
        np.testing.assert_array_equal(np.array(ahead), np.array(again))
        assert fmu.t_s == t_ahead
        # without the serialized blob the state is restored by re-initializing at x: same result
        fmu.set_state(type(snap)(snap.t_s, snap.x, None))
        np.testing.assert_array_equal(np.array([fmu.step(uk, 2.0) for uk in u[4:]]), np.array(ahead))


def test_nan_input_is_an_error_not_a_nan_trajectory(fmu_path):
    with FMUPlant(PLANT, fmu_path) as fmu:
        with pytest.raises(FMUStepError, match="fmi2"):
            fmu.step([np.nan, 0.4], 2.0)


def test_bad_step_arguments(fmu_path):
    with FMUPlant(PLANT, fmu_path) as fmu:
        with pytest.raises(ValueError, match="dt_s"):
            fmu.step([0.5, 0.4], 0.0)
        with pytest.raises(ValueError, match="2 entries"):
            fmu.step([0.5], 2.0)
        with pytest.raises(ValueError, match="13 finite"):
            fmu.reset(np.zeros(12))


def test_unknown_parameter_and_bad_substep_are_listed_together(fmu_path):
    with pytest.raises(FMUInterfaceError) as exc:
        FMUPlant(PLANT, fmu_path, params_overrides={"Q_L2": -1.0, "no_such_param": 1.0}, substep_s=-0.1)
    msg = str(exc.value)
    assert "Q_L2" in msg and "no_such_param" in msg and "substep_s" in msg


def test_substep_parameter_changes_the_integration(fmu_path):
    """substep_s reaches the FMU: a coarser RK4 gives a (slightly) different trajectory that
    matches the Python plant with the same coarse sub-step."""
    u = _inputs(10)
    with FMUPlant(PLANT, fmu_path, substep_s=0.1) as coarse:
        py = PythonPlant(substep_s=0.1)
        for uk in u:
            xc, xp = coarse.step(uk, 2.0), py.step(uk, 2.0)
        np.testing.assert_allclose(xc, xp, atol=1e-12)
    fine = PythonPlant()
    for uk in u:
        xf = fine.step(uk, 2.0)
    assert np.max(np.abs(xf - xc)) > 1e-9


def test_renamed_fmu_runs_through_a_variable_map(fmu_path, renamed_fmu):
    """A genuine FMU with other variable names, driven through a mapping, gives the same states."""
    u = _inputs(15)
    with FMUPlant(PLANT, renamed_fmu, variable_map=RENAMES, params_overrides={"Q_L2": 5.2}) as swapped, \
            FMUPlant(PLANT, fmu_path, params_overrides={"Q_L2": 5.2}) as real:
        assert [n for n, _ in swapped.interface.inputs] == ["fuel_ref_gt1", "fuel_ref_gt2"]
        for uk in u:
            np.testing.assert_array_equal(swapped.step(uk, 2.0), real.step(uk, 2.0))
        assert swapped.outputs() == real.outputs()


def test_renamed_fmu_without_map_lists_every_missing_variable(renamed_fmu):
    with pytest.raises(FMUInterfaceError) as exc:
        FMUPlant(PLANT, renamed_fmu)
    problems = exc.value.problems
    missing = {"u1", "u2", "y1_mw", "y2_mjps", "pressure_kpa", "V1", "p1", "p2", "U"}
    assert len(problems) == len(missing)  # one line each, all in one error
    for name in missing:
        assert any(p.split(":")[0].endswith(" " + name) for p in problems), name


def test_partial_map_lists_only_what_is_still_missing(renamed_fmu):
    partial = {k: v for k, v in RENAMES.items() if k not in ("y2_mjps", "U")}
    with pytest.raises(FMUInterfaceError) as exc:
        FMUPlant(PLANT, renamed_fmu, variable_map=partial | {"u1": "typo_fuel"})
    msg = str(exc.value)
    assert "output y2_mjps: missing" in msg and "state U: missing" in msg
    assert "'typo_fuel'" in msg and len(exc.value.problems) == 3


def test_check_interface_reports_causality_type_and_map_key_problems(fmu_path):
    """check_interface on an edited model description (fmpy's own validator would reject these
    edits in an archive, so they are made on the parsed object)."""
    from fmpy import read_model_description

    md = copy.deepcopy(read_model_description(str(fmu_path)))
    iface = check_interface(md, PLANT)
    assert [n for n, _ in iface.states] == list(STATE_NAMES)
    assert iface.states_settable and iface.can_get_set_state
    byname = {v.name: v for v in md.modelVariables}
    byname["u2"].causality = "local"
    byname["y1_mw"].causality = "input"
    byname["omega1"].type = "Integer"
    with pytest.raises(FMUInterfaceError) as exc:
        check_interface(md, PLANT, {"not_an_interface_name": "u1"}, path="edited")
    msg = str(exc.value)
    assert "input u2: causality is 'local'" in msg
    assert "output y1_mw: causality is 'input'" in msg
    assert "state omega1: type is Integer" in msg
    assert "'not_an_interface_name' is not a plant interface name" in msg
    assert len(exc.value.problems) == 4
    md.coSimulation = None
    with pytest.raises(FMUInterfaceError, match="co-simulation"):
        check_interface(md, PLANT)


def test_missing_file_and_not_an_fmu(tmp_path):
    with pytest.raises(FileNotFoundError):
        FMUPlant(PLANT, tmp_path / "nothing.fmu")
    junk = tmp_path / "junk.fmu"
    junk.write_bytes(b"not a zip")
    with pytest.raises(FMUInterfaceError, match="cannot read"):
        FMUPlant(PLANT, junk)


def test_two_instances_and_close(fmu_path):
    a = FMUPlant(PLANT, fmu_path, instance_name="a")
    b = FMUPlant(PLANT, fmu_path, instance_name="b")
    a.step([0.7, 0.4], 2.0)
    np.testing.assert_array_equal(b.x, equilibrium()[0])  # b untouched by a's step
    a.close()
    a.close()  # idempotent
    b.step([0.5, 0.4], 2.0)
    b.close()
    with pytest.raises(RuntimeError, match="closed"):
        b.step([0.5, 0.4], 2.0)


def test_fmu_messages_reach_the_plant_log(fmu_path):
    with FMUPlant(PLANT, fmu_path) as fmu:
        with pytest.raises(FMUStepError) as exc:
            fmu.step([np.nan, 0.4], 2.0)
        assert fmu.log and "[ERROR]" in fmu.log[-1]
        assert fmu.log[-1].split(": ", 1)[1] in str(exc.value)  # the message names the cause


def test_a_closed_plant_leaves_no_dangling_fmu_logger(fmu_path):
    """fmpy's native log proxy forwards every FMU message in the process to the one Python logger
    registered last. After an FMUPlant is gone, another FMU (here plain fmpy with its default
    callbacks) logging an error must not call freed memory. Run in a subprocess: the failure
    mode is a segmentation fault."""
    import subprocess
    import sys

    script = f"""
import gc, numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from districtfr.cosim.plants.fmu import FMUPlant
from districtfr.models.twosite import PLANT
p = FMUPlant(PLANT, {str(fmu_path)!r}); p.step([0.5, 0.4], 2.0); p.close(); del p; gc.collect()
md = read_model_description({str(fmu_path)!r})
f = FMU2Slave(guid=md.guid, unzipDirectory=extract({str(fmu_path)!r}),
              modelIdentifier=md.coSimulation.modelIdentifier, instanceName="other")
f.instantiate(); f.setupExperiment(startTime=0.0); f.enterInitializationMode(); f.exitInitializationMode()
try:
    f.setReal([v.valueReference for v in md.modelVariables if v.name == "u1"], [float("nan")])
    f.doStep(0.0, 2.0)
except Exception as exc:
    print("fmu refused:", exc)
print("alive")
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                          cwd=str(Path(__file__).resolve().parents[1]))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "alive" in proc.stdout and "fmu refused" in proc.stdout


def test_an_out_of_range_input_warns_once_not_every_step(fmu_path):
    """u1 = 1.2 > 1 every step: the FMU logs a warning each time (kept in the plant's log), the user
    sees one RuntimeWarning, not 20 (the message carries the value, so Python would repeat it)."""
    import warnings
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with FMUPlant(PLANT, fmu_path) as fmu:
            for _ in range(20):
                fmu.step(np.array([1.2, 0.4]), 2.0)
            logged = [m for m in fmu.log if "u1" in m and "outside" in m]
    shown = [w for w in caught if "u1" in str(w.message)]
    assert len(logged) == 20 and len(shown) == 1
