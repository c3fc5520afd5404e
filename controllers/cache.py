"""Compiled controller code: where it is cached and how it is built.

The cache is ``$DISTRICTFR_CACHE``, else ``$XDG_CACHE_HOME``, else ``~/.cache``, then
``districtfr/<name>``. Libraries are keyed by a hash of their source, the compiler flags, the
CasADi version and (for ``-march=native`` builds) the CPU, so a stale entry is never reused and the
directory can be deleted at any time.
"""
from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca


def cache_dir(name: str) -> Path:
    base = os.environ.get("DISTRICTFR_CACHE") or os.environ.get("XDG_CACHE_HOME") \
        or str(Path.home() / ".cache")
    return Path(base) / "districtfr" / name


def host_identity() -> str:
    """What a ``-march=native`` build depends on: the CPU model and its instruction-set flags.

    Part of the cache key, so that a cache directory shared by different machines (e.g. a network
    home) never hands one a library with instructions its CPU lacks.
    """
    ident = [platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key = line.split(":", 1)[0].strip()
                if key in ("model name", "flags", "Features", "CPU part"):
                    ident.append(line.strip())
                if line.strip() == "":   # the first processor is enough
                    break
    except OSError:
        pass
    return "\n".join(ident)


def build_shared(kind: str, name: str, src: str, flags: tuple[str, ...], *,
                 timeout_s: float | None = None) -> Path | None:
    """The cached shared library of C source ``src`` built with ``flags`` (built now if missing).

    ``kind`` names the cache subdirectory. Returns None if no compiler is found or the build fails.
    The library is written next to its final place and renamed into it, so concurrent builds of the
    same code race harmlessly and a half-written library is never loaded (a rename from a temporary
    directory could cross file systems).
    """
    host = host_identity() if any(f.startswith("-march=native") for f in flags) else ""
    key = hashlib.sha256((src + " ".join(flags) + ca.__version__ + host).encode()).hexdigest()[:16]
    out = cache_dir(kind) / f"{name}_{key}.so"
    if out.exists():
        return out
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        return None
    out.parent.mkdir(parents=True, exist_ok=True)
    # a cold start spends seconds here: say so (the `cosim` command shows the "districtfr" log)
    logging.getLogger("districtfr.build").info(
        "compiling %s code with %s (once: later runs load it from %s) …", name, Path(cc).name, out.parent)
    part = out.parent / f".{out.name}.{os.getpid()}"
    try:
        with tempfile.TemporaryDirectory() as tmp:
            c_path = Path(tmp) / f"{name}.c"
            c_path.write_text(src)
            subprocess.run([cc, *flags, "-fPIC", "-shared", str(c_path), "-o", str(part), "-lm"],
                           check=True, capture_output=True, timeout=timeout_s)
        os.replace(part, out)
    except (OSError, subprocess.SubprocessError):
        part.unlink(missing_ok=True)
        return None
    return out
