"""The settings schema: one declaration per key, validated in one pass, and the docs generated from it.

Oracles: hand-written tables with known problems (their dotted paths are known in advance), the
documented key tables parsed back out of the module docstrings, and the keyword-argument
constructor of the LTV-MPC (the settings path must build the same controller).
"""
from __future__ import annotations

import importlib
import math
import re
import tomllib

import numpy as np
import pytest

import districtfr.controllers.ltv_mpc
import districtfr.cosim.scenario
from districtfr.controllers import registry
from districtfr.controllers.ltv_mpc import LTVMPC, LTVMPCSettings
from districtfr.core.contract import Constraints, ControllerContext
from districtfr.core.schema import REQUIRED, Field, Section, parse_settings
from districtfr.cosim.scenario import SCENARIO_SCHEMA, ScenarioError, parse_scenario
from districtfr.models.twosite.params import TwoSiteParams


def documented_keys(doc: str) -> list[str]:
    """The first column of the key table (header ``key  kind  unit  default  meaning``) of a docstring."""
    table = re.search(r"^key +kind +unit +default +meaning\n=[= ]+\n(.*?)\n=[= ]+$", doc, flags=re.M | re.S)
    assert table, "no key table in the docstring"
    return re.findall(r"^``([^`]+)``\s", table.group(1), flags=re.M)


# ---- fields and sections ---------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, True, "1.0", None, [1.0]])
def test_a_number_field_rejects_non_finite_values_and_booleans_by_construction(bad):
    with pytest.raises(ValueError, match="finite number"):
        Field("x", "float", 1.0).validate(bad)


def test_floats_fields_check_every_element_length_bounds_and_order():
    f = Field("band", "floats", (1.0, 2.0), length=2, nullable=True, increasing=True, min=0.0)
    assert f.validate([3, 4.5]) == (3.0, 4.5) and f.validate(False) is None
    for bad, word in (([1.0, math.nan], "finite"), ([1.0], "list of 2"), ([2.0, 1.0], "increasing"),
                      ([-1.0, 1.0], "≥ 0"), ([1.0, True], "finite"), (True, "finite")):
        with pytest.raises(ValueError, match=word):
            f.validate(bad)
    r = Field("R", "floats", (1.0, 1.0), length=2, scalar=True, min=0.0, min_exclusive=True)
    assert r.validate(0.5) == (0.5, 0.5)
    with pytest.raises(ValueError, match="> 0"):
        r.validate([0.5, 0.0])


def test_a_section_lists_every_problem_with_its_dotted_path_in_one_pass():
    inner = Section("inner", (Field("n", "int", 1, min=1),), array=True)
    sec = Section("top", (
        Field("a", "float", 1.0, min=0.0),
        Field("b", "str", "x", choices=("x", "y")),
        Field("c", "bool", True),
        Field("need", "int", REQUIRED),
    ), sections=(inner, Section("free", extra=Field("", "float"))))
    problems: list[str] = []
    out = sec.parse({"a": -1.0, "b": "z", "c": 1, "typo": 0, "inner": [{"n": 2}, {"n": 0}, {"m": 1}],
                     "free": {"p": 1, "q": "no"}}, "top.", problems)
    paths = sorted(p.split(":")[0] for p in problems)
    assert paths == sorted(["top.a", "top.b", "top.c", "top.need", "top.typo", "top.inner[1].n",
                            "top.inner[2].m", "top.free.q"])
    assert out["a"] == 1.0 and out["inner"][0] == {"n": 2} and out["free"] == {"p": 1.0}
    assert "known: a, b, c, free, inner, need" in next(p for p in problems if p.startswith("top.typo"))


def test_a_settings_dataclass_is_its_own_schema():
    st, problems = parse_settings(LTVMPCSettings, {"horizon": 3, "R": 0.02, "qp_path": "cvxpy"})
    assert not problems and (st.horizon, st.R, st.qp_path) == (3, (0.02,), "cvxpy")
    st, problems = parse_settings(LTVMPCSettings, {"horizn": 3, "Q_z": [1.0] * 8, "substep_s": math.nan,
                                                   "authors_all": True, "authors_hard_constraints": False},
                                  "controller.")
    assert st is None
    assert sorted(p.split(":")[0] for p in problems) == ["controller.Q_z", "controller.horizn",
                                                         "controller.substep_s"]
    # the cross-field rule runs once the fields are valid
    _, problems = parse_settings(LTVMPCSettings, {"authors_all": True, "authors_hard_constraints": False})
    assert problems == ["authors_all: true contradicts an authors_* = false"]


# ---- documented keys == parsed keys ---------------------------------------------------------------

def test_the_scenario_docstring_lists_exactly_the_keys_the_parser_accepts():
    documented = documented_keys(districtfr.cosim.scenario.__doc__)
    assert documented == SCENARIO_SCHEMA.keys()
    # each documented key is accepted by the parser (no unknown-key problem when it is given) …
    for key in documented:
        raw = {"controller": {"type": "feedforward"}}
        node, parts = raw, key.replace("[]", "").split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, [{}] if p == "runs" else {})
            node = node[0] if isinstance(node, list) else node
        node[parts[-1]] = {} if key in ("plant.params", "plant.variables") else "?"
        try:
            parse_scenario(raw)
        except ScenarioError as exc:
            assert not [q for q in exc.problems if "unknown key" in q], (key, exc.problems)
    # … and the example at the top of the docstring uses only documented keys
    example = districtfr.cosim.scenario.__doc__.split("::", 1)[1].split("\n\n", 2)[1]
    raw = tomllib.loads("\n".join(line[4:] for line in example.splitlines()))
    problems: list[str] = []
    SCENARIO_SCHEMA.parse(raw, "", problems)
    assert not [q for q in problems if "unknown key" in q], problems


@pytest.mark.parametrize("kind", sorted(registry.REGISTRY))
def test_each_controller_documents_exactly_its_settings(kind):
    cls = registry.settings_class(kind)
    module = importlib.import_module(registry.REGISTRY[kind].split(":")[0])
    keys = [f.name for f in cls.__dataclass_fields__.values() if f.metadata.get("schema")]
    if kind == "feedforward":   # a two-key law: its settings class is its documentation
        assert keys == ["u_nom", "gain"]
    else:
        assert documented_keys(module.__doc__) == keys
    # every declared key parses with its default, and the scenario accepts it
    for f in cls.__dataclass_fields__.values():
        spec = f.metadata.get("schema")
        if spec is None or spec.default is None or isinstance(spec.default, str) and spec.default.startswith("["):
            continue
        value = list(spec.default) if isinstance(spec.default, tuple) else spec.default
        parse_scenario({"controller": {"type": kind, f.name: value}})


def test_a_misspelled_controller_key_is_reported_with_the_other_problems():
    with pytest.raises(ScenarioError) as exc:
        parse_scenario({"run": {"ts_s": "two"}, "signal": {"nominal_mw": math.nan},
                        "controller": {"type": "ltv_mpc", "horizn": 5, "R": -1.0}})
    assert sorted(q.split(":")[0] for q in exc.value.problems) == [
        "controller.R", "controller.horizn", "run.ts_s", "signal.nominal_mw"]


# ---- the settings path builds the keyword-argument controller ---------------------------------------

def test_ltv_mpc_settings_build_the_same_controller_as_its_keyword_arguments():
    """A scenario's table through the factory and the context, and the same settings made in
    Python and handed to the constructor, build the same controller."""
    P = TwoSiteParams()
    ctx = ControllerContext(params=P, constraints=Constraints(pressure_band_kpa=(740.0, 820.0),
                                                              u_min=(0.0, 0.1), u_max=(0.6, 1.0)))
    via_settings = districtfr.controllers.ltv_mpc.from_settings(
        {"horizon": 4, "R": 0.02, "backoff_kpa": 2.0, "penalty_per_kpa": 50.0, "compiled": False,
         "y2_min_mjps": 1.2, "authors_upper_limits_only": True}, ctx)
    direct = LTVMPC(P, 2.0, LTVMPCSettings(horizon=4, R=0.02, pressure_band_kpa=(740.0, 820.0), backoff_kpa=2.0,
                                           penalty_per_kpa=50.0, u_min=(0.0, 0.1), u_max=(0.6, 1.0), compiled=False,
                                           y2_min_mjps=1.2, authors_upper_limits_only=True))
    for attr in ("N", "ts_s", "band_kpa", "backoff_kpa", "penalty_per_kpa", "det_min", "applied_input"):
        assert getattr(via_settings, attr) == getattr(direct, attr), attr
    for attr in ("Q_z", "R", "u_min", "u_max", "P_z"):
        np.testing.assert_array_equal(getattr(via_settings, attr), getattr(direct, attr), err_msg=attr)
    assert via_settings.replication == direct.replication
    assert len(via_settings.halfplanes) == len(direct.halfplanes)
    # the context's band and limits are the defaults; false switches the band off
    assert districtfr.controllers.ltv_mpc.from_settings({"compiled": False}, ctx).band_kpa == (740.0, 820.0)
    assert districtfr.controllers.ltv_mpc.from_settings({"compiled": False, "pressure_band_kpa": False},
                                             ctx).band_kpa is None
