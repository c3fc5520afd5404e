"""The layering of the house: physics ← contract ← controllers and plants ← the loop ← the application.

Two checks that can fail independently:

* every module imports alone, in an interpreter where no other module of the project has been
  imported before it (so no module works only because another one happened to load first);
* the static import graph (every ``import``, at module level and inside functions) has no arrow from
  a lower layer to a higher one and no cycle.
"""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("models", "controllers", "cosim", "fmus")

#: layer of each module (lower imports nothing above it); the first matching prefix wins
LAYERS = (
    ("models.contract", 1),
    ("models.schema", 1),
    ("models.twosite.plant", 2),       # a plant
    ("models", 0),                      # physics
    ("controllers", 2),
    ("fmus", 2),                        # builds the plant FMU from the physics
    ("cosim.fmu_plant", 2),            # a plant
    ("cosim.fmu_archive", 2),          # what the FMU plant reads its archive with
    ("cosim.interfaces", 1),           # re-export of the contract
    ("cosim.master", 3),                # the loop
    ("cosim", 4),                       # the application: scenarios, runs, recording, figures, CLI
)
LAYER_NAMES = {0: "physics", 1: "contract", 2: "controllers/plants", 3: "loop", 4: "application"}


def layer(module: str) -> int:
    for prefix, n in LAYERS:
        if module == prefix or module.startswith(prefix + "."):
            return n
    raise AssertionError(f"{module}: no layer assigned (add it to LAYERS)")


def project_modules() -> dict[str, Path]:
    mods = {}
    for top in PACKAGES:
        for p in sorted((REPO / top).rglob("*.py")):
            name = ".".join(p.relative_to(REPO).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = p
    return mods


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module → project modules it imports (packages' ``__init__`` resolved to the package)."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                names = [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for n in names:
                r = resolve(n)
                if r is not None and r != m:
                    graph[m].add(r)
    return graph


def test_no_import_points_up_the_layers_and_controllers_never_import_cosim():
    mods = project_modules()
    graph = import_graph(mods)
    up = [f"{m} ({LAYER_NAMES[layer(m)]}) imports {d} ({LAYER_NAMES[layer(d)]})"
          for m, deps in sorted(graph.items()) for d in sorted(deps) if layer(d) > layer(m)]
    assert not up, "imports against the layering:\n" + "\n".join(up)
    from_controllers = [f"{m} imports {d}" for m, deps in graph.items() if m.startswith("controllers")
                        for d in deps if d.split(".")[0] == "cosim"]
    assert not from_controllers, from_controllers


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


_IMPORT_EACH_ALONE = r"""
import importlib, json, sys, traceback
names = json.loads(sys.argv[1])
project = tuple(json.loads(sys.argv[2]))
failed = {}
for name in names:
    # forget every module of the project: the next one is imported as if it were the first
    for loaded in [k for k in sys.modules if k.split(".")[0] in project]:
        del sys.modules[loaded]
    try:
        importlib.import_module(name)
    except BaseException:
        failed[name] = traceback.format_exc(limit=3)
print(json.dumps(failed))
"""


def test_every_module_imports_alone():
    """One interpreter for all modules (third-party libraries stay loaded, which is what keeps it
    fast); before each import every module of the project is removed from ``sys.modules``."""
    names = sorted(project_modules())
    out = subprocess.run([sys.executable, "-c", _IMPORT_EACH_ALONE, json.dumps(names), json.dumps(PACKAGES)],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    failed = json.loads(out.stdout.strip().splitlines()[-1])
    assert not failed, "\n".join(f"{k}:\n{v}" for k, v in failed.items())
