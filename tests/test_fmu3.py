"""The plant as an FMI 3.0 FMU: built from the same generic core as the FMI 2.0 one, checked by
fmpy's validation and by independent importers, and accepted by the master.

References: the Python plant (same RK4: co-simulation bit for bit), the FMI 2.0 FMU (the same
core: identical runs), the authors' Simulink golden run (1e-5), fmpy's CVode for model exchange.
"""
from __future__ import annotations

import shutil
import subprocess
import zipfile

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

from districtfr.core.paths import REPO
from districtfr.cosim.loop.master import run
from districtfr.cosim.plants.fmu import FMUPlant
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import load_scenario
from districtfr.fmus import build as fb
from districtfr.models.twosite import PLANT
from districtfr.models.twosite.equations import STATE_NAMES
from districtfr.models.twosite.plant import PythonPlant
from tests.golden import DT_S, T0_S, golden, golden_inputs
from tests.helpers import twosite_spec


def _step_signal(u, t0=0.0):
    """fmpy input rows for u held over [t0 + 2k, t0 + 2k + 2): a repeated time stamp is a step."""
    n = len(u)
    sig = np.zeros(2 * n, dtype=[("time", np.float64), ("u1", np.float64), ("u2", np.float64)])
    k = np.arange(n)
    sig["time"][0::2], sig["time"][1::2] = t0 + DT_S * k, t0 + DT_S * (k + 1)
    sig["u1"][0::2] = sig["u1"][1::2] = u[:, 0]
    sig["u2"][0::2] = sig["u2"][1::2] = u[:, 1]
    return sig


def test_fmi3_fmu_validates_and_exports_only_the_fmi3_api(fmu3_path, tmp_path):
    assert validate_fmu(str(fmu3_path)) == []
    md = read_model_description(str(fmu3_path))
    assert md.fmiVersion == "3.0" and md.coSimulation is not None and md.modelExchange is not None
    assert len(md.derivatives) == 13
    names = zipfile.ZipFile(fmu3_path).namelist()
    binary = fb._platform_binary(twosite_spec().identifier, 3)
    assert binary in names and "sources/fmi3Functions.c" in names and "sources/fmi_core.c" in names
    if shutil.which("nm") is None:
        return
    with zipfile.ZipFile(fmu3_path) as zf:
        zf.extract(binary, tmp_path)
    out = subprocess.run(["nm", "-D", "--defined-only", str(tmp_path / binary)], capture_output=True,
                         text=True, check=True).stdout
    exported = {ln.split()[-1] for ln in out.splitlines() if ln.strip()}
    import re
    header = (fb._fmpy_c_code_dir() / "fmi3Functions.h").read_text()
    api = set(re.findall(r"FMI3_Export\s+fmi3\w+TYPE\s+(fmi3\w+);", header))
    assert len(api) == 75 and exported == api, sorted(exported ^ api)


def test_fmi3_through_the_adapter_equals_the_python_plant_and_fmi2(fmu3_path, fmu_path):
    """Golden inputs through FMUPlant (FMI 3.0) = PythonPlant = FMUPlant (FMI 2.0), bit for bit;
    state save/restore through fmi3Get/Serialize/Deserialize/SetFMUState."""
    u = golden_inputs()[:300]
    py = PythonPlant()
    with FMUPlant(PLANT, fmu3_path) as p3, FMUPlant(PLANT, fmu_path) as p2:
        assert p3.interface.fmi_version == 3 and p2.interface.fmi_version == 2
        for k, uk in enumerate(u):
            x3, x2, xp = p3.step(uk, DT_S), p2.step(uk, DT_S), py.step(uk, DT_S)
            assert np.array_equal(x3, xp) and np.array_equal(x2, xp), k
            if k == 150:
                snap = p3.get_state()
        assert p3.outputs() == p2.outputs()
        assert all(p3.outputs()[k] == v for k, v in py.outputs().items() if k in p3.outputs())
        p3.set_state(snap)
        again = [p3.step(uk, DT_S) for uk in u[151:]]
    np.testing.assert_array_equal(again[-1], xp)


def test_fmi3_fmpy_simulate_reproduces_the_golden_run(fmu3_path, fmu_path):
    """FMPy's own simulate_fmu (an importer written independently of this project), CS, on the
    golden inputs from t = −180 s: outputs at the 1,291 grid points within 1e-5 of the authors'
    Simulink run (y1 [p.u.] = y1_mw / 5, y2 [MJ/s], y3 scaled = (p − 780 kPa)/4.0625 kPa), for
    both FMI versions."""
    u = golden_inputs()
    t_grid = T0_S + DT_S * np.arange(len(u) + 1)
    ref = golden().set_index("t_s").loc[t_grid][["y1_pu", "y2_MJps", "y3_scaled"]].to_numpy()
    for path in (fmu3_path, fmu_path):
        res = simulate_fmu(str(path), fmi_type="CoSimulation", start_time=T0_S,
                           stop_time=T0_S + DT_S * len(u), output_interval=DT_S,
                           input=_step_signal(u, T0_S), output=["y1_mw", "y2_mjps", "pressure_kpa"])
        assert len(res) == len(t_grid)
        got = np.column_stack([res["y1_mw"] / 5.0, res["y2_mjps"], (res["pressure_kpa"] - 780.0) / 4.0625])
        err = np.max(np.abs(got - ref), axis=0)
        assert np.all(err <= 1e-5), (path.name, err)


def test_fmi3_model_exchange_with_cvode_matches_the_python_plant(fmu3_path):
    u = golden_inputs()[:200]
    res = simulate_fmu(str(fmu3_path), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
                       start_time=0.0, stop_time=DT_S * len(u), output_interval=DT_S,
                       input=_step_signal(u), record_events=False,
                       output=["y1_mw", "y2_mjps", "pressure_kpa"])
    plant = PythonPlant()
    ref = [plant.outputs()]
    for uk in u:
        plant.step(uk, DT_S)
        ref.append(plant.outputs())
    for name in ("y1_mw", "y2_mjps", "pressure_kpa"):
        assert np.max(np.abs(res[name] - np.array([o[name] for o in ref]))) <= 1e-5, name


def test_fig6_through_the_master_fmi3_equals_fmi2(fmu3_path, fmu_path):
    """The paper's main case (Fig. 6, the proposed MPC with the band) through the master, shortened
    to 60 steps (t = −180 … −60 s: the controller warm-up and band activation are in it), with the FMI 3.0
    plant and with the FMI 2.0 plant: identical trajectories."""
    runs = []
    for path in (fmu3_path, fmu_path):
        sc = load_scenario(REPO / "scenarios" / "fig6.toml", ["run.duration_s=-60", f"plant.fmu={path}"])
        prep = prepare(sc)
        try:
            res = run(prep.plant, prep.controller, prep.reference, prep.settings)
        finally:
            prep.plant.close()
        assert res.complete
        runs.append(res.trajectory())
    cols = ["t_s", "y1_mw", "y2_mjps", "pressure_kpa", "u1", "u2"] + list(STATE_NAMES)
    cols = [c for c in cols if c in runs[0].columns]
    assert len(cols) >= 10 and len(runs[0]) == 60
    np.testing.assert_array_equal(runs[0][cols].to_numpy(), runs[1][cols].to_numpy())


def test_fmi3_conformance_stop_time_logging_and_error_state(fmu3_path, tmp_path):
    """FMI 3.0: a step past the stop time of fmi3EnterInitializationMode is fmi3Error; with debug
    logging off no warning reaches the logger; the FMU state can be got in the error state."""
    from fmpy import extract
    md = read_model_description(str(fmu3_path))
    records = []
    fmu = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(fmu3_path), unzipdir=str(tmp_path / "x")),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="c3")
    fmu.instantiate(logMessage=lambda env, status, cat, msg: records.append((status, msg.decode())))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu.enterInitializationMode(startTime=0.0, stopTime=4.0)
    fmu.exitInitializationMode()
    fmu.setFloat64([vr["u1"]], [1.2])  # out of range: a warning, not logged with logging off
    assert [r for r in records if r[0] == 1] == []
    fmu.doStep(0.0, 2.0)
    fmu.doStep(2.0, 2.0)
    with pytest.raises(FMICallException):
        fmu.doStep(4.0, 2.0)
    assert any("stop time" in m for s, m in records if s == 3)
    st = fmu.getFMUState()  # allowed in the error state
    blob = fmu.serializeFMUState(st)
    assert len(blob) > 0
    fmu.freeFMUState(st)
    assert fmu.getFloat64([0xFFFFFFFF]) == [4.0]  # time, the independent variable
    fmu.terminate()
    fmu.freeInstance()


def test_a_scenario_can_name_the_fmi3_plant_fmu_by_its_repository_path(fmu3_path):
    sc = load_scenario(REPO / "scenarios" / "open_loop.toml",
                       ["run.duration_s=-160", "plant.fmu=fmus/TwoSiteDHC-fmi3.fmu"])  # 10 steps
    prep = prepare(sc)
    try:
        assert prep.plant.interface.fmi_version == 3
        res = run(prep.plant, prep.controller, prep.reference, prep.settings)
    finally:
        prep.plant.close()
    assert res.complete
