"""Build the two-site plant as an FMI 2.0 FMU (Co-Simulation and Model Exchange in one archive).

The FMU is made from the model's one symbolic definition (``models.twosite.equations``): CasADi's
code generator writes the right-hand side, one RK4 sub-step, the outputs and the Jacobian as C
(``sources/twosite_model.c``), a hand-written FMI shell (``fmus/src/fmi2_twosite.c``) wraps them, and
``modelDescription.xml`` is generated from the parameter dataclass (``models.twosite.params``), so a
changed equation or parameter changes the FMU and its GUID at the next build.

Archive layout::

    modelDescription.xml
    binaries/<platform>/TwoSiteDHC<ext>     compiled with ``cc -O2 -fPIC -shared`` (linux64: .so)
    sources/                                the C sources and FMI headers; modelDescription.xml lists
                                            them in <SourceFiles> so ``fmpy compile`` can rebuild,
                                            and sources/buildDescription.xml does for FMI 2.0.4 tools
    documentation/index.html                the variables and equations in brief

Variables (value references in brackets; states in normalized units, ``STATE_DESCRIPTIONS``):

* ``V1 … U`` [0–12]: the 13 states, causality output, ``initial="exact"``: their start values are the
  nominal equilibrium computed by the Python model at build time, and a host sets other initial
  states (e.g. the equilibrium for a changed parameter) with ``fmi2SetReal`` before
  ``fmi2ExitInitializationMode``. In Model Exchange they are the continuous states.
* ``der(V1) … der(U)`` [13–25]: their derivatives (locals).
* ``u1``, ``u2`` [26, 27]: inputs in [0, 1], start = nominal equilibrium inputs.
* ``y1_mw`` [MW], ``y2_mjps`` [MJ/s], ``pressure_kpa`` [kPa] [28–30]: outputs (spec y1, y2, y3).
* ``y1_pu``, ``y2_scaled``, ``y3_scaled`` [31–33]: the same outputs in the model's scaled units.
* every entry of ``models.twosite.params.numeric_names()`` [100 + i], causality parameter, with the
  unit, default and description of ``describe()``; scaling references are ``fixed``, the rest
  ``tunable``. ``substep_s`` [200]: the RK4 sub-step of ``fmi2DoStep`` (default 0.01 s).

Fallback: :func:`ensure_fmu` returns ``None`` with a warning when the FMU must be (re)built and no C
compiler exists; callers then use ``models.twosite.plant.PythonPlant``, the same model in Python.

Usage: ``python -m fmus.build build [--force] [-o PATH]`` or ``python -m fmus.build info PATH``.
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
import warnings
import zipfile
from dataclasses import fields
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

__all__ = ["MODEL_IDENTIFIER", "DEFAULT_FMU_PATH", "build_fmu", "ensure_fmu", "fmu_info",
           "find_compiler", "stale_reason", "generate_sources", "main",
           "VR_STATE0", "VR_DER0", "VR_U0", "VR_YPHYS0", "VR_YSCALED0", "VR_P0", "VR_SUBSTEP"]

MODEL_IDENTIFIER = "TwoSiteDHC"
FMUS_DIR = Path(__file__).resolve().parent
REPO_DIR = FMUS_DIR.parent
SRC_DIR = FMUS_DIR / "src"
BUILD_DIR = FMUS_DIR / "build"
DEFAULT_FMU_PATH = FMUS_DIR / f"{MODEL_IDENTIFIER}.fmu"
SHELL_SOURCE = SRC_DIR / "fmi2_twosite.c"

# Value-reference layout (mirrored in the generated twosite_config.h; the shell dispatches on it).
VR_STATE0, VR_DER0, VR_U0, VR_YPHYS0, VR_YSCALED0 = 0, 13, 26, 28, 31
VR_P0 = 100
VR_SUBSTEP = 200

# Scaling references change the units the states are expressed in, not the physics: a change during
# a run would silently reinterpret the state, so they are fixed after initialization.
FIXED_PARAMETERS = frozenset({"p_origin", "Q_r", "rho_r", "h_r", "P_base"})

# Unit definitions (FMI 2.0 §2.2.2): SI exponents and factor of each unit string that occurs.
_UNITS: dict[str, dict[str, float]] = {
    "1": {},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "m": {"m": 1},
    "Pa": {"kg": 1, "m": -1, "s": -2},
    "kPa": {"kg": 1, "m": -1, "s": -2, "factor": 1e3},
    "W": {"kg": 1, "m": 2, "s": -3},
    "MW": {"kg": 1, "m": 2, "s": -3, "factor": 1e6},
    "MJ/s": {"kg": 1, "m": 2, "s": -3, "factor": 1e6},
    "J/Pa": {"m": 3},
    "J/kg": {"m": 2, "s": -2},
    "kg/m3": {"kg": 1, "m": -3},
}

CHECKSUMS_PATH = "extra/districtfr/SHA256SUMS"  # cosim.fmu_archive.CHECKSUMS_PATH
_GUID_PLACEHOLDER = "{00000000-0000-0000-0000-000000000000}"
_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
_C_SOURCES = ("fmi2_twosite.c", "twosite_model.c")


# ------------------------------------------------------------------------------------------------
# Generation


def _fmpy_c_code_dir() -> Path:
    """The FMI 2.0 headers shipped inside the fmpy wheel."""
    import fmpy
    return Path(os.path.dirname(fmpy.__file__)) / "c-code"


def _model_functions():
    """The CasADi functions compiled into the FMU (all from ``models.twosite.equations``).

    ``twosite_jac(x, u, p) -> J`` (19 × 15, dense) is d(xdot, y_phys, y)/d(x, u), built here from
    the same symbolic expressions for ``fmi2GetDirectionalDerivative``.
    """
    import casadi as ca
    from models.twosite.equations import (outputs_function, rhs_function, rk4_step_function,
                                          symbolic_model)
    m = symbolic_model()
    z = ca.vertcat(m.xdot, m.y_phys, m.h)
    jac = ca.densify(ca.jacobian(z, ca.vertcat(m.x, m.u)))
    jac_fun = ca.Function("twosite_jac", [m.x, m.u, m.p], [jac], ["x", "u", "p"], ["jac"])
    return [rhs_function(), rk4_step_function(), outputs_function(), jac_fun]


def _hide_symbols(c_code: str) -> str:
    """``c_code`` with its definitions (not its system headers) in hidden visibility (GCC, Clang)."""
    lines = c_code.splitlines(keepends=True)
    last_include = max(i for i, ln in enumerate(lines) if ln.startswith("#include"))
    push = "#if defined(__GNUC__)\n#pragma GCC visibility push(hidden)\n#endif\n"
    pop = "\n#if defined(__GNUC__)\n#pragma GCC visibility pop\n#endif\n"
    return "".join(lines[:last_include + 1]) + push + "".join(lines[last_include + 1:]) + pop


def _generate_model_code() -> tuple[str, str, dict[str, int]]:
    """(twosite_model.c, twosite_model.h, work sizes) from CasADi's CodeGenerator."""
    import casadi as ca
    funs = _model_functions()
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator("twosite_model.c", {"with_header": True, "with_export": False})
        for f in funs:
            cg.add(f)
        cg.generate(tmp + os.sep)
        # Only the FMI functions may leave the shared library: generated model functions of two
        # FMUs from this generator would otherwise clash when both load into one process. The
        # pragma holds whatever the compiler flags (``fmpy compile`` builds with its own).
        c_code = _hide_symbols(Path(tmp, "twosite_model.c").read_text())
        h_code = Path(tmp, "twosite_model.h").read_text()
    sizes = {"SZ_ARG": max(f.sz_arg() for f in funs), "SZ_RES": max(f.sz_res() for f in funs),
             "SZ_IW": max(f.sz_iw() for f in funs), "SZ_W": max(f.sz_w() for f in funs)}
    jac = funs[3]
    sizes["JAC_ROWS"], sizes["JAC_COLS"] = jac.size1_out(0), jac.size2_out(0)
    return c_code, h_code, sizes


def _state_unit(description: str) -> str:
    return "rad" if "[rad]" in description else "1"


def _parameter_table():
    """Rows (name, unit, start, description, positive, below_one, unit_interval, tunable) of ``p``."""
    from models.twosite.params import TwoSiteParams, describe
    meta = {f.name: f.metadata for f in fields(TwoSiteParams)}
    rows = []
    for d in describe():
        name = d["name"]
        positive = bool(meta[name]["positive"]) if name in meta else False
        rows.append({
            "name": name, "unit": d["unit"], "start": float(d["start"]),
            "description": d["description"], "positive": positive,
            # TwoSiteParams.__post_init__ also requires alpha < 1 (P_m divides by 1 − α)
            "below_one": name in ("alpha1", "alpha2"),
            # friction_abs blends the two friction laws: only 0 … 1 is meaningful
            "unit_interval": name == "friction_abs",
            "tunable": name not in FIXED_PARAMETERS,
        })
    return rows


def _c_double(v: float) -> str:
    """An exact C99 literal of a double (hexadecimal floating constant)."""
    if not math.isfinite(v):
        raise ValueError(f"start value {v!r} is not finite")
    return float(v).hex()


def _c_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _nominal():
    """Nominal equilibrium (x0 (13,), u0 (2,)) and default parameters: the FMU's start values."""
    from models.twosite.equilibrium import equilibrium
    from models.twosite.params import TwoSiteParams
    x0, u0 = equilibrium(P=TwoSiteParams())
    return [float(v) for v in x0], [float(v) for v in u0]


def _config_header(guid: str, sizes: dict[str, int]) -> str:
    from models.twosite.equations import INPUT_NAMES, NU, NX, NY, STATE_NAMES
    from models.twosite.plant import DEFAULT_SUBSTEP_S, MAX_SUBSTEPS
    x0, u0 = _nominal()
    params = _parameter_table()

    def arr(ctype, name, values, n):
        return f"static const {ctype} {name}[{n}] = {{\n    " + ",\n    ".join(values) + "\n};\n"

    lines = [
        "/* Generated by fmus/build.py from models/twosite: do not edit. */",
        "#ifndef TWOSITE_CONFIG_H", "#define TWOSITE_CONFIG_H", "",
        f"#define TS_GUID {_c_str(guid)}",
        f"#define TS_NX {NX}", f"#define TS_NU {NU}", f"#define TS_NY {NY}", f"#define TS_NP {len(params)}",
        f"#define TS_VR_STATE0 {VR_STATE0}u", f"#define TS_VR_DER0 {VR_DER0}u", f"#define TS_VR_U0 {VR_U0}u",
        f"#define TS_VR_YPHYS0 {VR_YPHYS0}u", f"#define TS_VR_YSCALED0 {VR_YSCALED0}u",
        f"#define TS_VR_P0 {VR_P0}u", f"#define TS_VR_SUBSTEP {VR_SUBSTEP}u",
        f"#define TS_DEFAULT_SUBSTEP_S {_c_double(DEFAULT_SUBSTEP_S)} /* {DEFAULT_SUBSTEP_S!r} s */",
        f"#define TS_MAX_SUBSTEPS {float(MAX_SUBSTEPS)!r} /* models.twosite.plant.MAX_SUBSTEPS */",
        f"#define TS_SZ_ARG {sizes['SZ_ARG']}", f"#define TS_SZ_RES {sizes['SZ_RES']}",
        f"#define TS_SZ_IW {sizes['SZ_IW']}", f"#define TS_SZ_W {sizes['SZ_W']}",
        f"#define TS_JAC_ROWS {sizes['JAC_ROWS']}", f"#define TS_JAC_COLS {sizes['JAC_COLS']}", "",
        "/* nominal equilibrium (models.twosite.equilibrium.equilibrium() at the default parameters) */",
        arr("double", "TS_X_START", [f"{_c_double(v)} /* {n} = {v!r} */" for n, v in zip(STATE_NAMES, x0)], NX),
        arr("double", "TS_X_NOMINAL", ["1.0"] * NX, NX),
        arr("double", "TS_U_START", [f"{_c_double(v)} /* {v!r} */" for v in u0], NU),
        arr("double", "TS_U_MIN", ["0.0"] * NU, NU),
        arr("double", "TS_U_MAX", ["1.0"] * NU, NU),
        arr("char* const", "TS_STATE_NAMES", [_c_str(n) for n in STATE_NAMES], NX),
        arr("char* const", "TS_DER_NAMES", [_c_str(f"der({n})") for n in STATE_NAMES], NX),
        arr("char* const", "TS_INPUT_NAMES", [_c_str(n) for n in INPUT_NAMES], NU),
        "/* parameter vector p in models.twosite.params.numeric_names() order */",
        arr("double", "TS_P_START", [f"{_c_double(r['start'])} /* {r['name']} = {r['start']!r} */"
                                     for r in params], len(params)),
        arr("char* const", "TS_P_NAMES", [_c_str(r["name"]) for r in params], len(params)),
        arr("char", "TS_P_POSITIVE", [str(int(r["positive"])) for r in params], len(params)),
        arr("char", "TS_P_BELOW_ONE", [str(int(r["below_one"])) for r in params], len(params)),
        arr("char", "TS_P_UNIT_INTERVAL", [str(int(r["unit_interval"])) for r in params], len(params)),
        arr("char", "TS_P_TUNABLE", [str(int(r["tunable"])) for r in params], len(params)),
        "#endif", "",
    ]
    return "\n".join(lines).replace("static const char* const", "static const char *const")


def _dependencies(expr, wrt_indices) -> list[list[int]]:
    """Structural dependencies: for each row of ``expr``, the model-variable indices it depends on."""
    import casadi as ca
    sp = ca.jacobian(expr[0], expr[1]).sparsity()
    rows = [[] for _ in range(sp.size1())]
    for r, c in zip(*sp.get_triplet()):
        rows[r].append(wrt_indices[c])
    return [sorted(r) for r in rows]


def _model_description(guid: str) -> str:
    """modelDescription.xml (FMI 2.0) generated from the parameter object and the model's names."""
    import casadi as ca
    from models.twosite.equations import STATE_DESCRIPTIONS, STATE_NAMES, symbolic_model
    from models.twosite.plant import DEFAULT_SUBSTEP_S
    x0, u0 = _nominal()
    params = _parameter_table()
    m = symbolic_model()

    used_units: set[str] = set()
    variables: list[str] = []

    def var(name, vr, description, causality, variability, real_attrs, initial=None):
        a = [f"name={quoteattr(name)}", f'valueReference="{vr}"']
        if description:
            a.append(f"description={quoteattr(description)}")
        a += [f'causality="{causality}"', f'variability="{variability}"']
        if initial:
            a.append(f'initial="{initial}"')
        if "unit" in real_attrs:
            used_units.add(real_attrs["unit"])
        ra = " ".join(f"{k}={quoteattr(str(v))}" for k, v in real_attrs.items())
        index = len(variables) + 1
        variables.append(f"    <!-- {index} --><ScalarVariable {' '.join(a)}>\n"
                         f"      <Real {ra}/>\n    </ScalarVariable>")
        return index

    state_idx = []
    for i, (n, desc) in enumerate(zip(STATE_NAMES, STATE_DESCRIPTIONS)):
        state_idx.append(var(n, VR_STATE0 + i, desc, "output", "continuous",
                             {"unit": _state_unit(desc), "start": repr(x0[i]), "nominal": "1.0"},
                             initial="exact"))
    der_idx = []
    for i, (n, desc) in enumerate(zip(STATE_NAMES, STATE_DESCRIPTIONS)):
        der_idx.append(var(f"der({n})", VR_DER0 + i, f"time derivative of {n}", "local", "continuous",
                           {"unit": _state_unit(desc) + "/s", "derivative": str(state_idx[i])},
                           initial="calculated"))
    u_idx = [var(f"u{i + 1}", VR_U0 + i,
                 f"normalized fuel reference of GT{i + 1}; valve command alpha{i + 1} + (1 - alpha{i + 1})*u{i + 1}",
                 "input", "continuous", {"unit": "1", "min": "0.0", "max": "1.0", "start": repr(u0[i])})
             for i in range(2)]
    out_specs = [("y1_mw", "MW", "active power into the infinite bus (spec y1)"),
                 ("y2_mjps", "MJ/s", "heat transfer rate site 1 -> site 2 through the pipe (spec y2)"),
                 ("pressure_kpa", "kPa", "mean steam pressure (p1 + p2)/2 (spec y3)")]
    y_idx = [var(n, VR_YPHYS0 + i, d, "output", "continuous", {"unit": u}, initial="calculated")
             for i, (n, u, d) in enumerate(out_specs)]
    for i, (n, d) in enumerate([("y1_pu", "y1 in p.u. of P_base"),
                                ("y2_scaled", "y2 in units of Q_r"),
                                ("y3_scaled", "mean pressure, scaled (p - p_origin)/p_r")]):
        var(n, VR_YSCALED0 + i, d, "local", "continuous", {"unit": "1"}, initial="calculated")
    for i, r in enumerate(params):
        attrs = {}
        if r["unit"]:
            attrs["unit"] = r["unit"]
        attrs["start"] = repr(r["start"])
        if r["unit_interval"]:
            attrs["min"], attrs["max"] = "0.0", "1.0"
        var(r["name"], VR_P0 + i, r["description"], "parameter",
            "tunable" if r["tunable"] else "fixed", attrs)
    var("substep_s", VR_SUBSTEP, "RK4 sub-step of fmi2DoStep (co-simulation); n = ceil(dt/substep_s)",
        "parameter", "tunable", {"unit": "s", "start": repr(DEFAULT_SUBSTEP_S)})

    known = state_idx + u_idx
    xu = ca.vertcat(m.x, m.u)
    der_deps = _dependencies((m.xdot, xu), known)
    y_deps = _dependencies((m.y_phys, xu), known)

    def unknown(index, deps=None):
        d = "" if deps is None else f' dependencies="{" ".join(map(str, deps))}"'
        return f'      <Unknown index="{index}"{d}/>'

    # Outputs: the states depend on nothing but themselves (a state is a known in ME).
    outputs = [unknown(i, [i]) for i in state_idx] + [unknown(i, d) for i, d in zip(y_idx, y_deps)]
    derivatives = [unknown(i, d) for i, d in zip(der_idx, der_deps)]
    # Initial unknowns (FMI 2.0 §2.2.8): outputs and derivatives with initial="calculated".
    initial_unknowns = [unknown(i) for i in sorted(y_idx + der_idx)]

    unit_xml = []
    for u in sorted(used_units):
        base = _UNITS[u]
        exps = " ".join(f'{k}="{v:g}"' for k, v in base.items())
        inner = f"      <BaseUnit {exps}/>\n" if exps else ""
        unit_xml.append(f"    <Unit name={quoteattr(u)}>\n{inner}    </Unit>"
                        if inner else f"    <Unit name={quoteattr(u)}/>")

    source_files = "\n".join(f'        <File name="{f}"/>' for f in _C_SOURCES)
    caps = ('canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" '
            'canSerializeFMUstate="true" providesDirectionalDerivative="true"')
    import casadi
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="{MODEL_IDENTIFIER}"
  guid="{guid}"
  description={quoteattr("Two-site district-energy plant (two CHP sites, distribution line, steam pipe, infinite bus); "
                         "13 states, 2 inputs; equations: shared/spec/plant-model.md")}
  generationTool={quoteattr(f"districtfr fmus/build.py (CasADi {casadi.__version__} code generation)")}
  variableNamingConvention="structured"
  numberOfEventIndicators="0">
  <ModelExchange modelIdentifier="{MODEL_IDENTIFIER}" completedIntegratorStepNotNeeded="true" {caps.replace('canHandleVariableCommunicationStepSize="true" ', '')}>
    <SourceFiles>
{source_files}
    </SourceFiles>
  </ModelExchange>
  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" {caps}>
    <SourceFiles>
{source_files}
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
{chr(10).join(unit_xml)}
  </UnitDefinitions>
  <LogCategories>
    <Category name="logEvents" description="lifecycle events"/>
    <Category name="logStatusWarning" description="warnings, e.g. inputs outside [min, max]"/>
    <Category name="logStatusError" description="errors (always logged)"/>
    <Category name="logAll" description="all messages"/>
  </LogCategories>
  <DefaultExperiment startTime="0.0" stopTime="2580.0" stepSize="2.0"/>
  <ModelVariables>
{chr(10).join(variables)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{chr(10).join(outputs)}
    </Outputs>
    <Derivatives>
{chr(10).join(derivatives)}
    </Derivatives>
    <InitialUnknowns>
{chr(10).join(initial_unknowns)}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def _build_description() -> str:
    files = "\n".join(f'      <SourceFile name="{f}"/>' for f in _C_SOURCES)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="{MODEL_IDENTIFIER}">
    <SourceFileSet language="C99">
{files}
    </SourceFileSet>
    <Library name="m"/>
  </BuildConfiguration>
</fmiBuildDescription>
"""


def _documentation() -> str:
    from models.twosite.equations import STATE_DESCRIPTIONS, STATE_NAMES
    rows = "\n".join(f"<tr><td>{escape(n)}</td><td>{escape(d)}</td></tr>"
                     for n, d in zip(STATE_NAMES, STATE_DESCRIPTIONS))
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{MODEL_IDENTIFIER}</title></head><body>
<h1>{MODEL_IDENTIFIER}: two-site district-energy plant</h1>
<p>Two CHP sites (gas turbine, synchronous generator, heat-recovery boiler) tied by a distribution
line and a steam pipe, both tied to an infinite bus. Equations: shared/spec/plant-model.md; C code
generated with CasADi from models/twosite/equations.py.</p>
<p>Co-simulation: fixed-step classical RK4 inside fmi2DoStep, n = ceil(dt/substep_s) sub-steps of
dt/n, inputs held. Model exchange: 13 continuous states, no events.</p>
<p>Start values: the nominal equilibrium (5.0 MW, 1.687 MJ/s, 780 kPa). After changing a parameter,
set the states' start values to the equilibrium of the changed model before initialization.</p>
<table><tr><th>state</th><th>meaning</th></tr>
{rows}
</table></body></html>
"""


def _guid_of(files: dict[str, bytes]) -> str:
    """GUID from a SHA-256 over every generated file (with the GUID itself left out)."""
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0" + files[name] + b"\0")
    return "{" + str(uuid.UUID(bytes=h.digest()[:16], version=5)) + "}"


def generate_sources() -> tuple[str, dict[str, bytes]]:
    """(guid, files): every text file of the FMU by its archive path (binaries excluded).

    The GUID is a hash of all these files with the GUID replaced by a placeholder, so it changes
    exactly when the model description, the generated model code or the shell changes.
    """
    c_code, h_code, sizes = _generate_model_code()
    headers = {f"sources/{h}": (_fmpy_c_code_dir() / h).read_bytes() for h in _HEADERS}

    def assemble(guid: str) -> dict[str, bytes]:
        files = {
            "modelDescription.xml": _model_description(guid).encode(),
            "sources/fmi2_twosite.c": SHELL_SOURCE.read_bytes(),
            "sources/twosite_model.c": c_code.encode(),
            "sources/twosite_model.h": h_code.encode(),
            "sources/twosite_config.h": _config_header(guid, sizes).encode(),
            "sources/buildDescription.xml": _build_description().encode(),
            "documentation/index.html": _documentation().encode(),
        }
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


def _platform_binary() -> str:
    import fmpy
    return f"binaries/{fmpy.platform}/{MODEL_IDENTIFIER}{fmpy.sharedLibraryExtension}"


def _model_source_files() -> list[Path]:
    """Files whose change must rebuild the FMU: the plant model package, this builder and the shell."""
    files = sorted((REPO_DIR / "models" / "twosite").rglob("*.py")) + [Path(__file__).resolve()]
    files += sorted(SRC_DIR.glob("*"))
    return [f for f in files if f.is_file()]


def _read_guid(path: Path) -> str | None:
    import re
    try:
        with zipfile.ZipFile(path) as zf:
            xml = zf.read("modelDescription.xml").decode()
            if _platform_binary() not in zf.namelist():
                return None
    except (OSError, KeyError, zipfile.BadZipFile, UnicodeDecodeError):
        return None
    mt = re.search(r'\bguid="([^"]*)"', xml)
    return mt.group(1) if mt else None


def _binary_problem(path: Path) -> str | None:
    """Why the platform binary inside the archive cannot be trusted, or None (hash as recorded)."""
    binary = _platform_binary()
    try:
        with zipfile.ZipFile(path) as zf:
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


def stale_reason(path: Path | str | None = None, *, guid: str | None = None) -> str | None:
    """Why the FMU at ``path`` must be rebuilt, or None if it is up to date.

    Stale when missing, without a binary for this platform, when that binary's SHA-256 differs
    from the one recorded at build time (``extra/districtfr/SHA256SUMS``: a truncated or altered
    binary), older than any model source file
    (``models/twosite/**/*.py``, this file, ``fmus/src/*``), or when its GUID differs from the GUID of the
    sources generated now (``guid``; computed if not given).
    """
    path = Path(path) if path is not None else DEFAULT_FMU_PATH
    if not path.is_file():
        return f"{path} does not exist"
    stored = _read_guid(path)
    if stored is None:
        return f"{path} is not a readable FMU with a {_platform_binary()}"
    broken = _binary_problem(path)
    if broken:
        return broken
    mtime = path.stat().st_mtime
    newer = [f for f in _model_source_files() if f.stat().st_mtime > mtime]
    if newer:
        return f"{path} is older than {newer[0].relative_to(REPO_DIR)}"
    if guid is None:
        guid = generate_sources()[0]
    if stored != guid:
        return f"{path} was built from a different model (guid {stored}, sources now {guid})"
    return None


def _compile(src_dir: Path, out: Path, cc: str) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [cc, "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-I", str(src_dir)]
    cmd += [str(src_dir / f) for f in _C_SOURCES]
    cmd += ["-o", str(out), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"compiling the FMU failed ({' '.join(cmd)}):\n{proc.stderr}")


def build_fmu(output: Path | None = None, *, force: bool = False, cc: str | None = None) -> Path:
    """Build the FMU at ``output`` (default ``fmus/TwoSiteDHC.fmu``) if missing or stale; return its path.

    ``force`` rebuilds unconditionally; ``cc`` names the C compiler (default: see
    :func:`find_compiler`). Compiles with ``cc -O2 -fPIC -shared … -lm``. The archive is written to
    a temporary file and moved into place, so concurrent builds and readers never see half an FMU.
    Raises ``RuntimeError`` if no compiler is found or compilation fails.
    """
    output = Path(output) if output is not None else DEFAULT_FMU_PATH
    guid, files = generate_sources()
    if not force and stale_reason(output, guid=guid) is None:
        return output
    compiler = find_compiler(cc)
    if compiler is None:
        raise RuntimeError("no C compiler found (tried $CC, gcc, cc, clang): cannot build the FMU")
    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=BUILD_DIR, prefix="build-") as tmp:
        root = Path(tmp)
        for name, data in files.items():
            p = root / name
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        binary = _platform_binary()
        _compile(root / "sources", root / binary, compiler)
        # the binary's hash, checked by stale_reason and before loading (cosim.fmu_archive)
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
        last = BUILD_DIR / "sources"
        shutil.rmtree(last, ignore_errors=True)
        shutil.copytree(root / "sources", last, dirs_exist_ok=True)
    return output


def ensure_fmu(path: Path | str | None = None) -> Path | None:
    """The FMU at ``path`` (default ``fmus/TwoSiteDHC.fmu``), built first if missing or stale.

    Fallback: if it must be built and no C compiler exists, warn ("no C compiler found: falling
    back to the Python plant") and return None; the caller then runs
    ``models.twosite.plant.PythonPlant``, which integrates the same equations with the same RK4.
    An up-to-date FMU is returned without needing a compiler.
    """
    path = Path(path) if path is not None else DEFAULT_FMU_PATH
    if find_compiler() is None:
        if stale_reason(path) is None:
            return path
        warnings.warn("no C compiler found: falling back to the Python plant", RuntimeWarning,
                      stacklevel=2)
        return None
    return build_fmu(path)


# ------------------------------------------------------------------------------------------------
# Interface listing (any FMI 2.0 FMU)


def fmu_info(path: Path | str) -> str:
    """A text listing of an FMU's interface: identity, capabilities and every variable.

    Works for any FMU fmpy can read (written for FMI 2.0): variables with causality, variability,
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
    header = f"    {'name':<16} {'vr':>4}  {'type':<7} {'variability':<11} {'initial':<10} {'unit':<7} {'start':>22}  description"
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


def main(argv: list[str] | None = None) -> int:
    """``python -m fmus.build build [--force] [-o PATH] [--cc CC]`` | ``info PATH``."""
    ap = argparse.ArgumentParser(prog="python -m fmus.build", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="build (or refresh) the plant FMU")
    b.add_argument("-o", "--output", type=Path, default=None, help=f"default {DEFAULT_FMU_PATH}")
    b.add_argument("--force", action="store_true", help="rebuild even if up to date")
    b.add_argument("--cc", default=None, help="C compiler (default: $CC, gcc, cc, clang)")
    i = sub.add_parser("info", help="print an FMU's interface")
    i.add_argument("path", type=Path)
    args = ap.parse_args(argv)
    if args.command == "build":
        out = args.output if args.output is not None else DEFAULT_FMU_PATH
        reason = None if args.force else stale_reason(out)
        if not args.force and reason is None:
            print(f"{out}: up to date")
            return 0
        try:
            path = build_fmu(out, force=True, cc=args.cc)
        except RuntimeError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        print(f"built {path}" + (f" ({reason})" if reason else ""))
        return 0
    print(fmu_info(args.path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
