"""The tests on every other Python the package declares (``python -m tests.other_pythons``).

The README's test command runs the whole suite on the interpreter that made ``.venv``, then this: for
each ``Programming Language :: Python :: 3.X`` classifier of ``pyproject.toml`` other than the running
interpreter's, it finds that interpreter on the machine (``python3.X`` on PATH, else under pyenv's
``versions/``), installs the package with its test extra into ``.venv-3.X`` and runs the tests of what
differs between interpreters there (:data:`PORTABILITY`: every module imported alone, the scenario and
schema parsing, the compiled controller code and its QP solvers, the FMU built and run through fmpy,
the plant, the loop, the records, the Python API), both interpreters at once. The whole suite on three
interpreters would not fit the CI budget; ``--full`` runs it. A declared version with no interpreter on
the machine is named, loudly, in the last lines; a failing install or test run is exit 1.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: the test files run on the other interpreters (module docstring)
PORTABILITY = ("test_layering.py", "test_schema.py", "test_scenario.py", "test_plant.py", "test_master.py",
               "test_condensed.py", "test_ltv_hot_path.py", "test_fmu.py", "test_records.py", "test_api.py")


def declared_versions() -> list[str]:
    meta = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    out = []
    for c in meta.get("classifiers", []):
        m = re.fullmatch(r"Programming Language :: Python :: (3\.\d+)", c)
        if m:
            out.append(m.group(1))
    return out


def find_interpreter(version: str) -> Path | None:
    """``python<version>`` that really is that version: on PATH (pyenv's shims answer for versions
    that are not active, then fail, so each candidate is asked), else in pyenv's versions folder."""
    cands = []
    on_path = shutil.which(f"python{version}")
    if on_path:
        cands.append(Path(on_path))
    root = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv")) / "versions"
    if root.is_dir():
        cands += sorted(root.glob(f"{version}.*/bin/python{version}"), reverse=True)
    for c in cands:
        try:
            got = subprocess.run([str(c), "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
                                 capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            continue
        if got.returncode == 0 and got.stdout.strip() == version:
            return c
    return None


def _one(v: str, py: Path, full: bool) -> tuple[str, bool, str]:
    """Install into .venv-<v> and run the tests there; (version, passed, everything it printed)."""
    venv = REPO / f".venv-{v}"
    t0 = time.perf_counter()
    log = [f"== Python {v} ({py}): installing into {venv.name}/"]
    steps = [[str(py), "-m", "venv", str(venv)],
             [str(venv / "bin" / "pip"), "install", "-q", "-e", f"{REPO}[test]"]]
    pytest = [str(venv / "bin" / "python"), "-m", "pytest", "-q", "-p", "no:cacheprovider"]
    if not full:
        pytest += [f"tests/{f}" for f in PORTABILITY]
    ok = True
    for cmd in steps:
        r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        if r.returncode != 0:
            log += [r.stdout[-4000:], r.stderr[-4000:], f"== Python {v}: {' '.join(cmd[:3])} … failed"]
            ok = False
            break
    if ok:
        log.append(f"== Python {v}: pytest {'(the whole suite)' if full else ' '.join(PORTABILITY)}")
        r = subprocess.run(pytest, cwd=REPO, capture_output=True, text=True)
        log += [r.stdout[-20000:], r.stderr[-4000:]]
        ok = r.returncode == 0
    log.append(f"== Python {v}: {'passed' if ok else 'FAILED'} in {time.perf_counter() - t0:.0f} s")
    return v, ok, "\n".join(x for x in log if x)


def main(argv=None) -> int:
    from concurrent.futures import ThreadPoolExecutor

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the whole suite, not only the portability tests")
    args = ap.parse_args(argv)
    here = "%d.%d" % sys.version_info[:2]
    missing, found = [], []
    for v in declared_versions():
        if v == here:
            continue
        py = find_interpreter(v)
        (missing.append(v) if py is None else found.append((v, py)))
    failed = []
    print(f"== other Pythons: {', '.join(v for v, _ in found) or 'none'} (this one: {here})", flush=True)
    # each a pip install and a pytest in its own venv, as subprocesses side by side
    with ThreadPoolExecutor(max_workers=max(1, len(found))) as ex:
        for v, ok, text in ex.map(lambda a: _one(*a, args.full), found):
            print(text, flush=True)
            if not ok:
                failed.append(v)
    for v in missing:
        print(f"!! NOT TESTED on Python {v} (declared in pyproject.toml): no python{v} on this machine", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
