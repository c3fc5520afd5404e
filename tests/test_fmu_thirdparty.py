"""The FMU adapter against FMUs it did not make: the Modelica Reference FMUs (FMI 2.0 and 3.0, written
by the FMI project for testing importers) and variants of the plant FMU with changed declarations.

What is checked where it is meaningful for a plant adapter: every Reference FMU is read, extracted
and validated like a plant, and refused with *every* missing interface variable listed; a mapping
onto variables of the wrong quantity or without units is refused by unit; compatible units (W for
MW, Pa for kPa) are converted exactly; an invalid FMU is refused with fmpy's problems unless the
scenario allows it.
"""
from __future__ import annotations

import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from districtfr.cosim.plants.archive import safe_extract, verify_checksums
from districtfr.cosim.plants.fmu import FMUInterfaceError, FMUPlant, interface_names
from districtfr.models.twosite import PLANT
from districtfr.models.twosite.equations import STATE_NAMES

NAMES = interface_names(PLANT)
EXPECTED_UNITS, OUTPUT_NAMES, REQUIRED_NAMES = NAMES.units, NAMES.outputs, NAMES.required

REF = Path(__file__).resolve().parents[2] / "shared" / "fmus" / "reference-fmus"
REFERENCE_FMUS = sorted(REF.glob("fmi*/*.fmu")) if REF.is_dir() else []
needs_ref = pytest.mark.skipif(not REFERENCE_FMUS, reason=f"Reference FMUs not found in {REF}")


def _variant(src: Path, dst: Path, edit) -> Path:
    """``src`` with its modelDescription.xml passed through ``edit`` (everything else unchanged)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if item.filename == "modelDescription.xml":
                data = edit(data.decode()).encode()
            zout.writestr(item, data)
    return dst


@needs_ref
@pytest.mark.parametrize("path", REFERENCE_FMUS, ids=lambda p: f"{p.parent.name}-{p.stem}")
def test_a_reference_fmu_is_refused_with_every_missing_variable_listed(path, tmp_path):
    """Each Reference FMU (2.0 and 3.0) extracts within the limits, has no recorded hashes (nothing
    to verify), and as a plant is refused naming all 5 required interface variables it lacks (2
    inputs, 3 outputs; it declares none of the 13 states as outputs, so it would be a plant exposing
    no state, which is allowed) in one error, together with whatever fmpy's validation reports (fmpy
    0.3.32 finds two problems in the FMI 2.0 Feedthrough: dependencies and dependenciesKind of
    different lengths; none in the others)."""
    from fmpy.validation import validate_fmu
    assert verify_checksums(safe_extract(path, tmp_path / "x")) == []
    with pytest.raises(FMUInterfaceError) as exc:
        FMUPlant(PLANT, path)
    text = str(exc.value)
    for p in validate_fmu(str(path)):
        assert f"fmpy validation: {p}" in text
    missing = [n for n in REQUIRED_NAMES if re.search(rf"\b{re.escape(n)}: missing", text)]
    assert missing == list(REQUIRED_NAMES) == ["u1", "u2", "y1_mw", "y2_mjps", "pressure_kpa"], text
    assert "state" not in text.replace("FMU state", ""), text


@needs_ref
@pytest.mark.parametrize("version", ["fmi2", "fmi3"])
def test_mapping_every_output_onto_one_unitless_variable_is_refused_by_unit(version):
    """Feedthrough mapped completely (inputs onto its continuous input and a parameter, every output
    and state onto its one unitless continuous output): before unit checks this ran to completion.
    Now the three outputs are refused for their units (MW, MJ/s, kPa needed), the input mapped onto
    a parameter for its causality; the dimensionless states pass the unit check. (Loaded with
    allow_invalid: fmpy's validation objects to the FMI 2.0 Feedthrough's dependency lists.)"""
    path = REF / version / "Feedthrough.fmu"
    out = "Float64_continuous_output"
    vmap = {"u1": "Float64_continuous_input", "u2": "Float64_tunable_parameter",
            **{n: out for n in OUTPUT_NAMES + tuple(STATE_NAMES)}}
    with pytest.raises(FMUInterfaceError) as exc:
        FMUPlant(PLANT, path, variable_map=vmap, allow_invalid=True)
    problems = exc.value.problems
    for n in OUTPUT_NAMES:
        assert any(p.startswith(f"output {n}") and f"need {EXPECTED_UNITS[n]}" in p for p in problems), problems
    assert any(p.startswith("input u2") and "causality" in p for p in problems)
    assert len(problems) == 4, problems


@needs_ref
def test_an_output_of_another_quantity_is_refused(tmp_path):
    """BouncingBall's height h is in m (declared type Position): mapped onto y1_mw [MW] it is
    refused as a different quantity, not converted."""
    path = REF / "fmi2" / "BouncingBall.fmu"
    with pytest.raises(FMUInterfaceError) as exc:
        FMUPlant(PLANT, path, variable_map={"y1_mw": "h", "pressure_kpa": "v"})
    text = str(exc.value)
    assert "output y1_mw (mapped to 'h'): unit 'm' is not compatible with MW" in text
    assert "output pressure_kpa (mapped to 'v'): unit 'm/s' is not compatible with kPa" in text


def _with_units(fmu_path, tmp_path, **units):
    """The plant FMU with the declared unit of some variables replaced (their values unchanged)."""
    defs = {"W": '<Unit name="W">\n      <BaseUnit kg="1" m="2" s="-3"/>\n    </Unit>',
            "Pa": '<Unit name="Pa">\n      <BaseUnit kg="1" m="-1" s="-2"/>\n    </Unit>'}

    def edit(xml: str) -> str:
        for name, unit in units.items():
            xml, n = re.subn(rf'(name="{name}"[^>]*>\s*<Real unit=")[^"]*"', rf'\g<1>{unit}"', xml)
            assert n == 1, name
        extra = "\n    ".join(d for u, d in defs.items() if u in units.values())
        return xml.replace("<UnitDefinitions>", "<UnitDefinitions>\n    " + extra, 1)
    return _variant(fmu_path, tmp_path / "Units.fmu", edit)


def test_compatible_units_are_converted(fmu_path, tmp_path):
    """The same binary declaring y1 in W and the pressure in Pa: the adapter reads the values as
    W and Pa and converts (× 1e-6, × 1e-3), so its MW and kPa are the original numbers scaled,
    exactly as declared; the dimensionless states and inputs are untouched."""
    conv = _with_units(fmu_path, tmp_path, y1_mw="W", pressure_kpa="Pa")
    with FMUPlant(PLANT, fmu_path) as ref, FMUPlant(PLANT, conv) as p:
        assert p.interface.output_scales == (1e-6, 1.0, 1e-3)
        x_ref, x = ref.step([0.6, 0.45], 2.0), p.step([0.6, 0.45], 2.0)
        np.testing.assert_array_equal(x, x_ref)
        o_ref, o = ref.outputs(), p.outputs()
    assert o["y1_mw"] == o_ref["y1_mw"] * 1e-6 and o["pressure_kpa"] == o_ref["pressure_kpa"] * 1e-3
    assert o["y2_mjps"] == o_ref["y2_mjps"]


def test_an_incompatible_unit_on_the_plant_fmu_is_refused(fmu_path, tmp_path):
    bad = _with_units(fmu_path, tmp_path, y2_mjps="kPa", u1="MW")
    with pytest.raises(FMUInterfaceError) as exc:
        FMUPlant(PLANT, bad)
    text = str(exc.value)
    assert "output y2_mjps: unit 'kPa' is not compatible with MJ/s" in text
    assert "input u1: unit 'MW' is not compatible with 1" in text


def test_an_invalid_fmu_is_refused_unless_allowed(fmu_path, tmp_path, capsys):
    """A model description whose unit MW is used but not defined: fmpy's validation reports it and
    the plant is refused with that problem and the way out; plant.allow_invalid_fmu = true loads it
    (the unit is still known by name) and keeps the problems on the plant; the scenario key works."""
    from districtfr.core.paths import REPO
    from districtfr.cosim.cli.main import main
    bad = _variant(fmu_path, tmp_path / "Invalid.fmu",
                   lambda x: re.sub(r'\s*<Unit name="MW">\s*<BaseUnit[^>]*/>\s*</Unit>', "", x))
    with pytest.raises(FMUInterfaceError) as exc:
        FMUPlant(PLANT, bad)
    assert 'The unit "MW" of variable "y1_mw"' in str(exc.value) and "allow_invalid_fmu" in str(exc.value)
    with FMUPlant(PLANT, bad, allow_invalid=True) as p:
        assert p.validation_problems and p.step([0.6, 0.45], 2.0).shape == (13,)
    scen = str(REPO / "scenarios" / "open_loop.toml")
    common = ["--set", f"plant.fmu={bad}", "--set", "run.duration_s=10", "--quiet", "--no-figures"]
    assert main(["run", scen, *common, "--out", str(tmp_path / "r1")]) == 2
    assert "fmpy validation" in capsys.readouterr().err
    assert main(["run", scen, *common, "--set", "plant.allow_invalid_fmu=true",
                 "--out", str(tmp_path / "r2")]) == 0


#: checks that could not run on this machine, reported by tests/conftest.py after the summary
NOT_RUN: list[str] = []


def _ecospy():
    try:
        import ecospy
        return ecospy
    except (ImportError, OSError) as exc:  # OSError: its native library needs the TBB runtime
        why = f"ecospy (libecos, an independent FMI importer) not usable here: {exc}"
        NOT_RUN.append(why + " — on Debian: apt-get install libtbb12")   # said again after the summary
        pytest.skip(why)


def test_an_independent_importer_reproduces_the_golden_run_with_both_fmus(fmu_path, fmu3_path):
    """libecos (C++, through ecospy; its FMI layer is fmi4c, not fmpy) runs our FMI 2.0 and FMI 3.0
    plant FMUs on the authors' golden inputs: outputs at the 1,291 grid points within 1e-5 of the
    Simulink run. libecos starts the run at t = 0; the model is time-invariant, so the inputs of
    the golden run's t = −180 s + 2k s are applied at 2k s."""
    ecospy = _ecospy()
    from tests.golden import DT_S, T0_S, golden, golden_inputs
    u = golden_inputs()
    t_grid = T0_S + DT_S * np.arange(len(u) + 1)
    ref = golden().set_index("t_s").loc[t_grid][["y1_pu", "y2_MJps", "y3_scaled"]].to_numpy()
    names = ("plant::y1_mw", "plant::y2_mjps", "plant::pressure_kpa")
    for path in (fmu_path, fmu3_path):
        structure = ecospy.EcosSimulationStructure()
        structure.add_model("plant", str(path))
        with ecospy.EcosSimulation(structure=structure, step_size=DT_S) as sim:
            sim.init(start_time=0)
            ys = [[sim.get_real(n) for n in names]]
            for uk in u:
                sim.set_real("plant::u1", float(uk[0]))
                sim.set_real("plant::u2", float(uk[1]))
                sim.step()
                ys.append([sim.get_real(n) for n in names])
            assert sim.get_time() == pytest.approx(DT_S * len(u))
        ys = np.array(ys)
        got = np.column_stack([ys[:, 0] / 5.0, ys[:, 1], (ys[:, 2] - 780.0) / 4.0625])
        err = np.max(np.abs(got - ref), axis=0)
        assert np.all(err <= 1e-5), (path.name, err)


def _bouncing_ball(version: str):
    import ctypes

    from districtfr.cosim.plants.fmi import FMUInstance
    inst = FMUInstance.open(REF / version / "BouncingBall.fmu", instance_name=f"bb-{version}")
    vr = {v.name: v.valueReference for v in inst.model_description.modelVariables}
    vrs, buf = (ctypes.c_uint * 2)(vr["h"], vr["v"]), (ctypes.c_double * 2)()

    def read():
        inst.get_real(vrs, buf)
        return list(buf)
    return inst, read


@needs_ref
@pytest.mark.parametrize("version", ["fmi2", "fmi3"])
def test_reference_fmu_state_is_saved_and_restored_through_the_adapter(version):
    """The adapter's FMI layer (FMUInstance, under FMUPlant) on the Reference BouncingBall: a state
    serialized at t = 0.5 s and restored (in the same instance after stepping on, and in a second
    instance) continues exactly as the original run did, across a bounce."""
    inst, read = _bouncing_ball(version)
    other, read_other = _bouncing_ball(version)
    try:
        inst.start(0.0)
        for k in range(5):
            inst.do_step(k * 0.1, 0.1)
        blob = inst.get_state()
        assert blob
        original = []
        for k in range(5, 15):
            inst.do_step(k * 0.1, 0.1)
            original.append(read())
        assert min(h for h, _ in original) < 0.2 and any(v > 0 for _, v in original)  # it bounced
        inst.set_state(blob)
        again = []
        for k in range(5, 15):
            inst.do_step(k * 0.1, 0.1)
            again.append(read())
        assert again == original
        other.start(0.0)
        other.set_state(blob)
        elsewhere = []
        for k in range(5, 15):
            other.do_step(k * 0.1, 0.1)
            elsewhere.append(read_other())
        assert elsewhere == original
    finally:
        inst.close()
        other.close()


@needs_ref
@pytest.mark.parametrize("version", ["fmi2", "fmi3"])
def test_reference_fmu_errors_reach_the_adapter_with_the_fmus_own_message(version):
    """A step past the stop time and an unknown value reference are errors of the Reference FMU:
    the adapter raises FMUStepError carrying the message the FMU logged during that call (through
    fmpy's FMI 2.0 logger proxy or the FMI 3.0 callback); from the error state a saved state is
    restored and the run goes on."""
    import ctypes

    from districtfr.cosim.plants.fmu import FMUStepError
    inst, read = _bouncing_ball(version)
    try:
        inst.start(0.0, stop_s=1.0)
        blob = inst.get_state()
        for k in range(10):
            inst.do_step(k * 0.1, 0.1)
        with pytest.raises(FMUStepError, match="stop time is 1") as exc:
            inst.do_step(1.0, 0.1)
        assert f"{version}DoStep at t=1 s failed" in str(exc.value)
        inst.set_state(blob)  # allowed in the error state
        assert read()[0] == 1.0  # h(0) = 1 m
        inst.do_step(0.0, 0.1)
        with pytest.raises(FMUStepError, match="Unexpected value reference: 9999") as exc:
            inst.set_real((ctypes.c_uint * 1)(9999), (ctypes.c_double * 1)(1.0), "a value")
        assert "stop time" not in str(exc.value)  # only what the FMU said during this call
    finally:
        inst.close()
