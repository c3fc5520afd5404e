"""Build any CasADi model as an FMU (FMI 2.0 or 3.0; Co-Simulation and Model Exchange in one archive).

The model is a :class:`districtfr.core.model.ModelSpec` (named states, inputs, outputs and parameters
with units; CasADi functions for the right-hand side, the outputs and the co-simulation sub-step). The
two-site plant (``districtfr.models.twosite.fmu``) is the default; ``--model
districtfr.fmus.vanderpol:model`` builds another model with the same command. The FMU is layered as the
Modelica Reference FMUs are:

* generic, hand-written and model-independent: ``fmus/src/fmi_core.c`` (state machine, value
  access, fixed-step integration, Jacobian) and the API layers ``fmus/src/fmi2Functions.c`` and
  ``fmus/src/fmi3Functions.c``;
* per model, generated here: ``model_functions.c`` (CasADi's code generator: ``model_rhs``,
  ``model_step``, ``model_outputs``, ``model_jac`` = d(xdot, y)/d(x, u)) and ``model_config.h``
  (sizes, value references, names, start values, parameter bounds, the GUID / instantiation token).

``modelDescription.xml`` is generated from the spec, so a changed equation or parameter changes the
FMU and its GUID at the next build. Only the FMI functions are exported from the binary.

Archive layout::

    modelDescription.xml
    binaries/<platform>/<id><ext>     cc -O2 -fPIC -shared -fvisibility=hidden (linux: .so;
                                      FMI 3.0 platform tuple x86_64-linux)
    sources/                          the C sources and FMI headers, listed in <SourceFiles> (FMI 2)
                                      and sources/buildDescription.xml, so ``fmpy compile`` rebuilds
    documentation/index.html
    extra/districtfr/SHA256SUMS       the binary's SHA-256, checked before it is loaded

Value references: states 0…nx−1, their derivatives, inputs, computed variables (outputs and
locals, in declaration order) in consecutive blocks; parameters from the next multiple of 100;
``substep_s`` (the co-simulation sub-step [s]) at the multiple of 100 after them. FMI 3.0 adds
``time`` (the independent variable) at the last value reference of the 32-bit range.

Fallback: :func:`ensure_fmu` returns ``None`` with a warning when the FMU must be (re)built and no C
compiler exists; callers then use ``districtfr.models.twosite.plant.PythonPlant``, the same model in Python.

Usage: ``python -m districtfr.fmus.build build [--model MODULE:FUNCTION] [--fmi-version 2|3] [--measured-only]
[--force] [-o PATH]`` or ``python -m districtfr.fmus.build info PATH``.
"""
from __future__ import annotations

import argparse
import hashlib
import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
import warnings
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from districtfr.core.paths import REPO, is_checkout
from districtfr.core.units import UNITS

__all__ = ["fmu_path", "build_fmu", "ensure_fmu",
           "fmu_info", "find_compiler", "stale_reason", "generate_sources", "main",
           "layout", "layout_of", "UNITS", "VR_TIME3"]

FMUS_DIR = Path(__file__).resolve().parent
SRC_DIR = FMUS_DIR / "src"


def _build_home() -> Path:
    """Where the FMUs are built: ``fmus/`` of a source checkout (beside its sources, git-ignored),
    else, for an installed package (whose directory may be read-only and is shared by its users),
    the user cache (:func:`districtfr.core.cache.cache_dir`, ``fmu``)."""
    if is_checkout():
        return FMUS_DIR
    from districtfr.core.cache import cache_dir
    return cache_dir("fmu")


BUILD_DIR = _build_home() / "build"


def fmu_path(identifier: str, fmi_version: int = 2) -> Path:
    """Where the FMU of a model is built by default: ``fmus/<identifier>.fmu`` of a checkout (FMI 3.0:
    ``<identifier>-fmi3.fmu``), else in the user cache."""
    return _build_home() / f"{identifier}{'-fmi3' if fmi_version == 3 else ''}.fmu"


CHECKSUMS_PATH = "extra/districtfr/SHA256SUMS"  # districtfr.cosim.plants.archive.CHECKSUMS_PATH
VR_TIME3 = 0xFFFFFFFF  # FMI 3.0 'time': a value reference no block of the layout can reach

_GUID_PLACEHOLDER = "{00000000-0000-0000-0000-000000000000}"
_HEADERS = {2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
            3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h")}
_SHELL = ("fmi_core.h", "fmi_core.c")
_C_SOURCES = {2: ("fmi2Functions.c", "fmi_core.c", "model_functions.c"),
              3: ("fmi3Functions.c", "fmi_core.c", "model_functions.c")}


def layout(nx: int, nu: int, ny: int, n_p: int) -> dict[str, int]:
    """Value-reference layout of a model with nx states, nu inputs, ny computed variables, n_p parameters."""
    d = {"STATE0": 0, "DER0": nx, "U0": 2 * nx, "Y0": 2 * nx + nu}
    d["P0"] = 100 * ((2 * nx + nu + ny) // 100 + 1)
    d["SUBSTEP"] = d["P0"] + 100 * (n_p // 100 + 1)
    return d


def layout_of(spec) -> dict[str, int]:
    """The value-reference layout of a model spec (:func:`layout`)."""
    return layout(spec.nx, spec.nu, spec.ny, spec.np)


# ------------------------------------------------------------------------------------------------
# Generation


def _fmpy_c_code_dir() -> Path:
    """The FMI 2.0 and 3.0 headers shipped inside the fmpy wheel."""
    import fmpy
    return Path(os.path.dirname(fmpy.__file__)) / "c-code"


def _hide_symbols(c_code: str) -> str:
    """``c_code`` with its definitions (not its system headers) in hidden visibility (GCC, Clang).

    Only the FMI functions may leave the shared library: generated model functions of two FMUs
    from this generator would otherwise clash when both load into one process. The pragma holds
    whatever the compiler flags (``fmpy compile`` builds with its own)."""
    lines = c_code.splitlines(keepends=True)
    last_include = max(i for i, ln in enumerate(lines) if ln.startswith("#include"))
    push = "#if defined(__GNUC__)\n#pragma GCC visibility push(hidden)\n#endif\n"
    pop = "\n#if defined(__GNUC__)\n#pragma GCC visibility pop\n#endif\n"
    return "".join(lines[:last_include + 1]) + push + "".join(lines[last_include + 1:]) + pop


def _model_functions(spec):
    """The four CasADi functions compiled into the FMU, under the names the core calls.

    The spec's functions are wrapped (MX calls, not re-expanded), so the generated arithmetic is
    exactly theirs; the Jacobian is built from the spec's rhs and outputs."""
    import casadi as ca

    from districtfr.core.model import rk4_step
    nx, nu, n_p = spec.nx, spec.nu, spec.np
    x, u, p, h = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("p", n_p), ca.MX.sym("h")
    step = spec.step if spec.step is not None else rk4_step(spec.rhs)
    xs, us, ps = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", n_p)
    z = ca.vertcat(spec.rhs(xs, us, ps), spec.outputs_fn(xs, us, ps))
    jac = ca.Function("model_jac", [xs, us, ps], [ca.densify(ca.jacobian(z, ca.vertcat(xs, us)))])
    return [ca.Function("model_rhs", [x, u, p], [spec.rhs(x, u, p)]),
            ca.Function("model_step", [x, u, p, h], [step(x, u, p, h)]),
            ca.Function("model_outputs", [x, u, p], [spec.outputs_fn(x, u, p)]),
            jac]


def _generate_model_code(spec) -> tuple[str, str, dict[str, int]]:
    """(model_functions.c, model_functions.h, work sizes) from CasADi's CodeGenerator."""
    import casadi as ca
    funs = _model_functions(spec)
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator("model_functions.c", {"with_header": True, "with_export": False})
        for f in funs:
            cg.add(f)
        cg.generate(tmp + os.sep)
        c_code = _hide_symbols(Path(tmp, "model_functions.c").read_text())
        h_code = Path(tmp, "model_functions.h").read_text()
    sizes = {"SZ_ARG": max(f.sz_arg() for f in funs), "SZ_RES": max(f.sz_res() for f in funs),
             "SZ_IW": max(f.sz_iw() for f in funs), "SZ_W": max(f.sz_w() for f in funs)}
    return c_code, h_code, sizes


def _c_double(v: float) -> str:
    """An exact C99 literal of a double (hexadecimal floating constant; INFINITY for ±inf)."""
    if math.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    if not math.isfinite(v):
        raise ValueError(f"value {v!r} is not finite")
    return float(v).hex()


def _c_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _config_header(spec, guid: str, sizes: dict[str, int]) -> str:
    L = layout(spec.nx, spec.nu, spec.ny, spec.np)

    def arr(ctype, name, values):
        values = list(values) or ["0"]  # C has no empty arrays; the sizes say how many are used
        return f"static const {ctype} {name}[{len(values)}] = {{\n    " + ",\n    ".join(values) + "\n};\n"

    def dbl(v, note=""):
        return _c_double(v) + (f" /* {note} */" if note else "")

    P = spec.parameters
    lines = [
        f"/* Generated by fmus/build.py from the model spec {spec.identifier}: do not edit. */",
        "#ifndef MODEL_CONFIG_H", "#define MODEL_CONFIG_H", "", "#include <math.h>", "",
        f"#define M_TOKEN {_c_str(guid)}",
        f"#define M_NX {spec.nx}", f"#define M_NU {spec.nu}", f"#define M_NY {spec.ny}",
        f"#define M_NP {spec.np}",
        f"#define M_VR_STATE0 {L['STATE0']}u", f"#define M_VR_DER0 {L['DER0']}u",
        f"#define M_VR_U0 {L['U0']}u", f"#define M_VR_Y0 {L['Y0']}u",
        f"#define M_VR_P0 {L['P0']}u", f"#define M_VR_SUBSTEP {L['SUBSTEP']}u",
        f"#define M_VR_TIME {VR_TIME3}u",
        f"#define M_DEFAULT_SUBSTEP_S {dbl(spec.default_substep_s, repr(spec.default_substep_s) + ' s')}",
        f"#define M_MAX_SUBSTEPS {float(spec.max_substeps)!r}",
        f"#define M_SZ_ARG {sizes['SZ_ARG']}", f"#define M_SZ_RES {sizes['SZ_RES']}",
        f"#define M_SZ_IW {sizes['SZ_IW']}", f"#define M_SZ_W {sizes['SZ_W']}",
        f"#define M_JAC_ROWS {spec.nx + spec.ny}", f"#define M_JAC_COLS {spec.nx + spec.nu}", "",
        arr("double", "M_X_START", [dbl(v.start, f"{v.name} = {v.start!r}") for v in spec.states]),
        arr("double", "M_X_NOMINAL", [dbl(v.nominal if v.nominal is not None else 1.0) for v in spec.states]),
        arr("double", "M_U_START", [dbl(v.start, f"{v.name} = {v.start!r}") for v in spec.inputs]),
        arr("double", "M_U_MIN", [dbl(v.min if v.min is not None else -math.inf) for v in spec.inputs]),
        arr("double", "M_U_MAX", [dbl(v.max if v.max is not None else math.inf) for v in spec.inputs]),
        arr("char *const", "M_STATE_NAMES", [_c_str(v.name) for v in spec.states]),
        arr("char *const", "M_DER_NAMES", [_c_str(f"der({v.name})") for v in spec.states]),
        arr("char *const", "M_INPUT_NAMES", [_c_str(v.name) for v in spec.inputs]),
        arr("char *const", "M_OUTPUT_NAMES", [_c_str(v.name) for v in spec.outputs]),
        "/* parameters in the spec's order */",
        arr("double", "M_P_START", [dbl(q.start, f"{q.name} = {q.start!r}") for q in P]),
        arr("char *const", "M_P_NAMES", [_c_str(q.name) for q in P]),
        arr("double", "M_P_LO", [dbl(q.lo if q.lo is not None else -math.inf) for q in P]),
        arr("double", "M_P_HI", [dbl(q.hi if q.hi is not None else math.inf) for q in P]),
        arr("char", "M_P_LO_STRICT", [str(int(q.lo_strict)) for q in P]),
        arr("char", "M_P_HI_STRICT", [str(int(q.hi_strict)) for q in P]),
        arr("char", "M_P_TUNABLE", [str(int(q.tunable)) for q in P]),
        "#endif", "",
    ]
    return "\n".join(lines).replace("static const char *const", "static const char *const")


def _dependencies(spec) -> tuple[list[list[int]], list[list[int]]]:
    """Structural dependencies of (xdot rows, y rows) on (x, u) columns, as column indices."""
    import casadi as ca
    xs, us, ps = ca.SX.sym("x", spec.nx), ca.SX.sym("u", spec.nu), ca.SX.sym("p", spec.np)
    out = []
    for expr in (spec.rhs(xs, us, ps), spec.outputs_fn(xs, us, ps)):
        sp = ca.jacobian(expr, ca.vertcat(xs, us)).sparsity()
        rows = [[] for _ in range(sp.size1())]
        for r, c in zip(*sp.get_triplet()):
            rows[r].append(c)
        out.append([sorted(r) for r in rows])
    return out[0], out[1]


def _unit_definitions(used: set[str], indent: str = "    ") -> str:
    unknown = sorted(used - set(UNITS))
    if unknown:
        raise ValueError(f"units {unknown} are not in districtfr.fmus.build.UNITS: add their SI definition there")
    xml = []
    for u in sorted(used):
        exps = " ".join(f'{k}="{v:g}"' for k, v in UNITS[u].items())
        xml.append(f"{indent}<Unit name={quoteattr(u)}>\n{indent}  <BaseUnit {exps}/>\n{indent}</Unit>"
                   if exps else f"{indent}<Unit name={quoteattr(u)}/>")
    return "\n".join(xml)


_LOG_CATEGORIES = (("logEvents", "lifecycle events"),
                   ("logStatusWarning", "warnings, e.g. inputs outside [min, max]"),
                   ("logStatusError", "errors (always logged)"),
                   ("logAll", "all messages"))


def _generation_tool() -> str:
    import casadi
    return f"districtfr fmus/build.py (CasADi {casadi.__version__} code generation)"


def _variables(spec) -> list[dict]:
    """Every variable of the FMU, in declaration order, independent of the FMI version: name, value
    reference, description, causality, variability, initial, the numeric attributes (None: not
    written), and for a derivative the value reference of its state."""
    L = layout(spec.nx, spec.nu, spec.ny, spec.np)
    out = []

    def add(name, vr, description, causality, variability, attrs, initial=None, derivative_of=None):
        out.append({"name": name, "vr": vr, "description": description, "causality": causality,
                    "variability": variability, "initial": initial, "derivative_of": derivative_of,
                    "attrs": {k: v for k, v in attrs.items() if v is not None and v != ""}})

    def opt(v):
        return None if v is None else repr(v)

    state_cause = "output" if spec.states_exposed else "local"
    for i, v in enumerate(spec.states):
        add(v.name, L["STATE0"] + i, v.description, state_cause, "continuous",
            {"unit": v.unit, "start": repr(v.start), "nominal": opt(v.nominal)}, initial="exact")
    for i, v in enumerate(spec.states):
        add(f"der({v.name})", L["DER0"] + i, f"time derivative of {v.name}", "local", "continuous",
            {"unit": f"{v.unit}/s" if f"{v.unit}/s" in UNITS else None}, initial="calculated",
            derivative_of=L["STATE0"] + i)
    for i, v in enumerate(spec.inputs):
        add(v.name, L["U0"] + i, v.description, "input", "continuous",
            {"unit": v.unit, "min": opt(v.min), "max": opt(v.max), "start": repr(v.start)})
    for i, v in enumerate(spec.outputs):
        add(v.name, L["Y0"] + i, v.description, v.causality, "continuous", {"unit": v.unit},
            initial="calculated")
    for i, q in enumerate(spec.parameters):
        add(q.name, L["P0"] + i, q.description, "parameter", "tunable" if q.tunable else "fixed",
            {"unit": q.unit or None, "start": repr(q.start),
             "min": opt(q.lo) if not q.lo_strict else None, "max": opt(q.hi) if not q.hi_strict else None})
    add("substep_s", L["SUBSTEP"], "integrator sub-step of the co-simulation step; n = ceil(dt/substep_s)",
        "parameter", "tunable", {"unit": "s", "start": repr(spec.default_substep_s)})
    return out


def _structure(spec) -> dict[str, list[tuple[int, list[int] | None]]]:
    """The model structure by value reference: outputs, derivatives and initial unknowns as
    (value reference, value references it depends on, or None for "all")."""
    L = layout(spec.nx, spec.nu, spec.ny, spec.np)
    known = [L["STATE0"] + i for i in range(spec.nx)] + [L["U0"] + i for i in range(spec.nu)]
    der_deps, y_deps = _dependencies(spec)
    # a state, as an output, depends on nothing but itself (a state is a known in ME)
    outputs = [(L["STATE0"] + i, [L["STATE0"] + i]) for i in range(spec.nx)] if spec.states_exposed else []
    outputs += [(L["Y0"] + i, [known[c] for c in d]) for i, (d, v) in enumerate(zip(y_deps, spec.outputs))
                if v.causality == "output"]
    derivatives = [(L["DER0"] + i, [known[c] for c in d]) for i, d in enumerate(der_deps)]
    # initial unknowns (FMI 2.0 §2.2.8, 3.0 §2.4.8): outputs and derivatives with initial="calculated"
    initial = sorted([L["Y0"] + i for i, v in enumerate(spec.outputs) if v.causality == "output"]
                     + [L["DER0"] + i for i in range(spec.nx)])
    return {"outputs": outputs, "derivatives": derivatives, "initial": [(vr, None) for vr in initial]}


def _attrs(d: dict) -> str:
    return " ".join(f"{k}={quoteattr(str(v))}" for k, v in d.items())


def _head_attrs(var: dict) -> list[str]:
    a = [f"name={quoteattr(var['name'])}", f'valueReference="{var["vr"]}"']
    if var["description"]:
        a.append(f"description={quoteattr(var['description'])}")
    a += [f'causality="{var["causality"]}"', f'variability="{var["variability"]}"']
    if var["initial"]:
        a.append(f'initial="{var["initial"]}"')
    return a


def _model_description2(spec, guid: str) -> str:
    """modelDescription.xml (FMI 2.0): ScalarVariables, structure by variable index."""
    variables = _variables(spec)
    index = {v["vr"]: n + 1 for n, v in enumerate(variables)}
    xml = []
    for n, v in enumerate(variables, start=1):
        attrs = dict(v["attrs"])
        if v["derivative_of"] is not None:
            attrs["derivative"] = str(index[v["derivative_of"]])
        xml.append(f"    <!-- {n} --><ScalarVariable {' '.join(_head_attrs(v))}>\n"
                   f"      <Real {_attrs(attrs)}/>\n    </ScalarVariable>")
    used_units = {v["attrs"]["unit"] for v in variables if "unit" in v["attrs"]}
    st = _structure(spec)

    def unknowns(rows):
        return "\n".join(f'      <Unknown index="{index[vr]}"'
                         + ("" if deps is None else f' dependencies="{" ".join(str(index[d]) for d in deps)}"')
                         + "/>" for vr, deps in rows)

    source_files = "\n".join(f'        <File name="{f}"/>' for f in _C_SOURCES[2])
    caps = ('canGetAndSetFMUstate="true" canSerializeFMUstate="true" providesDirectionalDerivative="true"')
    cats = "\n".join(f'    <Category name="{n}" description={quoteattr(d)}/>' for n, d in _LOG_CATEGORIES)
    outputs = f"    <Outputs>\n{unknowns(st['outputs'])}\n    </Outputs>\n" if st["outputs"] else ""
    t0, t1, dt = spec.default_experiment
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="{spec.identifier}"
  guid="{guid}"
  description={quoteattr(spec.description)}
  generationTool={quoteattr(_generation_tool())}
  variableNamingConvention="structured"
  numberOfEventIndicators="0">
  <ModelExchange modelIdentifier="{spec.identifier}" completedIntegratorStepNotNeeded="true" {caps}>
    <SourceFiles>
{source_files}
    </SourceFiles>
  </ModelExchange>
  <CoSimulation modelIdentifier="{spec.identifier}" canHandleVariableCommunicationStepSize="true" {caps}>
    <SourceFiles>
{source_files}
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
{_unit_definitions(used_units)}
  </UnitDefinitions>
  <LogCategories>
{cats}
  </LogCategories>
  <DefaultExperiment startTime="{t0!r}" stopTime="{t1!r}" stepSize="{dt!r}"/>
  <ModelVariables>
{chr(10).join(xml)}
  </ModelVariables>
  <ModelStructure>
{outputs}    <Derivatives>
{unknowns(st['derivatives'])}
    </Derivatives>
    <InitialUnknowns>
{unknowns(st['initial'])}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def _model_description3(spec, token: str) -> str:
    """modelDescription.xml (FMI 3.0): Float64 variables with time as the independent variable,
    structure by value reference."""
    variables = [{"name": "time", "vr": VR_TIME3, "description": "simulation time",
                  "causality": "independent", "variability": "continuous", "initial": None,
                  "derivative_of": None, "attrs": {"unit": "s"}}] + _variables(spec)
    xml = []
    for v in variables:
        attrs = dict(v["attrs"])
        if v["derivative_of"] is not None:
            attrs["derivative"] = str(v["derivative_of"])
        xml.append(f"    <Float64 {' '.join(_head_attrs(v) + ([_attrs(attrs)] if attrs else []))}/>")
    used_units = {v["attrs"]["unit"] for v in variables if "unit" in v["attrs"]}
    st = _structure(spec)

    def unknowns(tag, rows):
        return [f'    <{tag} valueReference="{vr}"'
                + ("" if deps is None else f' dependencies="{" ".join(map(str, deps))}"') + "/>"
                for vr, deps in rows]

    structure = (unknowns("Output", st["outputs"]) + unknowns("ContinuousStateDerivative", st["derivatives"])
                 + unknowns("InitialUnknown", st["initial"]))
    caps = 'canGetAndSetFMUState="true" canSerializeFMUState="true" providesDirectionalDerivatives="true"'
    cats = "\n".join(f'    <Category name="{n}" description={quoteattr(d)}/>' for n, d in _LOG_CATEGORIES)
    t0, t1, dt = spec.default_experiment
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="3.0"
  modelName="{spec.identifier}"
  instantiationToken="{token}"
  description={quoteattr(spec.description)}
  generationTool={quoteattr(_generation_tool())}
  variableNamingConvention="structured">
  <ModelExchange modelIdentifier="{spec.identifier}" needsCompletedIntegratorStep="false" {caps}/>
  <CoSimulation modelIdentifier="{spec.identifier}" canHandleVariableCommunicationStepSize="true" {caps}/>
  <UnitDefinitions>
{_unit_definitions(used_units)}
  </UnitDefinitions>
  <LogCategories>
{cats}
  </LogCategories>
  <DefaultExperiment startTime="{t0!r}" stopTime="{t1!r}" stepSize="{dt!r}"/>
  <ModelVariables>
{chr(10).join(xml)}
  </ModelVariables>
  <ModelStructure>
{chr(10).join(structure)}
  </ModelStructure>
</fmiModelDescription>
"""


def _build_description(spec, fmi_version: int) -> str:
    files = "\n".join(f'      <SourceFile name="{f}"/>' for f in _C_SOURCES[fmi_version])
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="{spec.identifier}">
    <SourceFileSet language="C99">
{files}
    </SourceFileSet>
    <Library name="m"/>
  </BuildConfiguration>
</fmiBuildDescription>
"""


def _documentation(spec) -> str:
    from xml.sax.saxutils import escape
    if spec.documentation:
        return spec.documentation
    rows = "\n".join(f"<tr><td>{escape(v.name)}</td><td>{escape(v.unit)}</td><td>{escape(v.description)}</td></tr>"
                     for v in spec.states + spec.inputs + spec.outputs)
    return (f'<!DOCTYPE html>\n<html><head><meta charset="utf-8"><title>{spec.identifier}</title></head>'
            f"<body>\n<h1>{escape(spec.identifier)}</h1>\n<p>{escape(spec.description)}</p>\n"
            f"<table><tr><th>variable</th><th>unit</th><th>meaning</th></tr>\n{rows}\n</table></body></html>\n")


def _guid_of(files: dict[str, bytes]) -> str:
    """GUID from a SHA-256 over every generated file (with the GUID itself left out)."""
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0" + files[name] + b"\0")
    return "{" + str(uuid.UUID(bytes=h.digest()[:16], version=5)) + "}"


def generate_sources(spec, fmi_version: int = 2) -> tuple[str, dict[str, bytes]]:
    """(guid, files): every text file of the FMU of ``spec`` by its archive path (binaries excluded).

    The GUID (FMI 3.0: instantiation token) is a hash of
    all these files with the GUID replaced by a placeholder, so it changes exactly when the model
    description, the generated model code or the shell changes.
    """
    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    c_code, h_code, sizes = _generate_model_code(spec)
    headers = {f"sources/{h}": (_fmpy_c_code_dir() / h).read_bytes() for h in _HEADERS[fmi_version]}
    api = f"fmi{fmi_version}Functions.c"
    describe = _model_description2 if fmi_version == 2 else _model_description3

    def assemble(guid: str) -> dict[str, bytes]:
        files = {
            "modelDescription.xml": describe(spec, guid).encode(),
            f"sources/{api}": (SRC_DIR / api).read_bytes(),
            "sources/model_functions.c": c_code.encode(),
            "sources/model_functions.h": h_code.encode(),
            "sources/model_config.h": _config_header(spec, guid, sizes).encode(),
            "sources/buildDescription.xml": _build_description(spec, fmi_version).encode(),
            "documentation/index.html": _documentation(spec).encode(),
        }
        files.update({f"sources/{f}": (SRC_DIR / f).read_bytes() for f in _SHELL})
        files.update(headers)
        return files

    guid = _guid_of(assemble(_GUID_PLACEHOLDER))
    return guid, assemble(guid)


# ------------------------------------------------------------------------------------------------
# Build, staleness, fallback


def find_compiler(cc: str | None = None) -> str | None:
    """Path of the C compiler: ``cc`` if given, else ``$CC``, ``gcc``, ``cc``, ``clang``; or None."""
    for cand in ([cc] if cc else [os.environ.get("CC"), "gcc", "cc", "clang"]):
        if cand:
            path = shutil.which(cand)
            if path:
                return path
    return None


def _platform_binary(identifier: str, fmi_version: int = 2) -> str:
    import fmpy
    if fmi_version == 3:
        return f"binaries/{fmpy.platform_tuple}/{identifier}{fmpy.sharedLibraryExtension}"
    return f"binaries/{fmpy.platform}/{identifier}{fmpy.sharedLibraryExtension}"


def _model_source_files(spec) -> list[Path]:
    """Files whose change must rebuild the FMU: the model's own files, this builder, the model-spec
    vocabulary and the shell."""
    from districtfr.core import model as model_spec
    files = list(spec.source_files) + [Path(__file__).resolve(), Path(model_spec.__file__).resolve()]
    files += sorted(SRC_DIR.glob("*"))
    return [f for f in files if f.is_file()]


def _read_identity(path: Path) -> tuple[str | None, str | None, int | None]:
    """(GUID or instantiation token, model identifier, FMI major version) of an archive, or Nones."""
    import re
    try:
        with zipfile.ZipFile(path) as zf:
            xml = zf.read("modelDescription.xml").decode()
    except (OSError, KeyError, zipfile.BadZipFile, UnicodeDecodeError):
        return None, None, None
    ver = re.search(r'\bfmiVersion="(\d)', xml)
    tok = re.search(r'\b(?:guid|instantiationToken)="([^"]*)"', xml)
    ident = re.search(r'\bmodelIdentifier="([^"]*)"', xml)
    return (tok.group(1) if tok else None, ident.group(1) if ident else None,
            int(ver.group(1)) if ver else None)


def _binary_problem(path: Path, binary: str) -> str | None:
    """Why the platform binary inside the archive cannot be trusted, or None (hash as recorded)."""
    try:
        with zipfile.ZipFile(path) as zf:
            if binary not in zf.namelist():
                return f"{path} has no {binary}"
            lines = zf.read(CHECKSUMS_PATH).decode(errors="replace").splitlines()
            recorded = {ln.split(None, 1)[1].strip(): ln.split(None, 1)[0]
                        for ln in lines if len(ln.split(None, 1)) == 2}.get(binary)
            h = hashlib.sha256()
            with zf.open(binary) as f:
                for chunk in iter(lambda: f.read(1 << 16), b""):
                    h.update(chunk)
    except KeyError:
        return f"{path} has no recorded hash of {binary}"
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        return f"{path}: {binary} cannot be read ({exc})"
    if recorded != h.hexdigest():
        return f"{path}: {binary} does not match its recorded SHA-256 (corrupt or altered)"
    return None


def stale_reason(path: Path | str | None = None, *, guid: str | None = None, spec,
                 fmi_version: int = 2) -> str | None:
    """Why the FMU at ``path`` must be rebuilt, or None if it is up to date.

    Stale when missing, without a binary for this platform, when that binary's SHA-256 differs
    from the one recorded at build time (``extra/districtfr/SHA256SUMS``: a truncated or altered
    binary), when it is of another FMI version, older than any source file of the model, this
    builder or the shell, or when its GUID differs from the GUID of the sources generated now
    (``guid``; computed if not given).
    """
    path = Path(path) if path is not None else fmu_path(spec.identifier, fmi_version)
    if not path.is_file():
        return f"{path} does not exist"
    stored, ident, version = _read_identity(path)
    if stored is None:
        return f"{path} is not a readable FMU"
    if version != fmi_version or ident != spec.identifier:
        return f"{path} is an FMI {version} FMU of {ident}, not FMI {fmi_version} of {spec.identifier}"
    broken = _binary_problem(path, _platform_binary(spec.identifier, fmi_version))
    if broken:
        return broken
    mtime = path.stat().st_mtime
    newer = [f for f in _model_source_files(spec) if f.stat().st_mtime > mtime]
    if newer:
        f = newer[0]
        return f"{path} is older than {f.relative_to(REPO) if REPO in f.parents else f}"
    if guid is None:
        guid = generate_sources(spec, fmi_version)[0]
    if stored != guid:
        return f"{path} was built from a different model (guid {stored}, sources now {guid})"
    return None


def _compile(src_dir: Path, out: Path, cc: str, fmi_version: int) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [cc, "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-I", str(src_dir)]
    cmd += [str(src_dir / f) for f in _C_SOURCES[fmi_version]]
    cmd += ["-o", str(out), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"compiling the FMU failed ({' '.join(cmd)}):\n{proc.stderr}")


def build_fmu(output: Path | None = None, *, force: bool = False, cc: str | None = None,
              spec, fmi_version: int = 2) -> Path:
    """Build the FMU of ``spec`` (a :class:`~districtfr.core.model.ModelSpec`) at ``output`` if
    missing or stale.

    ``output`` defaults to :func:`fmu_path` (``fmus/<identifier>[-fmi3].fmu``). ``force`` rebuilds
    unconditionally; ``cc`` names the C compiler (default: see :func:`find_compiler`). The archive
    is written to a temporary file and moved into place, so concurrent builds and readers never see
    half an FMU. Raises ``RuntimeError`` if no compiler is found or compilation fails.
    """
    output = Path(output) if output is not None else fmu_path(spec.identifier, fmi_version)
    guid, files = generate_sources(spec, fmi_version)
    if not force and stale_reason(output, guid=guid, spec=spec, fmi_version=fmi_version) is None:
        return output
    compiler = find_compiler(cc)
    if compiler is None:
        raise RuntimeError("no C compiler found (tried $CC, gcc, cc, clang): cannot build the FMU")
    logging.getLogger("districtfr.build").info(
        "building the FMU %s with %s (once: later runs reuse it) …", output, Path(compiler).name)
    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=BUILD_DIR, prefix="build-") as tmp:
        root = Path(tmp)
        for name, data in files.items():
            p = root / name
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        binary = _platform_binary(spec.identifier, fmi_version)
        _compile(root / "sources", root / binary, compiler, fmi_version)
        # the binary's hash, checked by stale_reason and before loading (districtfr.cosim.plants.archive)
        digest = hashlib.sha256((root / binary).read_bytes()).hexdigest()
        (root / CHECKSUMS_PATH).parent.mkdir(parents=True, exist_ok=True)
        (root / CHECKSUMS_PATH).write_text(f"{digest}  {binary}\n")
        fd, tmp_zip = tempfile.mkstemp(dir=output.parent, prefix=f".{output.name}.", suffix=".tmp")
        os.close(fd)
        try:
            with zipfile.ZipFile(tmp_zip, "w", zipfile.ZIP_DEFLATED) as zf:
                for name in sorted(files) + [binary, CHECKSUMS_PATH]:
                    zf.write(root / name, arcname=name)
            os.chmod(tmp_zip, 0o644)  # mkstemp creates 0600; the FMU is an ordinary shared artefact
            os.replace(tmp_zip, output)
        except BaseException:
            Path(tmp_zip).unlink(missing_ok=True)
            raise
        # keep the last build's sources next to the archive for inspection (git-ignored)
        last = BUILD_DIR / f"sources-{spec.identifier}-fmi{fmi_version}"
        shutil.rmtree(last, ignore_errors=True)
        shutil.copytree(root / "sources", last, dirs_exist_ok=True)
    return output


def ensure_fmu(spec, path: Path | str | None = None, fmi_version: int = 2) -> Path | None:
    """The FMU of ``spec`` at ``path`` (default :func:`fmu_path`), built first if missing or stale.

    Fallback: if it must be built and no C compiler exists, warn ("no C compiler found: falling
    back to the Python plant") and return None; the caller then runs the model's Python plant, which
    integrates the same equations with the same RK4. An up-to-date FMU is returned without needing a
    compiler.
    """
    path = Path(path) if path is not None else fmu_path(spec.identifier, fmi_version)
    if find_compiler() is None:
        if stale_reason(path, fmi_version=fmi_version, spec=spec) is None:
            return path
        warnings.warn("no C compiler found: falling back to the Python plant", RuntimeWarning,
                      stacklevel=2)
        return None
    return build_fmu(path, fmi_version=fmi_version, spec=spec)


# ------------------------------------------------------------------------------------------------
# Interface listing (any FMU)


def fmu_info(path: Path | str) -> str:
    """A text listing of an FMU's interface: identity, capabilities and every variable.

    Works for any FMU fmpy can read (FMI 1.0, 2.0, 3.0): variables with causality, variability,
    initial, type, unit, start and description, grouped by causality.
    """
    from fmpy import read_model_description
    md = read_model_description(str(path), validate=False)
    lines = [f"{path}",
             f"  model       {md.modelName}  (FMI {md.fmiVersion})",
             f"  guid        {md.guid}",
             f"  generator   {md.generationTool or '-'}"]
    if md.description:
        lines.append(f"  description {md.description}")
    cap_names = ("canHandleVariableCommunicationStepSize", "canGetAndSetFMUstate",
                 "canSerializeFMUstate", "providesDirectionalDerivative",
                 "canInterpolateInputs", "needsExecutionTool",
                 "canBeInstantiatedOnlyOncePerProcess", "completedIntegratorStepNotNeeded")
    for label, it in (("CoSimulation", md.coSimulation), ("ModelExchange", md.modelExchange)):
        if it is None:
            lines.append(f"  {label}: no")
            continue
        caps = [c for c in cap_names if getattr(it, c, False) is True]
        lines.append(f"  {label}: modelIdentifier={it.modelIdentifier}; " + (", ".join(caps) or "-"))
    if md.defaultExperiment is not None:
        de = md.defaultExperiment
        lines.append(f"  default experiment: start={de.startTime} stop={de.stopTime} "
                     f"step={de.stepSize} tolerance={de.tolerance}")
    n_states = len(md.derivatives)
    lines.append(f"  continuous states: {n_states}, event indicators: {md.numberOfEventIndicators}")
    order = ("input", "output", "parameter", "calculatedParameter", "structuralParameter",
             "independent", "local")
    by = {c: [v for v in md.modelVariables if v.causality == c] for c in order}
    header = (f"    {'name':<16} {'vr':>4}  {'type':<7} {'variability':<11} {'initial':<10} {'unit':<7} "
              f"{'start':>22}  description")
    for c in order:
        vs = by[c]
        if not vs:
            continue
        lines.append(f"  {c} ({len(vs)}):")
        lines.append(header)
        for v in vs:
            unit = v.unit or (v.declaredType.unit if v.declaredType is not None else None) or ""
            start = "" if v.start is None else str(v.start)
            lines.append(f"    {v.name:<16} {v.valueReference:>4}  {v.type:<7} {v.variability or '':<11} "
                         f"{v.initial or '':<10} {unit:<7} {start:>22}  {v.description or ''}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------


def add_build_arguments(b: argparse.ArgumentParser) -> None:
    """The build options, shared by ``python -m districtfr.fmus.build build`` and ``cosim fmu build``."""
    b.add_argument("-o", "--output", type=Path, default=None,
                   help="where to write the FMU (default fmus/<identifier>.fmu, fmus/<identifier>-fmi3.fmu)")
    b.add_argument("--force", action="store_true", help="rebuild even if up to date")
    b.add_argument("--cc", default=None, help="C compiler (default: $CC, gcc, cc, clang)")
    b.add_argument("--fmi-version", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    b.add_argument("--model", default=None, metavar="MODULE:FUNCTION",
                   help="a function returning the model spec to export (e.g. districtfr.fmus.vanderpol:model; "
                        "default: the plant's, see --plant)")
    b.add_argument("--measured-only", action="store_true",
                   help="declare the states as locals: the FMU's interface is inputs and measured outputs")


def run_build(args, spec=None) -> int:
    """Build from parsed :func:`add_build_arguments` options (the spec of ``--model``, else
    ``spec``); print what happened; exit code."""
    from districtfr.core.model import load_spec
    if args.model is not None or spec is None:
        if args.model is None:
            print("error: name the model to export: --model MODULE:FUNCTION", file=sys.stderr)
            return 2
        try:
            kw = {"measured_only": True} if args.measured_only else {}
            spec = load_spec(args.model, **kw)
        except (ValueError, TypeError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    out = args.output if args.output is not None else fmu_path(spec.identifier, args.fmi_version)
    try:
        reason = None if args.force else stale_reason(out, spec=spec, fmi_version=args.fmi_version)
        if not args.force and reason is None:
            print(f"{out}: up to date")
            return 0
        path = build_fmu(out, force=True, cc=args.cc, spec=spec, fmi_version=args.fmi_version)
    except (RuntimeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"built {path} (FMI {args.fmi_version}.0)" + (f" ({reason})" if reason else ""))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m districtfr.fmus.build build [options]`` | ``info PATH``."""
    ap = argparse.ArgumentParser(prog="python -m districtfr.fmus.build", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    add_build_arguments(sub.add_parser("build", help="build (or refresh) an FMU"))
    i = sub.add_parser("info", help="print an FMU's interface")
    i.add_argument("path", type=Path)
    args = ap.parse_args(argv)
    if args.command == "build":
        return run_build(args)
    print(fmu_info(args.path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
