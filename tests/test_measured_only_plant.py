"""A plant FMU that exposes only its inputs and measured outputs (``cosim fmu build --measured-only``)
runs the closed loop with the EKF, bit for bit as the full FMU (which exposes its 13 states), and the
full-state assumption is refused for it before the run."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from districtfr.cosim.loop.recording import load_run
from districtfr.cosim.prepare import prepare
from districtfr.cosim.runs import run_scenario
from districtfr.cosim.scenario import ScenarioError, load_scenario
from districtfr.cosim.studies.robustness import noise_overrides
from districtfr.models.twosite import PLANT
from tests.helpers import twosite_spec

BASE = """
[plant]
kind = "fmu"
fmu = "{fmu}"
[plant.params]
Q_L2 = 5.5
k_e1 = 1.35
[run]
duration_s = 60.0
t_start_s = -20.0
[controller]
type = "ltv_mpc"
estimator = "{estimator}"
"""


@pytest.fixture(scope="module")
def measured_fmu():
    from districtfr.fmus.build import ensure_fmu
    path = ensure_fmu(twosite_spec(measured_only=True))
    if path is None:
        pytest.skip("no C compiler to build the measured-only FMU")
    return path


def _scenario(tmp_path, fmu, estimator="ekf", name="s"):
    p = tmp_path / f"{name}.toml"
    p.write_text(BASE.format(fmu=fmu, estimator=estimator))
    # the robustness matrix's sensor noise (1 kPa on the pressures, 0.5 % on powers and flows), seeded
    return load_scenario(p, noise_overrides(seed=7) + [
        'disturbances.events=[{param="Q_L1", t_s=20.0, scale=1.1}]'])


def test_the_measured_only_fmu_describes_itself_without_state(measured_fmu):
    from districtfr.cosim.plants.fmu import FMUPlant
    from districtfr.models.twosite.sensors import SIGNAL_NAMES
    with FMUPlant(PLANT, measured_fmu) as plant:
        d = plant.description
        assert not d.exposes_state and plant.x is None
        assert d.outputs == SIGNAL_NAMES and d.units["steam_velocity_mps"] == "m/s"
        assert plant.step([0.5, 0.42], 2.0) is None
        sig = plant.measured_signals()
        assert set(sig) == set(SIGNAL_NAMES) and plant.outputs()["y1_mw"] == sig["y1_mw"]


def test_closed_loop_through_the_measured_only_fmu_equals_the_full_fmu(tmp_path, fmu_path, measured_fmu):
    """Same scenario (EKF, mismatched plant, seeded sensor noise, a heat-demand step), once through
    the FMU that exposes its 13 states and once through the one that exposes only inputs and
    measured outputs: every recorded output, reading and decision is equal (==, not close)."""
    runs = {}
    for name, fmu in (("full", fmu_path), ("measured", measured_fmu)):
        res = run_scenario(_scenario(tmp_path, fmu, name=name), run_dir=tmp_path / name, figures=False)
        assert res.status == "complete", res.status
        runs[name] = load_run(res.run_dir)[0]
    full, meas = runs["full"], runs["measured"]
    assert len(full) == len(meas) == 40
    from districtfr.models.twosite.equations import STATE_NAMES
    assert full[list(STATE_NAMES)].notna().all().all()        # the full FMU's states are recorded
    assert meas[list(STATE_NAMES)].isna().all().all()         # the measured-only one has none
    readings = [c for c in full.columns if c.startswith("meas_")]
    assert len(readings) >= 16                                  # 14 signals + u1, u2
    decisions = ["u1", "u2", "u1_cmd", "u2_cmd", "status"] + [
        c for c in full.columns if c.startswith("info_") and not c.startswith("info_t_")
        and c not in ("info_decide_time_s",) and pd.api.types.is_numeric_dtype(full[c])]
    # the plant's truth of every site beside the readings, in kPa, for the plant without state too
    compared = ["y1_mw", "y2_mjps", "pressure_kpa", "p1_kpa", "p2_kpa"] + readings + decisions
    assert set(compared) <= set(meas.columns)
    assert len(decisions) > 40 and "info_est_d_Q_L2" in decisions and "info_innov_p1_kpa" in decisions
    assert (full["meas_pressure_kpa"] - full["pressure_kpa"]).abs().max() > 0.1   # noisy readings
    assert (meas["meas_p1_kpa"] - meas["p1_kpa"]).abs().max() > 0.1
    assert meas["p1_kpa"].between(700, 860).all() and meas["p2_kpa"].between(700, 860).all()
    for c in compared:
        a, b = full[c].to_numpy(), meas[c].to_numpy()
        if a.dtype.kind == "f":
            np.testing.assert_array_equal(a, b, err_msg=c)      # NaN == NaN here, bits otherwise
        else:
            assert (a == b).all(), c
    assert (full["status"] == "OK").mean() > 0.9


def test_the_full_state_assumption_is_refused_for_a_plant_without_state(tmp_path, measured_fmu):
    with pytest.raises(ScenarioError) as exc:
        prepare(_scenario(tmp_path, measured_fmu, estimator="perfect"))
    msg = str(exc.value)
    assert 'controller.estimator = "perfect"' in msg and "exposes no state" in msg
    assert 'estimator = \\"ekf\\"' not in msg and 'controller.estimator = "ekf"' in msg


def test_the_measured_only_fmi3_fmu_reads_as_the_fmi2_one(measured_fmu, tmp_path):
    """``cosim fmu build --measured-only --fmi-version 3``: fmpy validates it, it exposes no state,
    and 30 steps of varied inputs give the same readings as the FMI 2.0 measured-only FMU (==)."""
    from fmpy.validation import validate_fmu

    from districtfr.cosim.plants.fmu import FMUPlant
    from districtfr.fmus.build import ensure_fmu
    path = ensure_fmu(twosite_spec(measured_only=True), tmp_path / "TwoSiteDHCMeasured-fmi3.fmu", fmi_version=3)
    if path is None:
        pytest.skip("no C compiler to build the measured-only FMU")
    assert validate_fmu(str(path)) == []
    rng = np.random.default_rng(3)
    with FMUPlant(PLANT, measured_fmu) as f2, FMUPlant(PLANT, path) as f3:
        assert not f3.description.exposes_state and f3.x is None
        assert f3.description.outputs == f2.description.outputs
        for _ in range(30):
            u = np.clip([0.5, 0.42] + rng.normal(0, 0.05, 2), 0, 1)
            f2.step(u, 2.0)
            f3.step(u, 2.0)
            assert f3.measured_signals() == f2.measured_signals()
