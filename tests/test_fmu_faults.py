"""Broken and hostile plant FMUs: each is refused with a message naming the FMU and what to do,
before any of its native code runs where that is possible; at the command line, exit code 2.

The FMUs are made from the real plant FMU by rewriting one part of the archive (the binary, an
entry name, the GUID) — the faults a user meets with a half-copied, foreign or tampered file.
"""
from __future__ import annotations

import re
import zipfile
from pathlib import Path

import pytest

from districtfr.cosim.plants import archive as fmu_archive
from districtfr.cosim.plants.archive import FMUArchiveError, safe_extract
from districtfr.cosim.plants.fmu import FMUInterfaceError, FMUPlant
from districtfr.fmus import build as fb
from districtfr.models.twosite import PLANT
from tests.helpers import twosite_spec

BINARY = fb._platform_binary(twosite_spec().identifier)


def rewrite(src: Path, dst: Path, *, replace: dict[str, bytes | None] | None = None,
            add: dict[str, bytes] | None = None) -> Path:
    """Copy the archive ``src`` to ``dst``, replacing (or with None dropping) entries, adding others."""
    replace = replace or {}
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            if item.filename in replace:
                if replace[item.filename] is not None:
                    zout.writestr(item, replace[item.filename])
            else:
                zout.writestr(item, zin.read(item))
        for name, data in (add or {}).items():
            zout.writestr(name, data)
    return dst


def _read(path: Path, name: str) -> bytes:
    with zipfile.ZipFile(path) as zf:
        return zf.read(name)


def test_a_truncated_binary_inside_a_valid_zip_is_stale_and_refused(fmu_path, tmp_path):
    """The zip's own CRCs match (it was rewritten with the truncated file), so only the recorded
    SHA-256 can tell: stale_reason names it and FMUPlant refuses before dlopen (a truncated ELF
    can SIGBUS the process)."""
    half = _read(fmu_path, BINARY)[:20_000]
    bad = rewrite(fmu_path, tmp_path / "Trunc.fmu", replace={BINARY: half})
    assert "SHA-256" in fb.stale_reason(bad, spec=twosite_spec())
    with pytest.raises(FMUInterfaceError, match="SHA-256") as exc:
        FMUPlant(PLANT, bad)
    assert str(bad) in str(exc.value) and "rebuild" in str(exc.value)
    assert fb.stale_reason(fmu_path, spec=twosite_spec()) is None


def test_garbage_missing_and_foreign_binaries_are_named(fmu_path, tmp_path):
    """Without a recorded hash (a third-party FMU), the loader's failure is wrapped: garbage bytes
    → "cannot be loaded … rebuild"; no binary → "no binary for this platform" and which platforms
    the FMU has; a Windows-only FMU → the same, naming win64."""
    # a third-party FMU: another generator, no recorded hashes
    xml = _read(fmu_path, "modelDescription.xml").decode()
    xml = re.sub(r'generationTool="[^"]*"', 'generationTool="another tool 1.0"', xml, count=1)
    no_sums = {fb.CHECKSUMS_PATH: None, "modelDescription.xml": xml.encode()}
    garbage = rewrite(fmu_path, tmp_path / "Garbage.fmu", replace={**no_sums, BINARY: b"\x7fELF" + b"x" * 4000})
    with pytest.raises(FMUInterfaceError, match="cannot be loaded") as exc:
        FMUPlant(PLANT, garbage)
    assert str(garbage) in str(exc.value) and BINARY in str(exc.value)
    missing = rewrite(fmu_path, tmp_path / "NoBin.fmu", replace={**no_sums, BINARY: None})
    with pytest.raises(FMUInterfaceError, match="no binary for this platform"):
        FMUPlant(PLANT, missing)
    foreign = rewrite(fmu_path, tmp_path / "Win.fmu", replace={**no_sums, BINARY: None},
                      add={"binaries/win64/TwoSiteDHC.dll": b"MZ" + b"\0" * 100})
    with pytest.raises(FMUInterfaceError, match="win64"):
        FMUPlant(PLANT, foreign)


def test_a_project_fmu_without_its_checksums_is_refused(fmu_path, tmp_path):
    """Deleting the checksum file does not switch the check off: an FMU whose generator is this
    project must carry it (its binary is intact here, and still refused)."""
    stripped = rewrite(fmu_path, tmp_path / "NoSums.fmu", replace={fb.CHECKSUMS_PATH: None})
    with pytest.raises(FMUInterfaceError, match="carries no extra/districtfr/SHA256SUMS") as exc:
        FMUPlant(PLANT, stripped)
    assert "rebuild" in str(exc.value)


def test_a_guid_mismatch_is_named(fmu_path, tmp_path):
    xml = _read(fmu_path, "modelDescription.xml").decode()
    other = re.sub(r'guid="\{[^}]*\}"', 'guid="{11111111-2222-3333-4444-555555555555}"', xml, count=1)
    bad = rewrite(fmu_path, tmp_path / "Guid.fmu", replace={"modelDescription.xml": other.encode()})
    with pytest.raises(FMUInterfaceError, match="GUID") as exc:
        FMUPlant(PLANT, bad)
    assert "does not match this binary" in str(exc.value)  # the FMU's own log line is included


def test_unsafe_entry_names_are_refused_before_extraction(fmu_path, tmp_path):
    for name in ("/tmp/evil.txt", "../evil.txt", "resources/../../evil.txt"):
        bad = rewrite(fmu_path, tmp_path / "Evil.fmu", add={name: b"x"})
        with pytest.raises(FMUInterfaceError, match="absolute path|leaves") as exc:
            FMUPlant(PLANT, bad)
        assert name in str(exc.value)
    assert not (tmp_path.parent / "evil.txt").exists()


def test_zip_bomb_is_refused_by_declared_and_by_counted_size(fmu_path, tmp_path, monkeypatch):
    """Limits scaled down (1 MB) so the test stays small: an archive declaring more is refused before
    writing; one whose header understates the size is stopped while writing, and the partial
    extraction is removed. Too many entries are refused too."""
    bomb = rewrite(fmu_path, tmp_path / "Bomb.fmu", add={"resources/zeros.bin": b"\0" * 2_000_000})
    with pytest.raises(FMUArchiveError, match="zip bomb"):
        safe_extract(bomb, max_total_bytes=1_000_000)
    monkeypatch.setattr(fmu_archive, "MAX_TOTAL_BYTES", 1_000_000)
    with pytest.raises(FMUInterfaceError, match="zip bomb"):
        FMUPlant(PLANT, bomb)
    monkeypatch.undo()
    # a lying header: declared sizes patched down after writing
    raw = bytearray(bomb.read_bytes())
    size = (2_000_000).to_bytes(4, "little")
    fake = (10).to_bytes(4, "little")
    assert raw.count(size) == 2  # local header and central directory
    liar = tmp_path / "Liar.fmu"
    liar.write_bytes(bytes(raw).replace(size, fake))
    dest = tmp_path / "out"
    dest.mkdir()
    with pytest.raises(FMUArchiveError):
        safe_extract(liar, dest, max_total_bytes=1_000_000)
    many = rewrite(fmu_path, tmp_path / "Many.fmu", add={f"resources/{i}": b"" for i in range(50)})
    with pytest.raises(FMUArchiveError, match="entries"):
        safe_extract(many, max_entries=40)
    assert Path(safe_extract(fmu_path)).joinpath(BINARY).is_file()


def test_a_broken_fmu_in_a_scenario_is_exit_2_with_the_path(fmu_path, tmp_path, capsys):
    from districtfr.core.paths import REPO
    from districtfr.cosim.cli.main import main
    bad = rewrite(fmu_path, tmp_path / "Trunc.fmu", replace={BINARY: _read(fmu_path, BINARY)[:5000]})
    rc = main(["run", str(REPO / "scenarios" / "open_loop.toml"), "--set", f"plant.fmu={bad}",
               "--set", "run.duration_s=10", "--quiet", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert str(bad) in err and "SHA-256" in err and "Traceback" not in err


@pytest.mark.skipif(fb.find_compiler() is None, reason="needs a C compiler")
@pytest.mark.slow
def test_an_fmu_that_crashes_the_process_is_reported_with_the_steps_kept(fmu_path, tmp_path):
    """An FMU whose binary dereferences NULL in its 10th fmi2DoStep (the plant FMU rebuilt from its
    own sources with that one line added): `cosim run` ends with exit code 139 (128 + SIGSEGV), a
    last message naming the signal, native code and the Python call it happened in, and the 9
    completed steps kept in trajectory.csv."""
    import subprocess
    import sys

    src = tmp_path / "src"
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(src)
    c = src / "sources" / "fmi2Functions.c"
    code = c.read_text()
    anchor = '    INST("fmi2DoStep", M_STEP);\n'
    assert code.count(anchor) == 1
    crash_at_10 = "    { static int n = 0; if (++n == 10) { volatile int *p = 0; *p = 1; } }\n"
    c.write_text(code.replace(anchor, anchor + crash_at_10))
    fb._compile(src / "sources", src / BINARY, fb.find_compiler(), 2)
    import hashlib
    binary = (src / BINARY).read_bytes()   # signed as the builder signs it: a project FMU needs its hashes
    crash = rewrite(fmu_path, tmp_path / "Crash.fmu", replace={
        BINARY: binary, fb.CHECKSUMS_PATH: f"{hashlib.sha256(binary).hexdigest()}  {BINARY}\n".encode()})
    out = tmp_path / "run"
    from districtfr.core.paths import REPO
    proc = subprocess.run([sys.executable, "-m", "districtfr.cosim.cli", "run",
                           str(REPO / "scenarios" / "open_loop.toml"),
                           "--set", f"plant.fmu={crash}", "--set", "run.duration_s=60", "--quiet",
                           "--no-figures", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=str(REPO),
                          env={k: v for k, v in __import__("os").environ.items() if k != "COSIM_NO_GUARD"})
    assert proc.returncode == 139, proc.stderr[-3000:]
    err = proc.stderr
    assert "killed by SIGSEGV inside native code" in err and "fmi.py" in err, err
    assert "Traceback" not in err
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) - 1 == 9
    assert "9 completed step(s) are kept" in err
    import json
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["status"] == "crashed at step 9: SIGSEGV in native code" and meta["steps_completed"] == 9


def test_fmpy_validation_is_kept_on_disk_by_the_archives_content(tmp_path, monkeypatch):
    """A second process (here: an emptied in-process cache) reads the validation result back
    instead of validating again; an edited archive is validated afresh."""
    import districtfr.cosim.plants.fmi as fp

    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path / "cache"))
    fmu = tmp_path / "x.fmu"
    fmu.write_bytes(b"not a zip archive")
    first = fp._validation_problems(fmu)
    assert first and first[0].startswith("cannot be validated")
    calls = []
    real = fp._validate
    monkeypatch.setattr(fp, "_validate", lambda p: calls.append(p) or real(p))
    fp._VALIDATED.clear()
    assert fp._validation_problems(fmu) == first and calls == []
    fmu.write_bytes(b"another archive, not a zip either")
    fp._VALIDATED.clear()
    assert fp._validation_problems(fmu)[0].startswith("cannot be validated") and calls == [fmu]


@pytest.mark.slow
def test_an_fmu_rebuilt_by_fmpy_compile_is_refused_until_signed_then_runs_as_the_original(fmu_path, tmp_path):
    """A user rebuilds the shipped FMU's binary from its own sources with ``fmpy compile``: the
    recorded SHA-256 no longer matches, so it is refused, and the message says how to record the new
    one; after ``cosim fmu sign`` it loads, passes fmpy's validation and runs as the original."""
    import shutil
    import subprocess
    import sys

    import numpy as np
    from fmpy.validation import validate_fmu

    from districtfr.cosim.cli.main import main

    if shutil.which("cmake") is None:
        pytest.skip("fmpy compile needs cmake")
    rebuilt = tmp_path / fmu_path.name
    shutil.copy(fmu_path, rebuilt)
    fmpy_cli = "import sys; from fmpy.cli import main; sys.argv = ['fmpy', 'compile', sys.argv[1]]; main()"
    r = subprocess.run([sys.executable, "-c", fmpy_cli, str(rebuilt)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _read(rebuilt, BINARY) != _read(fmu_path, BINARY)
    with pytest.raises(FMUInterfaceError, match="SHA-256") as exc:
        FMUPlant(PLANT, rebuilt)
    assert f"cosim fmu sign {rebuilt}" in str(exc.value)
    assert main(["fmu", "sign", str(rebuilt)]) == 0
    assert validate_fmu(str(rebuilt)) == []
    outs = []
    for f in (fmu_path, rebuilt):
        plant = FMUPlant(PLANT, f)
        try:
            plant.reset(None, 0.0)
            ys = []
            for k in range(20):
                plant.step(np.array([0.55 + 0.01 * (k % 3), 0.40]), 2.0)
                ys.append([plant.outputs()[n] for n in ("y1_mw", "y2_mjps", "pressure_kpa")])
            outs.append(np.array(ys))
        finally:
            plant.close()
    np.testing.assert_allclose(outs[1], outs[0], rtol=1e-10, atol=1e-10)
