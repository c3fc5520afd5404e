"""``pip install .`` (not editable) and ``cosim run`` from a foreign working directory: the scenarios
and the FMU's C sources come with the package, the FMU is built in the user cache, the shared data
are found through DISTRICTFR_SHARED_DATA.

The wheel is built from a copy of the source tree without build isolation and installed with
``--no-deps --no-index`` into a fresh virtual environment that sees this environment's
site-packages (for numpy, casadi, fmpy, …) but not its editable install of the project."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from districtfr.core.paths import shared_data_dir

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
_TREE = ("pyproject.toml", "README.md", "LICENSE", "core", "cosim", "models", "controllers", "fmus", "scenarios",
         "studies")
_SKIP = shutil.ignore_patterns("__pycache__", "*.pyc", "*.fmu", "build", "*.so", "*.egg-info")


def _sh(cmd, **kw) -> subprocess.CompletedProcess:
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=600, **kw)
    assert res.returncode == 0, f"{cmd}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX venv layout")
def test_pip_install_then_cosim_run_from_a_foreign_directory(tmp_path):
    pytest.importorskip("wheel", reason="building the wheel without isolation needs the wheel package")
    if not shared_data_dir().is_dir():
        pytest.skip("no shared data directory")
    src = tmp_path / "src"
    src.mkdir()
    for name in _TREE:
        (shutil.copytree(ROOT / name, src / name, ignore=_SKIP) if (ROOT / name).is_dir()
         else shutil.copy2(ROOT / name, src / name))
    _sh([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-index", "--no-build-isolation", "-q",
         "-w", tmp_path / "dist", src])
    (wheel,) = (tmp_path / "dist").glob("districtfr-*.whl")
    import zipfile
    with zipfile.ZipFile(wheel) as zf:   # one import namespace: nothing named models, cosim, … at the top
        tops = {n.split("/")[0] for n in zf.namelist()}
    assert {t for t in tops if not t.startswith("districtfr-")} == {"districtfr"}, sorted(tops)
    with zipfile.ZipFile(wheel) as zf:   # the licence and the studies travel with it
        names = zf.namelist()
    assert any(n.endswith(".dist-info/licenses/LICENSE") or n.endswith(".dist-info/LICENSE") for n in names), names
    assert any(n.endswith("share/districtfr/studies/capability.toml") for n in names)

    venv = tmp_path / "venv"
    _sh([sys.executable, "-m", "venv", "--without-pip", venv])
    py = venv / "bin" / "python"
    site = Path(_sh([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    # this environment's packages, behind the venv's own (a plain path entry: the .pth files there,
    # among them the editable install's finder, are not processed)
    deps = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    (site / "_districtfr_test_deps.pth").write_text("\n".join(deps) + "\n")
    _sh([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "-q", wheel])

    cwd, cache = tmp_path / "elsewhere", tmp_path / "cache"
    cwd.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "COSIM_TRACEBACK")}
    env.update(DISTRICTFR_CACHE=str(cache), DISTRICTFR_SHARED_DATA=str(shared_data_dir()))
    where = _sh([py, "-c", "import districtfr.cosim, districtfr.fmus.build as b; "
                      "print(districtfr.cosim.__file__); print(b.fmu_path('TwoSiteDHC'))"],
                cwd=cwd, env=env).stdout.split()
    assert Path(where[0]).is_relative_to(venv), where   # the installed copy, not the source tree
    assert Path(where[1]) == cache / "districtfr" / "fmu" / "TwoSiteDHC.fmu"

    res = _sh([venv / "bin" / "cosim", "run", "open_loop.toml", "--set", "run.duration_s=-160", "--quiet",
               "--no-figures"], cwd=cwd, env=env)
    assert "open_loop: complete, 10 steps" in res.stdout, res.stdout
    assert (cache / "districtfr" / "fmu" / "TwoSiteDHC.fmu").is_file()   # built in the user cache
    (run_dir,) = (cwd / "runs").iterdir()                                # results in the working directory
    assert (run_dir / "trajectory.csv").is_file()
    assert '"kind": "fmu"' in (run_dir / "metadata.json").read_text()    # the FMU, not the fallback
    assert not list(Path(where[0]).parents[1].rglob("*.fmu"))            # nothing built into the install
