"""The layering of the house: each floor is a package, and no import points up.

    core                       the contract, schema, errors, units, cache, native calls
      ↑
    models, cosim.market       plant packages (physics + their description objects); markets
      ↑
    controllers, fmus,         decide u; export a model as an FMU; drive an FMU as a plant
    cosim.plants
      ↑
    cosim.loop                 measure → estimate → decide → supervise → apply → advance → record
      ↑
    cosim                      one run: scenario files, preparation, scoring, figures
      ↑
    cosim.studies              many runs: sweeps, capacity, robustness
      ↑
    cosim.bench, cosim.api     the speed figures (of runs and of studies); the Python API
      ↑
    cosim.cli                  the ``cosim`` command

Checks that can fail independently:

* every module imports alone, in an interpreter where no other module of the project has been
  imported before it (so no module works only because another one happened to load first);
* the static import graph (every ``import``, at module level and inside functions) has no arrow from
  a lower floor to a higher one, none between packages of one floor, and no cycle;
* only model packages and controllers know a concrete plant (``districtfr.models.<plant>``);
* every import names the installed namespace (``districtfr.…``), never a folder of the checkout;
* ``pyproject.toml`` lists every package of the tree.
"""
from __future__ import annotations

import ast
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NS = "districtfr"
#: the top-level folders and the name each has in the installed namespace
FOLDERS = ("core", "models", "controllers", "fmus", "cosim")

#: floor of each package; a module is on the floor of the longest package name that contains it
FLOORS = {
    "districtfr.core": 0,
    "districtfr.models": 1,
    "districtfr.cosim.market": 1,
    "districtfr.controllers": 2,
    "districtfr.fmus": 2,
    "districtfr.cosim.plants": 2,
    "districtfr.cosim.loop": 3,
    "districtfr.cosim": 4,
    "districtfr.cosim.studies": 5,
    "districtfr.cosim.bench": 6,
    "districtfr.cosim.api": 6,
    "districtfr.cosim.cli": 7,
}
#: packages that may import a concrete plant package (``districtfr.models.<plant>``)
KNOWS_PLANTS = ("districtfr.models", "districtfr.controllers")
def package_of(module: str) -> str:
    best = max((p for p in FLOORS if module == p or module.startswith(p + ".")), key=len, default=None)
    assert best is not None, f"{module}: on no floor (add its package to FLOORS)"
    return best


def project_modules() -> dict[str, Path]:
    mods = {}
    for top in FOLDERS:
        for p in sorted((REPO / top).rglob("*.py")):
            if "build" in p.relative_to(REPO / top).parts:
                continue
            name = ".".join((NS,) + p.relative_to(REPO).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = p
    return mods


def _imports(m: str, p: Path):
    """(line, imported dotted name) of every import in module ``m`` (file ``p``), relative ones resolved."""
    pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
    for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            for a in node.names:
                yield node.lineno, f"{base}.{a.name}"


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module → project modules it imports (packages' ``__init__`` resolved to the package)."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for _, n in _imports(m, p):
            r = resolve(n)
            if r is not None and r != m:
                graph[m].add(r)
    return graph


def test_every_package_has_a_floor_and_the_floors_hold():
    mods = project_modules()
    graph = import_graph(mods)
    bad = []
    for m, deps in sorted(graph.items()):
        pm = package_of(m)
        for d in sorted(deps):
            pd = package_of(d)
            if pd == pm or pm.startswith(pd + "."):
                continue    # within a package, or a package's module using its own parent package
            if FLOORS[pd] > FLOORS[pm]:
                bad.append(f"{m} (floor {FLOORS[pm]}) imports {d} (floor {FLOORS[pd]}): points up")
            elif FLOORS[pd] == FLOORS[pm]:
                bad.append(f"{m} imports {d}: two packages of floor {FLOORS[pm]}")
    assert not bad, "imports against the floors:\n" + "\n".join(bad)


def test_only_models_and_controllers_know_a_concrete_plant():
    mods = project_modules()
    plants = {m for m in mods if m.count(".") >= 2 and m.startswith("districtfr.models.")}
    graph = import_graph(mods)
    bad = [f"{m} imports {d}" for m, deps in sorted(graph.items())
           if not m.startswith(KNOWS_PLANTS) for d in sorted(deps) if d in plants]
    assert not bad, "\n".join(bad)


def test_imports_name_the_installed_namespace():
    """``import cosim`` would work from the top of a checkout and nowhere else."""
    bad = []
    for m, p in project_modules().items():
        for line, n in _imports(m, p):
            if n.split(".")[0] in FOLDERS:
                bad.append(f"{p.relative_to(REPO)}:{line}: {n}")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph = import_graph(project_modules())
    # a cycle exists iff a depth-first search meets a module that is still on its path
    state: dict[str, int] = {}
    cycles = []

    def visit(m, path):
        state[m] = 1
        path.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(path[path.index(d):] + [d])
            elif d not in state:
                visit(d, path)
        path.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_pyproject_lists_every_package():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {m for m, p in project_modules().items() if p.name == "__init__.py"}
    assert listed == on_disk, (f"missing from pyproject: {sorted(on_disk - listed)}; "
                               f"listed but not on disk: {sorted(listed - on_disk)}")


_IMPORT_EACH_ALONE = r"""
import importlib, json, sys, traceback
names = json.loads(sys.argv[1])
failed = {}
for name in names:
    # forget every module of the project: the next one is imported as if it were the first
    for loaded in [k for k in sys.modules if k == "districtfr" or k.startswith("districtfr.")]:
        del sys.modules[loaded]
    try:
        importlib.import_module(name)
    except BaseException:
        failed[name] = traceback.format_exc(limit=3)
print(json.dumps(failed))
"""


@pytest.mark.slow
def test_every_module_imports_alone():
    """One interpreter for all modules (third-party libraries stay loaded, which is what keeps it
    fast); before each import every module of the project is removed from ``sys.modules``. Run from
    outside the checkout, so that only the installed namespace can be imported."""
    names = sorted(n for n in project_modules() if not n.endswith("__main__"))
    out = subprocess.run([sys.executable, "-c", _IMPORT_EACH_ALONE, json.dumps(names)],
                         cwd=REPO.parent, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    failed = json.loads(out.stdout.strip().splitlines()[-1])
    assert not failed, "\n".join(f"{k}:\n{v}" for k, v in failed.items())
