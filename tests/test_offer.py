"""The offer check: the controller's power reference is capped at what the district can hold in
steady state with its rotor angles within ``signal.cap_at_angle_deg``, so that a request beyond the
district's capacity is not chased into a pole slip."""
from __future__ import annotations

import math

import pytest

from districtfr.cosim.runs import run_scenario
from districtfr.cosim.scenario import load_scenario
from districtfr.models.twosite.params import TwoSiteParams
from districtfr.models.twosite.plant import PLANT


def test_the_deliverable_power_is_the_steady_state_of_both_generators_at_the_angle_limit():
    P = TwoSiteParams()
    # 30°: both generators at 30°, no tie flow, each well below its turbine's full power
    lo, hi = PLANT.deliverable_power_mw(P, math.radians(30))
    assert lo == 0.0 and hi == pytest.approx(2 * math.sin(math.radians(30)) * P.base_mw, rel=1e-6)
    # larger angles deliver more, until generator 2's turbine (k_e2 = 0.6 p.u.) binds
    his = [PLANT.deliverable_power_mw(P, math.radians(d))[1] for d in (45, 60, 75, 90)]
    assert all(b > a for a, b in zip(his, his[1:])) and his[-1] < (1.0 + 1.0) * P.base_mw
    assert his[-1] <= (P.k_e1 + P.k_e2) * P.base_mw
    # a weaker tie to the bus delivers less at the same angle
    assert PLANT.deliverable_power_mw(TwoSiteParams(B10=0.6), math.radians(60))[1] < his[1]


@pytest.mark.slow
def test_a_request_beyond_capacity_is_capped_and_the_generators_stay_in_step(tmp_path):
    """The Fig. 6 controller asked for 5 ± 4.5 MW (1.5× the capacity the capability study finds):
    with the cap at 90° (the static limit) generator 1 slips within 200 s and the run ends on the
    safe law; with the default 60° the reference stops at 7.93 MW, the run completes, every site
    inside the band, and the note names the cap."""
    out = {}
    for cap in (90.0, 60.0):
        sc = load_scenario("fig6", ["run.duration_s=600", "plant.kind=python", "signal.amplitude_mw=4.5",
                                    f"signal.cap_at_angle_deg={cap}"])
        res = run_scenario(sc, run_dir=tmp_path / f"cap{cap:g}", figures=False)
        out[cap] = res
    assert out[90.0].status.startswith("tripped") and "loss of synchronism" in out[90.0].status
    res = out[60.0]
    assert res.status == "complete"
    tr = res.trajectory()
    assert tr["y1_ref_mw"].max() == pytest.approx(PLANT.deliverable_power_mw(TwoSiteParams(), math.radians(60))[1])
    assert tr[["delta1", "delta2"]].abs().to_numpy().max() < math.pi / 2
    assert res.metrics["site_pressure_max_excursion_kpa"] < 1.0
    note = next(w for w in res.metadata["warnings"] if w.startswith("offer beyond"))
    assert "7.93 MW" in note and "capped" in note
