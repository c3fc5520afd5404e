"""[model] / [plant.params] / [sensors] / [disturbances]: parsing, errors with dotted paths,
recording, and bit-identical runs from one seed."""
from __future__ import annotations

import numpy as np
import pytest

from districtfr.cosim.loop.sensors import ParamEvent, PlantEvents, SensorModel, SignalNoise
from districtfr.cosim.runs import run_scenario
from districtfr.cosim.scenario import ScenarioError, load_scenario, resolve

BASE = """
[plant]
kind = "python"
[run]
duration_s = 40.0
t_start_s = -20.0
[controller]
type = "ltv_mpc"
estimator = "ekf"
"""


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_truth_and_model_are_separate_and_recorded(tmp_path):
    sc = load_scenario(_write(tmp_path, BASE + """
[plant.params]
Q_L2 = 5.5
[model]
k_e1 = 1.4
[sensors]
seed = 3
[sensors.p1_kpa]
std = 1.0
[[disturbances.events]]
param = "Q_L1"
t_s = 10.0
scale = 1.1
"""))
    assert sc.plant_params().Q_L2 == 5.5 and sc.model_params().Q_L2 == 5.0
    assert sc.model_params().k_e1 == 1.4 and sc.plant_params().k_e1 == 1.5
    r = resolve(sc)
    assert r["model"]["k_e1"] == 1.4 and r["plant"]["params"]["Q_L2"] == 5.5
    assert r["sensors"]["seed"] == 3 and r["sensors"]["p1_kpa"]["std"] == 1.0
    assert r["disturbances"]["events"][0]["scale"] == 1.1


def test_bad_keys_in_model_sensors_disturbances_are_listed_with_dotted_paths(tmp_path):
    with pytest.raises(ScenarioError) as e:
        load_scenario(_write(tmp_path, BASE + """
[model]
Q_L9 = 1.0
k_e1 = "high"
[sensors]
seed = -1
[sensors.p9_kpa]
std = 1.0
[sensors.p1_kpa]
sigma = 1.0
std = -2.0
[disturbances]
extra = 1
[[disturbances.events]]
param = "Q_L7"
t_s = 10.0
value = 1.0
delta = 2.0
when = 3
[[disturbances.profiles]]
param = "Q_L1"
file = "missing.csv"
column = "q"
"""))
    got = {p.split(":")[0] for p in e.value.problems}
    assert {"model.Q_L9", "model.k_e1", "sensors.seed", "sensors.p9_kpa", "sensors.p1_kpa.sigma",
            "sensors.p1_kpa.std", "disturbances.extra", "disturbances.events[0].param",
            "disturbances.events[0]", "disturbances.events[0].when",
            "disturbances.profiles[0].file"} <= got, got


def test_sensor_noise_and_events():
    sm = SensorModel({"p1_kpa": SignalNoise(std=1.0, quantum=0.5), "pe1_mw": SignalNoise(rel_std=0.01)}, seed=4)
    reading = {"p1_kpa": 780.0, "pe1_mw": 3.0, "u1": 0.5}
    a, b = sm.read(dict(reading), 7), sm.read(dict(reading), 7)
    assert a == b and a["u1"] == 0.5 and a["p1_kpa"] % 0.5 == 0 and a["p1_kpa"] != 780.0
    assert sm.read({"p1_kpa": 780.0}, 8) != a["p1_kpa"]
    draws = np.array([sm.read({"p1_kpa": 0.0, "pe1_mw": 3.0}, k)["pe1_mw"] for k in range(4000)])
    assert draws.std() == pytest.approx(0.03, rel=0.05) and abs(draws.mean() - 3.0) < 0.003

    class P:
        def __init__(self):
            self.calls = []

        def set_params(self, **kw):
            self.calls.append(kw)

    ev = PlantEvents({"Q_L2": 5.0}, [ParamEvent("Q_L2", 10.0, scale=1.1, ramp_s=4.0)])
    p = P()
    for k, t in enumerate([0.0, 10.0, 12.0, 14.0, 16.0]):
        ev.apply(p, k, t)
    assert [c["Q_L2"] for c in p.calls] == pytest.approx([5.0, 5.25, 5.5])


def test_same_seed_same_run_bit_for_bit(tmp_path):
    text = BASE + """
[plant.params]
Q_L2 = 5.2
[sensors]
seed = 11
[sensors.p1_kpa]
std = 1.0
[sensors.p2_kpa]
std = 1.0
[sensors.pe1_mw]
rel_std = 0.005
[[disturbances.events]]
param = "Q_L2"
t_s = 0.0
delta = 0.3
"""
    trajs = []
    for i, seed in enumerate((11, 11, 12)):
        sc = load_scenario(_write(tmp_path, text.replace("seed = 11", f"seed = {seed}"), f"s{i}.toml"))
        res = run_scenario(sc, run_dir=tmp_path / f"run{i}", figures=False)
        assert res.complete
        trajs.append(res.trajectory().drop(columns=[c for c in res.trajectory().columns
                                                    if c.endswith("time_s") or c.startswith("info_t_")
                                                    or c == "deadline_missed"]))
    assert trajs[0].equals(trajs[1])
    assert not trajs[0].equals(trajs[2])
    assert res.metadata["scenario"]["sensors"]["seed"] == 12


def test_a_told_model_takes_the_plants_changes_and_keeps_the_heat_balance(tmp_path):
    """``[disturbances] told = true``: the perfect-model reference of a run with a mid-run change.
    A +10 % heat-demand step at site 2 (0.5 MJ/s) under the full-state controller, no regulation
    (constant y1 reference). Untold, its
    nominal model keeps the nominal y2 target, so the steam network loses the step's heat and the
    mean pressure falls (by more than 2 kPa over the last 200 s, on its way to the band). Told,
    the model takes Q_L2 = 5.5 at the step, the y2 target moves to that model's equilibrium and the
    pressure holds (within 0.3 kPa over the same 200 s)."""
    from districtfr.cosim.loop.recording import load_run
    text = BASE.replace('estimator = "ekf"', 'estimator = "perfect"').replace(
        "duration_s = 40.0", "duration_s = 500.0")
    drift = {}
    for told in (False, True):
        sc = load_scenario(_write(tmp_path, text + f"""
[signal]
amplitude_mw = 0.0
[disturbances]
told = {str(told).lower()}
[[disturbances.events]]
param = "Q_L2"
t_s = 100.0
scale = 1.1
""", f"s{told}.toml"))
        assert resolve(sc)["disturbances"]["told"] is told
        res = run_scenario(sc, run_dir=tmp_path / f"run{told}", figures=False)
        traj = load_run(res.run_dir)[0]
        p = traj.set_index("t_s").pressure_kpa
        drift[told] = float(p.loc[480.0:].mean() - p.loc[280.0:300.0].mean())
    assert drift[False] < -2.0 and abs(drift[True]) < 0.3, drift
