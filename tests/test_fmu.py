"""The plant FMU (fmus/build.py + fmus/src/fmi2_twosite.c) against the Python plant and the golden run.

The FMU is built once per test session (tests/conftest.py) and driven through fmpy: the
low-level ``FMU2Slave`` / ``FMU2Model`` API for co-simulation and the FMI calls themselves, and
``fmpy.simulate_fmu`` with CVode for model exchange. The references are
``districtfr.models.twosite.plant.PythonPlant`` (same equations, same RK4: agreement to round-off), the authors'
Simulink run ``shared/data/authors_open_loop.csv`` (``tests.golden``) and the model's equilibria
(checked against reference values computed independently from the paper's equations in ``tests/test_model.py``).
"""
from __future__ import annotations

import ctypes
import math
import os
import shutil
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Model,
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)

from districtfr.fmus import build as fb
from districtfr.models.twosite.equations import NX, STATE_DESCRIPTIONS, STATE_NAMES, rhs_function
from districtfr.models.twosite.equilibrium import equilibrium, residual
from districtfr.models.twosite.params import TwoSiteParams, describe, numeric_names
from districtfr.models.twosite.plant import DEFAULT_SUBSTEP_S, PythonPlant
from tests.golden import DT_S, T0_S, golden, golden_inputs
from tests.helpers import twosite_layout, twosite_spec

_L = twosite_layout()
MODEL_IDENTIFIER = twosite_spec().identifier
VR_X = list(range(_L["STATE0"], _L["STATE0"] + NX))
VR_U = [_L["U0"], _L["U0"] + 1]
VR_Y = [_L["Y0"], _L["Y0"] + 1, _L["Y0"] + 2]
VR_YS = [_L["YSCALED0"], _L["YSCALED0"] + 1, _L["YSCALED0"] + 2]
VR_P = {n: _L["P0"] + i for i, n in enumerate(numeric_names())}
VR_SUBSTEP = _L["SUBSTEP"]


@pytest.fixture(scope="module")
def md(fmu_path):
    return read_model_description(str(fmu_path))


@pytest.fixture(scope="module")
def unzipdir(fmu_path, tmp_path_factory) -> str:
    return extract(str(fmu_path), unzipdir=str(tmp_path_factory.mktemp("unzipped")))


# fmpy's native logger proxy forwards every FMU message in the process to the Python logger
# registered last; a freed Log would leave it pointing at freed memory, so every Log lives as long
# as the process (districtfr.cosim.plants.fmu solves the same problem with one routing logger).
_ALIVE: list["Log"] = []


class Log:
    """FMI callbacks whose logger records (status, category, message)."""

    def __init__(self) -> None:
        from fmpy import calloc, free
        self.records: list[tuple[int, str, str]] = []

        def logger(env, instance, status, category, message):
            self.records.append((status, (category or b"").decode(), (message or b"").decode()))

        self._logger = logger
        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        from fmpy.logging import addLoggerProxy  # formats the variadic message before Python sees it
        addLoggerProxy(ctypes.byref(self.callbacks))
        _ALIVE.append(self)

    def messages(self, status: int) -> list[str]:
        return [m for s, _, m in self.records if s == status]


def open_fmu(md, unzipdir, name="plant", *, kind="cs", log: Log | None = None, logging_on=False,
             params: dict[str, float] | None = None, x0=None, u0=None, t0=0.0):
    """An initialized instance (FMU2Slave or FMU2Model) with parameters, start state and inputs set."""
    cls = FMU2Slave if kind == "cs" else FMU2Model
    fmu = cls(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=MODEL_IDENTIFIER, instanceName=name)
    fmu.instantiate(callbacks=log.callbacks if log else None, loggingOn=logging_on)
    fmu.setupExperiment(startTime=t0)
    for n, v in (params or {}).items():
        fmu.setReal([VR_P[n]], [float(v)])
    if x0 is not None:
        fmu.setReal(VR_X, [float(v) for v in x0])
    if u0 is not None:
        fmu.setReal(VR_U, [float(v) for v in u0])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    return fmu


def cs_run(fmu, u_seq, t0=0.0):
    """States (n+1, 13) at the communication points, t_k = t0 + k·2 s from the integer k."""
    xs = [fmu.getReal(VR_X)]
    for k, u in enumerate(u_seq):
        fmu.setReal(VR_U, [float(u[0]), float(u[1])])
        fmu.doStep(t0 + k * DT_S, DT_S)
        xs.append(fmu.getReal(VR_X))
    return np.array(xs)


def me_derivatives(me) -> np.ndarray:
    """fmi2GetDerivatives of a model-exchange instance, (13,)."""
    buf = (ctypes.c_double * NX)()
    me.getDerivatives(buf, NX)
    return np.array(buf[:])


def python_run(u_seq, params=None, x0=None):
    plant = PythonPlant(params, x0=x0)
    xs = [plant.x]
    for u in u_seq:
        xs.append(plant.step(u, DT_S))
    return np.array(xs)


# ------------------------------------------------------------------------------------------------


def test_fmpy_validate_reports_no_problems(fmu_path):
    """``fmpy validate`` (schema, names, ModelStructure, start values, units) finds nothing: an exact check."""
    from fmpy.validation import validate_fmu
    assert validate_fmu(str(fmu_path)) == []


def test_model_description_is_generated_from_the_parameter_object(md, fmu_path):
    """Every entry of ``describe()`` is a parameter with its unit, start and description; states,
    inputs and outputs carry the model's names, the inputs start at the nominal equilibrium, and
    binaries plus sources are in the archive. String/exact-float comparisons (start values are
    written with ``repr``, which round-trips)."""
    by_name = {v.name: v for v in md.modelVariables}
    for d in describe():
        v = by_name[d["name"]]
        assert v.causality == "parameter" and v.variability in ("fixed", "tunable")
        assert float(v.start) == d["start"]
        assert (v.unit or "") == d["unit"]
        assert v.description == d["description"]
    assert by_name["Q_L2"].variability == "tunable" and by_name["P_base"].variability == "fixed"
    assert float(by_name["substep_s"].start) == DEFAULT_SUBSTEP_S
    x0, u0 = equilibrium()
    for i, (n, desc) in enumerate(zip(STATE_NAMES, STATE_DESCRIPTIONS)):
        v = by_name[n]
        assert (v.causality, v.initial, v.description) == ("output", "exact", desc)
        assert float(v.start) == x0[i]
        assert by_name[f"der({n})"].derivative is v
    for i in range(2):
        v = by_name[f"u{i + 1}"]
        assert (v.causality, float(v.min), float(v.max), float(v.start)) == ("input", 0.0, 1.0, u0[i])
    assert {n: by_name[n].unit for n in ("y1_mw", "y2_mjps", "pressure_kpa")} == \
        {"y1_mw": "MW", "y2_mjps": "MJ/s", "pressure_kpa": "kPa"}
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    assert md.modelExchange is not None and md.numberOfContinuousStates == NX
    names = zipfile.ZipFile(fmu_path).namelist()
    assert "binaries/linux64/TwoSiteDHC.so" in names
    assert {"sources/fmi2Functions.c", "sources/fmi_core.c", "sources/model_functions.c",
            "sources/model_config.h", "sources/buildDescription.xml"} <= set(names)


def test_cosimulation_matches_python_plant_on_golden_inputs(md, unzipdir):
    """CS FMU vs PythonPlant over the authors' open-loop inputs (1,290 steps of 2 s from the nominal
    equilibrium): both take 200 RK4 sub-steps of 0.01 s per step of the same CasADi expression, so
    only compiler rounding may differ; bound 1e-10 in every state (the acceptance bound)."""
    u = golden_inputs()
    fmu = open_fmu(md, unzipdir)
    try:
        x_fmu = cs_run(fmu, u)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    x_py = python_run(u)
    assert x_fmu.shape == x_py.shape == (len(u) + 1, NX)
    assert np.max(np.abs(x_fmu - x_py)) <= 1e-10


def test_cosimulation_reproduces_golden_outputs(md, unzipdir):
    """FMU outputs on the 2-s grid vs the authors' Simulink samples at those exact times (the golden
    file has a sample at every one of the 1,291 grid points, so nothing is interpolated). The model
    replays the golden run to about 1e-6; the bound 1e-5 in y1 [p.u.], y2 [MJ/s] and y3 [scaled] is
    the agreement expected of a correct transcription of the equations ("about 1e-5") and 10×
    tighter than the plant model's acceptance bound 1e-4. The physical outputs are checked against
    the scaled ones through the model's unit conversions."""
    u = golden_inputs()
    g = golden()
    fmu = open_fmu(md, unzipdir, t0=T0_S)
    ys, yp = [fmu.getReal(VR_YS)], [fmu.getReal(VR_Y)]
    try:
        for k in range(len(u)):
            fmu.setReal(VR_U, list(map(float, u[k])))
            fmu.doStep(T0_S + k * DT_S, DT_S)
            ys.append(fmu.getReal(VR_YS))
            yp.append(fmu.getReal(VR_Y))
    finally:
        fmu.terminate()
        fmu.freeInstance()
    ys, yp = np.array(ys), np.array(yp)
    t_grid = T0_S + DT_S * np.arange(len(u) + 1)
    rows = g.set_index("t_s").loc[t_grid]  # raises if a grid time had no exact sample
    ref = rows[["y1_pu", "y2_MJps", "y3_scaled"]].to_numpy()
    err = np.max(np.abs(ys - ref), axis=0)
    assert np.all(err <= 1e-5), err
    np.testing.assert_allclose(yp[:, 0], 5.0 * ys[:, 0], rtol=0, atol=1e-12)          # 5 MW base
    np.testing.assert_allclose(yp[:, 1], ys[:, 1], rtol=0, atol=1e-12)                # Q_r = 1 MJ/s
    np.testing.assert_allclose(yp[:, 2], 780.0 + 4.0625 * ys[:, 2], rtol=0, atol=1e-9)  # kPa


def _step_input_signal(u):
    """fmpy input table for u held over [2k, 2k+2): two rows per step, repeated time = a step event.

    fmpy interpolates linearly between rows and treats a repeated time stamp as a discontinuity
    (it stops CVode there and applies the right-hand value after the event), so these rows give the
    exact zero-order hold.
    """
    n = len(u)
    sig = np.zeros(2 * n, dtype=[("time", np.float64), ("u1", np.float64), ("u2", np.float64)])
    k = np.arange(n)
    sig["time"][0::2], sig["time"][1::2] = DT_S * k, DT_S * (k + 1)
    sig["u1"][0::2] = sig["u1"][1::2] = u[:, 0]
    sig["u2"][0::2] = sig["u2"][1::2] = u[:, 1]
    return sig


@pytest.mark.slow
def test_model_exchange_with_cvode_matches_python_plant(fmu_path):
    """ME FMU integrated by fmpy's CVode (BDF, rtol 1e-10, abstol 1e-10 from nominal 1) over the
    golden inputs vs the Python plant's outputs on the 2-s grid. Different integrators: the Python
    RK4's global error is ~2e-8 (plant docstring), CVode's at this tolerance ~1e-7 MW measured;
    bound 1e-5 in MW, MJ/s and kPa (the acceptance bound)."""
    u = golden_inputs()
    res = simulate_fmu(str(fmu_path), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
                       start_time=0.0, stop_time=DT_S * len(u), output_interval=DT_S,
                       input=_step_input_signal(u), record_events=False,
                       output=["y1_mw", "y2_mjps", "pressure_kpa"])
    np.testing.assert_allclose(res["time"], DT_S * np.arange(len(u) + 1), rtol=0, atol=1e-9)
    plant = PythonPlant()
    ref = [plant.outputs()]
    for uk in u:
        plant.step(uk, DT_S)
        ref.append(plant.outputs())
    for name in ("y1_mw", "y2_mjps", "pressure_kpa"):
        r = np.array([o[name] for o in ref])
        assert np.max(np.abs(res[name] - r)) <= 1e-5, name


def test_parameter_change_moves_the_equilibrium_exactly_as_the_python_model(md, unzipdir):
    """Q_L2 = 5.5 MJ/s set through the FMU's parameter. "Moves its equilibrium exactly as the Python
    model's does" is tested as: (a) the FMU's derivatives (ME) at the Python model's equilibrium of
    the changed model, x*(Q_L2 = 5.5), equal the Python residual there to 1e-15 and vanish to 1e-12
    (round-off of O(1) terms), while at the *nominal* equilibrium they do not (dp2/dt = −0.5/t_h2
    [1/s] — this is what makes the check fail if the parameter were ignored); (b) CS from x* with
    u* stays identical to the Python plant of the changed model (≤1e-10, same arithmetic) and at x*
    (≤1e-9 over 200 s: the mean-pressure mode is a pure integrator, so round-off can only drift
    linearly, ~1e-14 per step)."""
    P = TwoSiteParams(Q_L2=5.5)
    x_star, u_star = equilibrium(P=P)
    assert np.max(np.abs(residual(x_star, u_star, P))) <= 1e-12

    me = open_fmu(md, unzipdir, "me", kind="me", params={"Q_L2": 5.5}, x0=x_star, u0=u_star)
    try:
        me.enterContinuousTimeMode()
        dx = me_derivatives(me)
        np.testing.assert_allclose(dx, residual(x_star, u_star, P), rtol=0, atol=1e-15)
        assert np.max(np.abs(dx)) <= 1e-12
        x_nom, u_nom = equilibrium()
        me.setContinuousStates((ctypes.c_double * NX)(*map(float, x_nom)), NX)
        me.enterEventMode()
        me.setReal(VR_U, list(map(float, u_nom)))
        me.enterContinuousTimeMode()
        dx_nom = me_derivatives(me)
        t_h2 = 3800.0 * 4062.5 / 1e6
        assert dx_nom[11] == pytest.approx(-0.5 / t_h2, rel=1e-12)
    finally:
        me.terminate()
        me.freeInstance()

    cs = open_fmu(md, unzipdir, "cs", params={"Q_L2": 5.5}, x0=x_star, u0=u_star)
    try:
        x_fmu = cs_run(cs, np.tile(u_star, (100, 1)))
    finally:
        cs.terminate()
        cs.freeInstance()
    x_py = python_run(np.tile(u_star, (100, 1)), params=P, x0=x_star)
    assert np.max(np.abs(x_fmu - x_py)) <= 1e-10
    assert np.max(np.abs(x_fmu - x_star)) <= 1e-9


def test_two_instances_in_one_process_are_independent(md, unzipdir):
    """Two CS instances from the same loaded library, stepped alternately with different inputs and
    different Q_L2, each equal its own Python plant (≤1e-10, as above): no shared state in the C."""
    u_a = golden_inputs()[:200]
    P_b = TwoSiteParams(Q_L2=5.5)
    x_b, u_b = equilibrium(P=P_b)
    # same unzip directory: dlopen hands both the same loaded library (one copy of its static data)
    a = open_fmu(md, unzipdir, "a")
    b = open_fmu(md, unzipdir, "b", params={"Q_L2": 5.5}, x0=x_b)
    assert a.dll._handle == b.dll._handle
    try:
        xa, xb = [a.getReal(VR_X)], [b.getReal(VR_X)]
        for k in range(len(u_a)):
            a.setReal(VR_U, list(map(float, u_a[k])))
            b.setReal(VR_U, list(map(float, u_b)))
            a.doStep(k * DT_S, DT_S)
            b.doStep(k * DT_S, DT_S)
            xa.append(a.getReal(VR_X))
            xb.append(b.getReal(VR_X))
    finally:
        for f in (a, b):
            f.terminate()
            f.freeInstance()
    assert np.max(np.abs(np.array(xa) - python_run(u_a))) <= 1e-10
    assert np.max(np.abs(np.array(xb) - python_run(np.tile(u_b, (len(u_a), 1)), P_b, x_b))) <= 1e-10


def test_fmu_state_get_set_and_serialize_round_trip(md, unzipdir):
    """Snapshot after 100 steps; 100 more steps; restore; the same 100 steps again must give the
    bit-identical trajectory (== 0: the state is the complete simulation state). A serialized
    snapshot deserialized into a *fresh* instance continues identically too."""
    u = golden_inputs()
    fmu = open_fmu(md, unzipdir, "s1")
    fresh = open_fmu(md, unzipdir, "s2")
    try:
        cs_run(fmu, u[:100])
        state = fmu.getFMUstate()
        blob = fmu.serializeFMUstate(state)
        first = cs_run(fmu, u[100:200], t0=200.0)
        fmu.setFMUstate(state)
        assert fmu.getReal(VR_X) == list(first[0])
        again = cs_run(fmu, u[100:200], t0=200.0)
        assert np.array_equal(first, again)
        fmu.freeFMUstate(state)

        restored = fresh.deSerializeFMUstate(blob)
        fresh.setFMUstate(restored)
        fresh.freeFMUstate(restored)
        assert np.array_equal(cs_run(fresh, u[100:200], t0=200.0), first)
        with pytest.raises(FMICallException):  # a truncated blob is refused, not misread
            fresh.deSerializeFMUstate(blob[:-8])
    finally:
        for f in (fmu, fresh):
            f.terminate()
            f.freeInstance()


def test_free_and_reinstantiate(md, unzipdir):
    """fmi2FreeInstance, then fmi2Instantiate again from the same loaded library, and also after fmpy
    unloads and reloads it: each fresh instance starts from the start values and reproduces the
    first run exactly (== 0)."""
    u = golden_inputs()[:50]
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=MODEL_IDENTIFIER, instanceName="r")
    runs = []
    for _ in range(2):
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        runs.append(cs_run(fmu, u))
        fmu.terminate()
        fmu.fmi2FreeInstance(fmu.component)  # library stays loaded
    fmu.freeLibrary()
    again = open_fmu(md, unzipdir, "r2")
    runs.append(cs_run(again, u))
    again.terminate()
    again.freeInstance()
    assert np.array_equal(runs[0], runs[1]) and np.array_equal(runs[0], runs[2])
    assert np.array_equal(runs[0][0], equilibrium()[0])


def test_nan_or_inf_input_is_an_error_not_a_nan_trajectory(md, unzipdir):
    """fmi2SetReal with NaN (or Inf) returns fmi2Error, which fmpy raises as FMICallException with
    status 3; the message names the input; no value of the call is applied, so the next step continues
    the Python plant's trajectory exactly (≤1e-10)."""
    log = Log()
    fmu = open_fmu(md, unzipdir, "nan", log=log)
    u = golden_inputs()[:20]
    try:
        cs_run(fmu, u[:10])
        for bad in (math.nan, math.inf):
            with pytest.raises(FMICallException) as exc:
                fmu.setReal(VR_U, [0.45, bad])  # the valid u1 must not be applied either
            assert exc.value.status == 3
            assert fmu.getReal(VR_U) == list(map(float, u[9]))
        assert any("u2" in m and "not finite" in m for m in log.messages(3))
        x = cs_run(fmu, u[10:], t0=20.0)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert np.all(np.isfinite(x))
    assert np.max(np.abs(x[-1] - python_run(u)[-1])) <= 1e-10


def test_state_turning_non_finite_is_an_error(md, unzipdir):
    """substep_s = 1 s exceeds RK4's stability limit for the −20 1/s valve modes (h < 0.139 s): the
    perturbation grows ~5,500× per sub-step (|R(−20)| of RK4), and through the quadratic pipe
    friction k_F·U² the steam states overflow within a few 2-s steps. fmi2DoStep must return
    fmi2Error with a message naming the non-finite states, and keep the last finite state."""
    log = Log()
    fmu = open_fmu(md, unzipdir, "blowup", log=log)
    try:
        fmu.setReal([VR_SUBSTEP], [1.0])
        x0, u0 = equilibrium()
        fmu.setReal(VR_U, [float(u0[0]) + 0.05, float(u0[1])])
        with pytest.raises(FMICallException) as exc:
            for k in range(200):
                fmu.doStep(k * DT_S, DT_S)
        assert exc.value.status == 3
        assert np.all(np.isfinite(fmu.getReal(VR_X)))
    finally:
        fmu.terminate()
        fmu.freeInstance()
    errors = [m for m in log.messages(3) if "non-finite" in m]
    assert errors and any(n in errors[0].split(": ")[-1].split(", ") for n in STATE_NAMES), log.records


def test_after_a_failed_step_the_instance_refuses_to_step_on(md, unzipdir):
    """FMI 2.0: after fmi2DoStep returned fmi2Error only terminate/reset/free or a restored state may
    follow. The blow-up of the previous test, then one more doStep: refused (fmi2Error) with a
    message about the instance's state; restoring a snapshot taken before makes it usable again."""
    log = Log()
    fmu = open_fmu(md, unzipdir, "after_error", log=log)
    try:
        good = fmu.getFMUstate()
        fmu.setReal([VR_SUBSTEP], [1.0])
        x0, u0 = equilibrium()
        fmu.setReal(VR_U, [float(u0[0]) + 0.05, float(u0[1])])
        k = 0
        with pytest.raises(FMICallException):
            for k in range(200):
                fmu.doStep(k * DT_S, DT_S)
        with pytest.raises(FMICallException):
            fmu.doStep((k + 1) * DT_S, DT_S)
        assert any("not allowed" in m for m in log.messages(3)), log.records
        fmu.setFMUstate(good)
        fmu.doStep(0.0, DT_S)
        assert np.all(np.isfinite(fmu.getReal(VR_X)))
        fmu.freeFMUstate(good)
    finally:
        fmu.terminate()
        fmu.freeInstance()


def test_a_sub_step_too_small_is_an_error_naming_it(md, unzipdir):
    """substep_s = 1e-300 would take 2e300 sub-steps (an integer overflow, i.e. one giant RK4 step,
    without a bound): fmi2DoStep refuses with a message naming substep_s, like the Python plant."""
    log = Log()
    fmu = open_fmu(md, unzipdir, "tiny", log=log)
    try:
        fmu.setReal([VR_SUBSTEP], [1e-300])
        with pytest.raises(FMICallException):
            fmu.doStep(0.0, DT_S)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert any("substep_s" in m and "sub-steps" in m for m in log.messages(3)), log.records
    with pytest.raises(ValueError, match="substep_s"):
        PythonPlant(substep_s=1e-300).step((0.5, 0.4), DT_S)


def test_a_tampered_serialized_state_is_refused(md, unzipdir):
    """A blob of the right size whose contents this FMU would misread (a NaN state, a negative
    parameter) is refused by fmi2DeSerializeFMUstate instead of being trusted."""
    import struct
    fmu = open_fmu(md, unzipdir, "tamper")
    try:
        blob = bytes(fmu.serializeFMUstate(fmu.getFMUstate()))
        # layout: 16-byte header (magic, count), then doubles: time, x[13], u[2], p[…], …
        def with_double(index: int, value: float) -> bytes:
            at = 16 + 8 * index
            return blob[:at] + struct.pack("<d", value) + blob[at + 8:]
        with pytest.raises(FMICallException):
            fmu.deSerializeFMUstate(with_double(1 + 3, float("nan")))        # x[3]
        with pytest.raises(FMICallException):
            fmu.deSerializeFMUstate(with_double(1 + 13 + 2 + numeric_names().index("Q_L2"), -1.0))
        fmu.deSerializeFMUstate(blob)  # the untouched blob is still accepted
    finally:
        fmu.terminate()
        fmu.freeInstance()


def test_input_outside_range_is_logged_as_warning_and_applied(md, unzipdir):
    """u1 = 1.2 > max = 1: fmi2SetReal returns fmi2Warning (fmpy does not raise), the logger (debug
    logging on) gets a warning naming u1, and the value is applied: the step equals the Python plant's with u1 = 1.2
    (≤1e-10). Invalid parameters are refused: Q_L2 = −1 (must be > 0) is fmi2Error."""
    log = Log()
    fmu = open_fmu(md, unzipdir, "range", log=log, logging_on=True)
    u = np.array([[1.2, 0.4]] * 3)
    try:
        x = cs_run(fmu, u)
        assert fmu.getReal(VR_U) == [1.2, 0.4]
        with pytest.raises(FMICallException):
            fmu.setReal([VR_P["Q_L2"]], [-1.0])
        assert fmu.getReal([VR_P["Q_L2"]]) == [5.0]
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert any("u1" in m and "outside" in m for m in log.messages(1))
    assert np.max(np.abs(x - python_run(u))) <= 1e-10


def test_directional_derivative_matches_finite_differences(md, unzipdir):
    """ME fmi2GetDirectionalDerivative d(der(x))/dx·e_j and d(der(x))/du·e_j at a perturbed state vs
    central differences of the Python rhs (step 1e-6: truncation ~1e-12·|f'''|, round-off
    ~1e-16/1e-6 · |f| ≈ 1e-9 for the largest terms; bound 1e-6 relative to the column norm)."""
    x0, u0 = equilibrium()
    x = x0 + 0.01 * np.sin(np.arange(NX) + 1.0)
    p = np.array(TwoSiteParams().vector())
    f = rhs_function()
    me = open_fmu(md, unzipdir, "jac", kind="me", x0=x, u0=u0)
    try:
        der_vrs = list(range(_L["DER0"], _L["DER0"] + NX))
        for j, vr in enumerate(VR_X + VR_U):
            col = np.array(me.getDirectionalDerivative(der_vrs, [vr], [1.0]))
            e = np.zeros(NX + 2)
            e[j] = 1e-6
            fp = np.asarray(f(x + e[:NX], u0 + e[NX:], p)).ravel()
            fm = np.asarray(f(x - e[:NX], u0 - e[NX:], p)).ravel()
            fd = (fp - fm) / 2e-6
            assert np.max(np.abs(col - fd)) <= 1e-6 * max(1.0, np.max(np.abs(fd))), (j, col, fd)
    finally:
        me.terminate()
        me.freeInstance()


# -- conformance: each call in the state the FMI 2.0.x standard names ------------------------------


def test_do_step_past_the_stop_time_is_an_error(md, unzipdir):
    """FMI 2.0 §4.2.2: with a stop time given to fmi2SetupExperiment, a doStep ending after it returns
    fmi2Error. Steps up to t_stop = 10 s (reached as 4·2 + 2) are fine; the step 10 → 12 s is
    refused with a message naming the stop time, and the state is that of t = 10 s."""
    log = Log()
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=MODEL_IDENTIFIER,
                    instanceName="stop")
    fmu.instantiate(callbacks=log.callbacks)
    fmu.setupExperiment(startTime=0.0, stopTime=10.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    try:
        u = golden_inputs()[:5]
        x = cs_run(fmu, u)
        with pytest.raises(FMICallException) as exc:
            fmu.doStep(10.0, DT_S)
        assert exc.value.status == 3
        assert fmu.getReal(VR_X) == list(x[-1])
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert any("stop time" in m for m in log.messages(3)), log.records
    assert np.max(np.abs(x[-1] - python_run(u)[-1])) <= 1e-10


def test_model_exchange_state_can_be_set_in_continuous_time_mode(md, unzipdir):
    """FMI 2.0.1: fmi2SetReal on a continuous state is allowed in continuous-time mode. Setting
    V1 (value reference 0) moves fmi2GetContinuousStates and the derivatives to those of the Python
    rhs at the new state; in co-simulation the same call after initialization stays refused."""
    x0, u0 = equilibrium()
    me = open_fmu(md, unzipdir, "me_set", kind="me")
    try:
        me.enterContinuousTimeMode()
        me.setReal([VR_X[3]], [float(x0[3]) + 0.02])
        buf = (ctypes.c_double * NX)()
        me.getContinuousStates(buf, NX)
        x = x0.copy()
        x[3] += 0.02
        assert list(buf) == list(x)
        ref = np.asarray(rhs_function()(x, u0, TwoSiteParams().vector())).ravel()
        assert np.max(np.abs(me_derivatives(me) - ref)) <= 1e-12
    finally:
        me.terminate()
        me.freeInstance()
    cs = open_fmu(md, unzipdir, "cs_set")
    try:
        with pytest.raises(FMICallException):
            cs.setReal([VR_X[3]], [0.5])
    finally:
        cs.terminate()
        cs.freeInstance()


def test_no_warning_reaches_the_logger_with_debug_logging_off(md, unzipdir):
    """FMI 2.0 §2.1.5: with debug logging off (at instantiation, or switched off later) only errors
    are logged. u1 = 1.2 is out of range (fmi2Warning): no warning record while logging is off, one
    when the logStatusWarning category is switched on; errors are logged in every case."""
    log = Log()
    fmu = open_fmu(md, unzipdir, "quiet", log=log, logging_on=False)
    try:
        fmu.setReal(VR_U, [1.2, 0.4])
        assert log.messages(1) == []
        fmu.setDebugLogging(True, [])
        fmu.setReal(VR_U, [1.21, 0.4])
        assert len(log.messages(1)) == 1
        fmu.setDebugLogging(False, [])
        fmu.setReal(VR_U, [1.22, 0.4])
        assert len(log.messages(1)) == 1
        fmu.setDebugLogging(True, ["logStatusWarning"])
        fmu.setReal(VR_U, [1.23, 0.4])
        assert len(log.messages(1)) == 2
        fmu.setDebugLogging(False, ["logStatusWarning"])
        fmu.setReal(VR_U, [1.24, 0.4])
        assert len(log.messages(1)) == 2
        with pytest.raises(FMICallException):
            fmu.setReal(VR_U, [math.nan, 0.4])
        assert any("not finite" in m for m in log.messages(3))
    finally:
        fmu.terminate()
        fmu.freeInstance()


def test_derivatives_and_directional_derivatives_after_terminate(md, unzipdir):
    """FMI 2.0 model-exchange state machine: fmi2GetDerivatives and fmi2GetDirectionalDerivative are
    allowed in the terminated state and give the values of the last state."""
    x0, u0 = equilibrium()
    x = x0 + 0.01 * np.cos(np.arange(NX))
    me = open_fmu(md, unzipdir, "term", kind="me", x0=x, u0=u0)
    der_vrs = list(range(_L["DER0"], _L["DER0"] + NX))
    try:
        before = me_derivatives(me)
        jac_before = me.getDirectionalDerivative(der_vrs, [VR_U[0]], [1.0])
        me.terminate()
        assert list(me_derivatives(me)) == list(before)
        assert me.getDirectionalDerivative(der_vrs, [VR_U[0]], [1.0]) == jac_before
    finally:
        me.freeInstance()
    ref = np.asarray(rhs_function()(x, u0, TwoSiteParams().vector())).ravel()
    assert np.max(np.abs(before - ref)) <= 1e-12


def test_fmu_state_can_be_got_in_the_error_state(md, unzipdir):
    """FMI 2.0: fmi2GetFMUstate is allowed in the error state (to inspect or keep what the failed
    instance holds). After the blow-up (substep_s = 1 s) the state is got, serialized, and restored
    into a fresh instance, whose states are the last finite ones."""
    fmu = open_fmu(md, unzipdir, "err_state")
    fresh = open_fmu(md, unzipdir, "err_fresh")
    try:
        fmu.setReal([VR_SUBSTEP], [1.0])
        x0, u0 = equilibrium()
        fmu.setReal(VR_U, [float(u0[0]) + 0.05, float(u0[1])])
        with pytest.raises(FMICallException):
            for k in range(200):
                fmu.doStep(k * DT_S, DT_S)
        last = fmu.getReal(VR_X)
        st = fmu.getFMUstate()
        blob = fmu.serializeFMUstate(st)
        fmu.freeFMUstate(st)
        st2 = fresh.deSerializeFMUstate(blob)
        fresh.setFMUstate(st2)
        fresh.freeFMUstate(st2)
        assert fresh.getReal(VR_X) == last and np.all(np.isfinite(last))
    finally:
        for f in (fmu, fresh):
            f.terminate()
            f.freeInstance()


@pytest.mark.skipif(shutil.which("cmake") is None, reason="fmpy compile needs cmake")
def test_fmpy_compile_rebuilds_the_binary_from_the_sources(fmu_path, tmp_path, md):
    """`fmpy compile` (fmpy.build.build_platform_binary, CMake) rebuilds the binary from sources/ alone
    (the shipped one deleted first); the rebuilt FMU reproduces the Python plant (≤1e-10)."""
    from fmpy.build import build_platform_binary
    d = tmp_path / "x"
    extract(str(fmu_path), unzipdir=str(d))
    shutil.rmtree(d / "binaries")
    (tmp_path / "cmake").mkdir()
    # an explicit build_dir: with None, fmpy leaves its own TemporaryDirectory to the garbage collector
    build_platform_binary(unzipdir=d, build_dir=tmp_path / "cmake")
    assert (d / "binaries" / "linux64" / "TwoSiteDHC.so").is_file()
    u = golden_inputs()[:100]
    fmu = open_fmu(md, str(d), "rebuilt")
    try:
        x = cs_run(fmu, u)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert np.max(np.abs(x - python_run(u))) <= 1e-10


def test_build_is_skipped_when_fresh_and_redone_when_stale(tmp_path, monkeypatch):
    """build_fmu rebuilds only when needed: a second call leaves the archive untouched; an FMU older
    than the model sources, or one whose GUID is not that of the sources generated now, is stale and
    rebuilt. ensure_fmu without any C compiler warns and returns None (the Python-plant fallback)."""
    path = fb.build_fmu(tmp_path / "T.fmu", spec=twosite_spec())
    stamp = path.stat().st_mtime_ns
    assert fb.stale_reason(path, spec=twosite_spec()) is None
    assert fb.build_fmu(path, spec=twosite_spec()).stat().st_mtime_ns == stamp

    os.utime(path, (0, 0))
    assert "older than" in fb.stale_reason(path, spec=twosite_spec())
    fb.build_fmu(path, spec=twosite_spec())
    assert fb.stale_reason(path, spec=twosite_spec()) is None

    # same archive, other GUID: as if built from another model
    other = tmp_path / "other.fmu"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(other, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                guid = read_model_description(str(path)).guid
                data = data.replace(guid.encode(), b"{11111111-2222-3333-4444-555555555555}")
            zout.writestr(item, data)
    assert "different model" in fb.stale_reason(other, spec=twosite_spec())

    missing = tmp_path / "missing.fmu"
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.setenv("CC", "")
    assert fb.find_compiler() is None
    with pytest.warns(RuntimeWarning, match="no C compiler found: falling back to the Python plant"):
        assert fb.ensure_fmu(twosite_spec(), missing) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert fb.ensure_fmu(twosite_spec(), path) == path  # up to date: usable without a compiler
    assert not missing.exists()


def test_guid_is_deterministic_and_tracks_content():
    """Two generations give the same GUID (the build is reproducible); changing any one generated
    file changes it (it is a content hash)."""
    g1, files = fb.generate_sources(twosite_spec())
    g2, _ = fb.generate_sources(twosite_spec())
    assert g1 == g2
    assert files["modelDescription.xml"].decode().count(g1) == 1
    base = {k: v.replace(g1.encode(), fb._GUID_PLACEHOLDER.encode()) for k, v in files.items()}
    assert fb._guid_of(base) == g1
    changed = dict(base, **{"sources/model_functions.c": base["sources/model_functions.c"] + b"\n"})
    assert fb._guid_of(changed) != g1


def test_fmu_info_lists_the_interface(fmu_path, capsys):
    """fmu_info (and `python -m districtfr.fmus.build info`) shows every variable with causality, unit and start,
    and the capabilities."""
    text = fb.fmu_info(fmu_path)
    for n in list(STATE_NAMES) + ["u1", "u2", "y1_mw", "y2_mjps", "pressure_kpa", "substep_s"] + list(numeric_names()):
        assert f"\n    {n} " in text, n
    assert "canGetAndSetFMUstate" in text and "canSerializeFMUstate" in text
    assert "ModelExchange: modelIdentifier=TwoSiteDHC" in text
    assert "kPa" in text and "MJ/s" in text
    assert fb.main(["info", str(fmu_path)]) == 0
    assert "y1_mw" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("nm") is None, reason="needs nm (binutils)")
def test_only_fmi_functions_are_exported(unzipdir):
    """The shared library's dynamic symbol table holds the FMI 2.0 API and nothing else (CasADi's
    generated functions are hidden), so two FMUs of this generator cannot clash in one process."""
    import subprocess
    so = Path(unzipdir) / fb._platform_binary(MODEL_IDENTIFIER)
    out = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True,
                         check=True).stdout
    names = {ln.split()[-1] for ln in out.splitlines() if ln.strip()}
    header = (fb._fmpy_c_code_dir() / "fmi2Functions.h").read_text()
    import re
    api = set(re.findall(r"FMI2_Export\s+fmi2\w+TYPE\s+(fmi2\w+);", header))
    assert len(api) == 44 and names == api, sorted(names ^ api)
