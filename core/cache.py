"""Compiled controller code: where it is cached, how it is built, and why it can be trusted.

The cache is ``$DISTRICTFR_CACHE/districtfr/<name>``, else the platform's user cache
(platformdirs: ``$XDG_CACHE_HOME/districtfr`` or ``~/.cache/districtfr`` on Linux,
``~/Library/Caches/districtfr`` on macOS, ``%LOCALAPPDATA%\\districtfr\\Cache`` on Windows), then
``<name>``. A library is loaded into the process, so the cache is treated as code:

* **keyed by content**: the file name carries a hash of the C source, the compiler flags, the CasADi
  version, the platform (OS, machine) and, for ``-march=native`` builds, the CPU, so a stale or
  foreign entry is never reused;
* **verified before loading**: the sha256 of each library is recorded beside it
  (``<lib>.so.sha256``); a library whose hash does not match (truncated, corrupted, replaced) or
  that has no record is deleted and rebuilt, never loaded;
* **written atomically**: built under a temporary name in the same directory, its hash recorded,
  then renamed into place, so concurrent builds race harmlessly and half a library is never seen;
* **private**: the cache root, the ``districtfr`` directory in it and its subdirectories must be
  owned by the user and not writable by group or others (they are created with mode 0700);
  otherwise nothing is loaded and :class:`CacheError` says what to fix (on Windows, where access is
  governed by ACLs rather than mode bits, the symlink check only).

Beside the libraries, :func:`store_data` / :func:`load_data` keep data files under the same rules
(content-keyed by the caller, hash-recorded, written atomically, private; e.g. the LTV-MPC's
tabulated QP data map, :mod:`districtfr.controllers.ltv_mpc.datamap`). Data read back is numbers, never code,
and its user checks it against the problem it describes.

The directory can be deleted at any time.
"""
from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

from districtfr.core.errors import InputError

__all__ = ["CacheError", "cache_dir", "host_identity", "entry_path", "build_shared", "file_sha256",
           "load_data", "store_data"]


class CacheError(InputError, RuntimeError):
    """The compiled-code cache cannot be trusted (not private), so nothing is loaded from it."""


def cache_dir(name: str) -> Path:
    base = os.environ.get("DISTRICTFR_CACHE")
    if base:
        return Path(base) / "districtfr" / name
    import platformdirs
    return Path(platformdirs.user_cache_dir("districtfr", appauthor=False)) / name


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


def entry_path(kind: str, name: str, src: str, flags: tuple[str, ...]) -> Path:
    """Where the library of ``src`` built with ``flags`` lives in the cache (its content key)."""
    host = host_identity() if any(f.startswith("-march=native") for f in flags) else ""
    plat = f"{platform.system()} {platform.machine()}"
    key = hashlib.sha256("\0".join((src, " ".join(flags), ca.__version__, plat, host)).encode()).hexdigest()[:16]
    return cache_dir(kind) / f"{name}_{key}.so"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_private(path: Path, what: str) -> None:
    """``path`` must be a real directory or file owned by this user, not writable by group/others."""
    st = os.lstat(path)
    fix = ("make it private (chmod go-w, owned by you) or point DISTRICTFR_CACHE at a private "
           "directory")
    if stat.S_ISLNK(st.st_mode):
        raise CacheError(f"refusing to load compiled code: the cache {what} {path} is a symlink; {fix}")
    if os.name == "nt":   # pragma: no cover — ACLs, not mode bits, say who may write there
        return
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise CacheError(f"refusing to load compiled code: the cache {what} {path} is owned by uid "
                         f"{st.st_uid}, not by you (uid {os.geteuid()}); {fix}")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise CacheError(f"refusing to load compiled code: the cache {what} {path} is writable by "
                         f"others (mode {stat.S_IMODE(st.st_mode):03o}); {fix}")


def _private_dir(d: Path) -> None:
    """Create ``<root>/districtfr/<kind>`` with mode 0700 if missing and check all three levels:
    a root others may write to (e.g. ``DISTRICTFR_CACHE=/tmp``) would let them swap the
    ``districtfr`` directory under us."""
    for p in (d.parent.parent, d.parent, d):
        try:
            p.mkdir(mode=0o700, parents=True, exist_ok=True)
        except FileExistsError:
            raise CacheError(f"the compiled-code cache {p} exists and is not a directory") from None
        _check_private(p, "directory")


def _sidecar(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def _verified(lib: Path) -> bool:
    """The library exists, is private, and matches its recorded hash. A corrupt or unrecorded
    entry is removed (and warned about) so that it is rebuilt."""
    if not lib.exists() and not lib.is_symlink():
        return False
    _check_private(lib, "library")
    try:
        recorded = _sidecar(lib).read_text(encoding="ascii").split()[0]
    except (OSError, IndexError, UnicodeDecodeError):
        recorded = None
    actual = file_sha256(lib)
    if recorded == actual:
        return True
    why = "has no recorded hash" if recorded is None else "does not match its recorded hash"
    warnings.warn(f"compiled-code cache: {lib.name} {why} (corrupt or foreign); rebuilding it",
                  RuntimeWarning, stacklevel=3)
    lib.unlink(missing_ok=True)
    _sidecar(lib).unlink(missing_ok=True)
    return False


def build_shared(kind: str, name: str, src: str, flags: tuple[str, ...], *,
                 timeout_s: float | None = None) -> Path | None:
    """The cached shared library of C source ``src`` built with ``flags`` (built now if missing or
    corrupt), verified against its recorded hash.

    ``kind`` names the cache subdirectory. Returns None if no compiler is found or the build fails.
    Raises :class:`CacheError` if the cache directory is not private (see the module docstring).
    """
    out = entry_path(kind, name, src, tuple(flags))
    _private_dir(out.parent)
    if _verified(out):
        return out
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        return None
    # a cold start spends seconds here: say so (the `cosim` command shows the "districtfr" log)
    logging.getLogger("districtfr.build").info(
        "compiling %s code with %s (once: later runs load it from %s) …", name, Path(cc).name, out.parent)
    tag = f"{os.getpid()}.{os.urandom(4).hex()}"
    part = out.parent / f".{out.name}.{tag}"
    side_part = out.parent / f".{_sidecar(out).name}.{tag}"
    try:
        with tempfile.TemporaryDirectory() as tmp:
            c_path = Path(tmp) / f"{name}.c"
            c_path.write_text(src)
            subprocess.run([cc, *flags, "-fPIC", "-shared", str(c_path), "-o", str(part), "-lm"],
                           check=True, capture_output=True, timeout=timeout_s)
        os.chmod(part, 0o700)
        fd = os.open(side_part, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write(f"{file_sha256(part)}  {out.name}\n")
        # the record first: a crash between the renames leaves a record without a library (rebuilt)
        os.replace(side_part, _sidecar(out))
        os.replace(part, out)
    except (OSError, subprocess.SubprocessError):
        part.unlink(missing_ok=True)
        side_part.unlink(missing_ok=True)
        return None
    return out


def data_path(kind: str, name: str) -> Path:
    """Where the data file ``name`` (the caller's content key in it) of ``kind`` lives."""
    return cache_dir(kind) / name


def load_data(kind: str, name: str) -> Path | None:
    """The cached data file ``name`` of ``kind`` if it exists, is private and matches its recorded
    hash (a corrupt or unrecorded one is removed, with a warning); else None.
    Raises :class:`CacheError` if the cache directory is not private."""
    path = data_path(kind, name)
    _private_dir(path.parent)
    return path if _verified(path) else None


def store_data(kind: str, name: str, write) -> Path | None:
    """Write the data file ``name`` of ``kind`` through ``write(file object)`` (binary): under a
    temporary name, its hash recorded, then renamed into place (the library rules above). Returns
    the path, or None if it could not be written (the cache is an optimization: never an error).
    Raises :class:`CacheError` if the cache directory is not private."""
    out = data_path(kind, name)
    _private_dir(out.parent)
    tag = f"{os.getpid()}.{os.urandom(4).hex()}"
    part = out.parent / f".{out.name}.{tag}"
    side_part = out.parent / f".{_sidecar(out).name}.{tag}"
    try:
        fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        fd = os.open(side_part, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write(f"{file_sha256(part)}  {out.name}\n")
        os.replace(side_part, _sidecar(out))
        os.replace(part, out)
    except OSError:
        part.unlink(missing_ok=True)
        side_part.unlink(missing_ok=True)
        return None
    return out
