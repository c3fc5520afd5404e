"""Reading an FMU archive safely: bounded extraction and the integrity of its binaries.

An FMU is a zip file from somewhere else that carries native code. Before anything of it is loaded:

* :func:`safe_extract` unpacks it with limits — at most :data:`MAX_ENTRIES` entries and
  :data:`MAX_TOTAL_BYTES` uncompressed bytes (counted while writing, so a header that lies about
  its sizes does not help a zip bomb), no absolute paths, no ``..`` components, no symbolic links —
  and raises :class:`FMUArchiveError` naming the entry and the limit otherwise;
* :func:`verify_checksums` compares every file listed in ``extra/districtfr/SHA256SUMS`` (written
  by ``fmus/build.py``; ``sha256sum`` format) with its SHA-256, so a truncated or altered binary
  inside a well-formed zip is refused instead of crashing the process on load. An FMU whose
  ``generationTool`` names this project must carry that file (deleting it does not switch the check
  off: such an FMU is refused); other FMUs without it (third-party FMUs) are not checked.
"""
from __future__ import annotations

import hashlib
import os
import stat
import tempfile
import zipfile
from pathlib import Path, PurePosixPath

from districtfr.core.errors import InputError

__all__ = ["FMUArchiveError", "MAX_ENTRIES", "MAX_TOTAL_BYTES", "CHECKSUMS_PATH", "safe_extract",
           "read_checksums", "verify_checksums", "sha256_file", "entry_problem",
           "built_by_this_project", "PROJECT_GENERATOR_PREFIX", "sign_fmu"]

# A plant FMU is a few hundred kB to a few tens of MB (binaries for several platforms, resources);
# the limits leave ample room for that and stop an archive that would fill the disk.
MAX_ENTRIES = 10_000
MAX_TOTAL_BYTES = 256 * 1024 * 1024
CHECKSUMS_PATH = "extra/districtfr/SHA256SUMS"
_CHUNK = 1 << 16


class FMUArchiveError(InputError):
    """The archive cannot be used; ``problems`` lists every reason (one line each)."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = str(path)
        super().__init__(f"{path}: " + "; ".join(problems), problems=problems, source=str(path))


def entry_problem(info: zipfile.ZipInfo) -> str | None:
    name = info.filename
    if name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        return f"entry {name!r} has an absolute path"
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if ".." in parts:
        return f"entry {name!r} leaves the archive's directory ('..')"
    if stat.S_ISLNK(info.external_attr >> 16):
        return f"entry {name!r} is a symbolic link"
    return None


def safe_extract(path: str | os.PathLike, unzipdir: str | os.PathLike | None = None, *,
                 max_entries: int | None = None, max_total_bytes: int | None = None) -> str:
    """Extract the FMU at ``path`` into ``unzipdir`` (a new temporary directory if None); return it.

    Limits default to :data:`MAX_ENTRIES` and :data:`MAX_TOTAL_BYTES`.

    Raises :class:`FMUArchiveError` (not a zip file, too many entries, too many bytes, an unsafe
    entry name) before or while writing; a partial extraction into a directory created here is
    removed again.
    """
    import shutil

    max_entries = MAX_ENTRIES if max_entries is None else max_entries
    max_total_bytes = MAX_TOTAL_BYTES if max_total_bytes is None else max_total_bytes
    path = str(path)
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as exc:
        raise FMUArchiveError(path, [f"not a readable FMU (zip) archive: {exc}; "
                                     f"check the file or rebuild/re-export the FMU"]) from None
    with zf:
        infos = zf.infolist()
        problems = [p for p in map(entry_problem, infos) if p]
        if len(infos) > max_entries:
            problems.append(f"{len(infos)} entries, more than the limit of {max_entries}")
        declared = sum(i.file_size for i in infos)
        if declared > max_total_bytes:
            problems.append(f"{declared} bytes uncompressed, more than the limit of "
                            f"{max_total_bytes} bytes (a zip bomb?)")
        if problems:
            raise FMUArchiveError(path, problems)
        created = unzipdir is None
        root = Path(tempfile.mkdtemp(prefix="fmu-") if created else unzipdir).resolve()
        written = 0
        try:
            for info in infos:
                target = (root / info.filename).resolve()
                if root != target and root not in target.parents:  # belt and braces
                    raise FMUArchiveError(path, [f"entry {info.filename!r} leaves the target directory"])
                if info.is_dir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(info) as src, open(target, "wb") as dst:
                    while True:
                        chunk = src.read(_CHUNK)
                        if not chunk:
                            break
                        written += len(chunk)
                        if written > max_total_bytes:
                            raise FMUArchiveError(path, [
                                f"more than {max_total_bytes} bytes uncompressed while extracting "
                                f"{info.filename!r} (its header declared {info.file_size}; a zip bomb?)"])
                        dst.write(chunk)
        except FMUArchiveError:
            if created:
                shutil.rmtree(root, ignore_errors=True)
            raise
        except (OSError, zipfile.BadZipFile, EOFError) as exc:  # CRC error, truncated member, disk full
            if created:
                shutil.rmtree(root, ignore_errors=True)
            raise FMUArchiveError(path, [f"cannot extract the archive: {exc}"]) from None
    return str(root)


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def read_checksums(text: str) -> dict[str, str]:
    """``sha256sum`` lines (``<hex>  <path>``) → {path: hex}; malformed lines are skipped."""
    out = {}
    for line in text.splitlines():
        parts = line.strip().split(None, 1)
        if len(parts) == 2 and len(parts[0]) == 64:
            out[parts[1].lstrip("*")] = parts[0].lower()
    return out


#: how this project's FMU builder signs ``generationTool`` (fmus/build.py)
PROJECT_GENERATOR_PREFIX = "districtfr "


def built_by_this_project(unzipdir: str | os.PathLike) -> bool:
    """Whether the extracted FMU's ``modelDescription.xml`` names this project as its generator."""
    import re
    try:
        head = (Path(unzipdir) / "modelDescription.xml").read_bytes()[:65536].decode("utf-8", "replace")
    except OSError:
        return False
    m = re.search(r"""generationTool\s*=\s*(["'])(.*?)\1""", head, re.S)
    return bool(m) and m.group(2).startswith(PROJECT_GENERATOR_PREFIX)


def verify_checksums(unzipdir: str | os.PathLike, path: str = "FMU") -> list[str]:
    """Problems with the files listed in ``extra/districtfr/SHA256SUMS`` of an extracted FMU.

    Empty when the FMU has no such file or every listed file that exists matches. A listed file
    that is missing is not a problem here (a binary for another platform may have been left out).
    """
    root = Path(unzipdir)
    sums = root / CHECKSUMS_PATH
    if not sums.is_file():
        if built_by_this_project(root):
            return [f"{path}: says it was built by this project (generationTool) but carries no "
                    f"{CHECKSUMS_PATH}, so its binaries cannot be verified: rebuild it "
                    f"(cosim fmu build --force)"]
        return []
    problems = []
    for rel, digest in read_checksums(sums.read_text(errors="replace")).items():
        f = root / rel
        if f.is_file() and sha256_file(f) != digest:
            problems.append(f"{path}: {rel} does not match the SHA-256 recorded when the FMU was built "
                            f"(corrupt or altered): rebuild it (cosim fmu build --force) or re-export it "
                            f"from its tool; if you rebuilt its binary yourself from its sources "
                            f"(fmpy compile), record the new one with: cosim fmu sign {path}")
    return problems


def sign_fmu(path: str | os.PathLike) -> dict[str, str]:
    """Record the SHA-256 of every binary in the FMU at ``path`` in its ``extra/districtfr/SHA256SUMS``
    (``cosim fmu sign``): for an FMU whose binary its user rebuilt from the FMU's own sources
    (``fmpy compile``) and trusts. The archive is rewritten beside itself and renamed into place.
    Returns {entry: sha256} of what was recorded."""
    path = Path(path)
    sums: dict[str, str] = {}
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        for info in infos:
            if info.filename.startswith("binaries/") and not info.is_dir():
                sums[info.filename] = hashlib.sha256(zf.read(info)).hexdigest()
        if not sums:
            raise FMUArchiveError(str(path), [f"{path}: has no binaries/ to sign"])
        text = "".join(f"{h}  {name}\n" for name, h in sorted(sums.items()))
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as out:
                for info in infos:
                    if info.filename != CHECKSUMS_PATH:
                        out.writestr(info, zf.read(info))
                out.writestr(CHECKSUMS_PATH, text)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return sums
