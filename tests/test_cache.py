"""Fault injection on the compiled-code cache: corrupt entries are rebuilt, planted ones refused."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from districtfr.core.cache import CacheError, build_shared, entry_path, file_sha256

REPO = Path(__file__).resolve().parents[1]
needs_cc = pytest.mark.skipif(shutil.which(os.environ.get("CC", "gcc")) is None and shutil.which("cc") is None,
                              reason="no C compiler")

# a tiny function, compiled through the same path as the controller's linearization
LOAD = r"""
import sys
sys.path.insert(0, {repo!r})
import casadi as ca
from districtfr.core.native import compile_function
x = ca.SX.sym("x", 2)
f = ca.Function("cache_probe", [x], [ca.sin(x[0]) * x[1] + 3.0])
g = compile_function(f, kind="ltv_mpc", flags=("-O1",))
print("external" if g.class_name() == "External" else "vm", float(g([0.5, 2.0])))
"""


def _load(cache: Path):
    env = {**os.environ, "DISTRICTFR_CACHE": str(cache), "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-c", LOAD.format(repo=str(REPO))], env=env,
                          capture_output=True, text=True, timeout=300)


def _lib(cache: Path) -> Path:
    libs = list((cache / "districtfr" / "ltv_mpc").glob("cache_probe_*.so"))
    assert len(libs) == 1
    return libs[0]


@needs_cc
def test_a_truncated_library_is_detected_and_rebuilt_not_loaded(tmp_path):
    import math
    first = _load(tmp_path)
    assert first.returncode == 0, first.stderr
    kind, value = first.stdout.split()
    assert kind == "external" and float(value) == pytest.approx(math.sin(0.5) * 2.0 + 3.0, rel=1e-15)
    lib = _lib(tmp_path)
    good = file_sha256(lib)
    with open(lib, "r+b") as fh:   # what a full disk or a killed copy leaves
        fh.truncate(lib.stat().st_size // 3)
    second = _load(tmp_path)       # was: SIGBUS, nothing printed
    assert second.returncode == 0, second.stderr
    assert second.stdout.split() == first.stdout.split()
    assert "rebuilding" in second.stderr
    assert file_sha256(_lib(tmp_path)) == good


@needs_cc
def test_a_library_without_its_recorded_hash_is_not_loaded(tmp_path):
    src = "double probe(double x) { return 2.0 * x; }\n"
    lib = build_shared("ltv_mpc", "probe", src, ("-O1",))
    assert lib is not None and file_sha256(lib) in lib.with_name(lib.name + ".sha256").read_text()
    planted = b"\x7fELF not what was built"
    lib.with_name(lib.name + ".sha256").unlink()
    lib.write_bytes(planted)
    with pytest.warns(RuntimeWarning, match="no recorded hash"):
        again = build_shared("ltv_mpc", "probe", src, ("-O1",))
    assert again == lib and lib.read_bytes() != planted


def test_a_world_writable_cache_directory_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path))
    src = "double probe(double x) { return x; }\n"
    lib = entry_path("ltv_mpc", "probe", src, ("-O1",))
    lib.parent.mkdir(parents=True)
    lib.parent.chmod(0o777)                       # anyone may drop a library here
    lib.write_bytes(b"planted")
    with pytest.raises(CacheError, match="writable by others"):
        build_shared("ltv_mpc", "probe", src, ("-O1",))
    assert lib.read_bytes() == b"planted"         # refused: neither loaded nor touched


def test_a_planted_library_in_a_private_directory_is_refused_when_writable_by_others(tmp_path, monkeypatch):
    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path))
    src = "double probe(double x) { return x; }\n"
    lib = entry_path("ltv_mpc", "probe", src, ("-O1",))
    lib.parent.mkdir(parents=True, mode=0o700)
    lib.write_bytes(b"planted")
    lib.chmod(0o666)
    with pytest.raises(CacheError, match="library .* writable by others"):
        build_shared("ltv_mpc", "probe", src, ("-O1",))


def test_a_symlinked_cache_directory_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path))
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "districtfr").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(CacheError, match="symlink"):
        build_shared("ltv_mpc", "probe", "double probe(double x) { return x; }\n", ("-O1",))


def test_the_key_covers_source_flags_and_platform(tmp_path, monkeypatch):
    import platform
    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path))
    a = entry_path("k", "f", "int f;", ("-O1",))
    assert entry_path("k", "f", "int f; ", ("-O1",)) != a
    assert entry_path("k", "f", "int f;", ("-O2",)) != a
    monkeypatch.setattr(platform, "machine", lambda: "other-arch")
    assert entry_path("k", "f", "int f;", ("-O1",)) != a


def test_cli_reports_an_unsafe_cache_with_exit_2(tmp_path, monkeypatch, capsys):
    from districtfr.cosim.cli.main import main
    cache = tmp_path / "c"
    (cache / "districtfr").mkdir(parents=True)
    (cache / "districtfr").chmod(0o777)
    monkeypatch.setenv("DISTRICTFR_CACHE", str(cache))
    from districtfr.controllers.ltv_mpc import linearize
    linearize.horizon_function.cache_clear()
    try:
        rc = main(["run", str(REPO / "scenarios" / "fig6.toml"), "--plant", "python", "--check"])
    finally:
        linearize.horizon_function.cache_clear()
    assert rc == 2
    assert "writable by others" in capsys.readouterr().err
