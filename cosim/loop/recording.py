"""Run directories: the trajectory written as it happens, and what is needed to trust and redo it.

Layout of a run directory::

    trajectory.csv      one row per completed step, appended and flushed as the run goes
    trajectory.parquet  the same table, written when the run ends (also when it is interrupted)
    metadata.json       resolved scenario, versions, git commit, start/end time, status, resume point
    metrics.json        districtfr.cosim.metrics.compute_metrics of the trajectory (written by the caller)
    figures/            run.png/.pdf, portrait.png/.pdf

``metadata["status"]`` is ``"running"`` while the run goes (it stays so if the process is killed),
then ``"complete"``, ``"paused at step k"`` or ``"interrupted at step k: reason"``; in every case the
CSV holds exactly the completed steps 0…k−1 (a half-written last line from a killed process is
ignored by :func:`load_run`). ``metadata["resume"]`` = {k, t_s, x} is the state before step k, from
which :func:`resume_point` lets a run continue.

Floats are written in Python's shortest round-trip form, so a value read back from the CSV is
bit-identical to the one recorded (resuming from a recorded state reproduces the run exactly).
"""
from __future__ import annotations

import csv
import datetime as _dt
import errno
import hashlib
import io
import json
import math
import os
import platform
import re
import secrets
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from districtfr.core.errors import DistrictfrError, InputError
from districtfr.core.paths import REPO
from districtfr.cosim.loop.master import (
    INFO_PREFIX,
    MEAS_PREFIX,
    Checkpoint,
    MemoryRecorder,
    resume_entry,
    typed_trajectory,
)

__all__ = ["RunRecorder", "load_run", "resume_point", "versions", "git_commit", "default_run_dir",
           "RunDirError", "RecordingError", "safe_name", "scenario_hash"]

CSV_NAME = "trajectory.csv"
PARQUET_NAME = "trajectory.parquet"
META_NAME = "metadata.json"
METRICS_NAME = "metrics.json"
#: created exclusively by the run that claims the directory (and locked while it runs)
CLAIM_NAME = ".run-claim"
# values read back must equal the recorded ones bit for bit: pandas ≥ 3 parses floats exactly by
# default (and deprecates the option); older pandas needs float_precision="round_trip"
_EXACT_FLOATS = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
_PACKAGES = ("districtfr", "numpy", "scipy", "pandas", "pyarrow", "casadi", "cvxpy", "osqp", "fmpy",
             "matplotlib")


class RunDirError(InputError):
    """A run directory that cannot be written (already holds a run, claimed by another run, not a
    writable directory) or read (not a run)."""


class RecordingError(DistrictfrError, OSError):
    """Writing the record failed part-way (e.g. the disk is full); the message says how many steps
    are on disk."""

    def __init__(self, errno: int | None, message: str) -> None:
        super().__init__(message)
        self.errno, self.strerror = errno, message


def safe_name(name: str) -> str:
    """``name`` as one path component: characters other than letters, digits, ``_ . -`` become
    ``_``, leading dots are removed (no ``..``, no hidden or absolute names); ``"run"`` if empty."""
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).lstrip(".")
    return slug[:100] or "run"


def scenario_hash(resolved: dict) -> str:
    """sha256 of a resolved scenario (canonical JSON): what a resume compares."""
    text = json.dumps(resolved, sort_keys=True, default=_json_default, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _flat(d, prefix=""):
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _open_new(path: Path, mode: str = "w", **kw):
    """Open a file that must not exist yet, never through a symlink (O_CREAT|O_EXCL|O_NOFOLLOW)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(path, flags, 0o644)
    return os.fdopen(fd, mode, **kw)


def _atomic_write(path: Path, write, *, binary: bool = False) -> None:
    """Write ``path`` through a fresh temporary file in the same directory (unique name, created
    exclusively, never following a symlink), fsync'd and renamed over ``path``: a reader, a crash
    or a kill never sees half a file, and a symlink planted at any name is neither followed nor
    overwritten (rename replaces the link itself)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        kw = {} if binary else {"encoding": "utf-8", "newline": ""}
        with _open_new(tmp, "wb" if binary else "w", **kw) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def versions() -> dict[str, str | None]:
    """Installed versions of this project and its numerical stack, and of Python."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = sys.version.split()[0]
    out["platform"] = platform.platform()
    return out


def git_commit(repo: Path = REPO) -> dict[str, Any] | None:
    """{"commit": sha, "dirty": bool} of the checkout holding this code, or None outside git."""
    try:
        sha = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip() != ""
        return {"commit": sha, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return None


def default_run_dir(scenario) -> Path:
    """``<run.output_dir>/<scenario name>-<UTC YYYYmmdd-HHMMSS>`` (``-2``, ``-3``… if it exists);
    the name made one safe path component (:func:`safe_name`), so it stays inside the output
    directory whatever the scenario calls itself."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = Path(scenario.run.output_dir) / f"{safe_name(scenario.name)}-{stamp}"
    out, i = base, 1
    while out.exists():
        i += 1
        out = base.with_name(f"{base.name}-{i}")
    return out


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return str(o)


#: blank space kept at the end of a running run's metadata.json [bytes]: room for its final status
#: when a full disk leaves no room for a new file (:func:`_write_json_in_place`)
RESERVE_BYTES = 1024


def _write_json(path: Path, obj, *, reserve: int = 0) -> None:
    text = json.dumps(obj, indent=2, default=_json_default, allow_nan=True) + "\n"
    if reserve:
        text += " " * reserve + "\n"   # trailing whitespace is valid JSON
    _atomic_write(path, lambda fh: fh.write(text))


def _write_json_in_place(path: Path, obj) -> bool:
    """Overwrite ``path`` with ``obj`` as compact JSON inside the space the file already holds,
    when a new file cannot be written (a full disk): never longer than the old file, so no block is
    allocated. False (nothing changed) if it would not fit or the file cannot be opened."""
    text = json.dumps(obj, separators=(",", ":"), default=_json_default, allow_nan=True).encode()
    try:
        fd = os.open(path, os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return False
    try:
        if len(text) > os.fstat(fd).st_size:
            return False
        os.write(fd, text)
        os.ftruncate(fd, len(text))   # shrinking never needs space
        os.fsync(fd)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def _jsonable_metrics(metrics: dict) -> dict:
    # JSON has no NaN/inf: write them as null / strings rather than producing invalid JSON
    out = {}
    for k, v in metrics.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None if math.isnan(v) else ("inf" if v > 0 else "-inf")
        else:
            out[k] = v
    return out


class RunRecorder(MemoryRecorder):
    """Records a run into ``run_dir`` (or only in memory if ``run_dir`` is None).

    The recorder protocol of ``districtfr.cosim.loop.master.run`` (see
    :class:`~districtfr.cosim.loop.master.MemoryRecorder`):
    ``begin(columns, start_k)`` → ``record(row)`` per step, ``row`` keyed by column name
    (``extend_columns`` when a new decision-info key appears) → ``finish(status, resume)``.

    Parameters
    ----------
    run_dir : path or None. Created if missing; refused if it already holds a run, unless
        ``resume=True`` (then rows from the resume step on are dropped and the run continues).
    metadata : extra entries for metadata.json (e.g. the resolved scenario).
    flush_every : flush the CSV every this many rows (1 = every step: a crash loses nothing).
    """

    def __init__(self, run_dir=None, *, metadata: dict | None = None, flush_every: int = 1,
                 resume: bool = False) -> None:
        super().__init__(metadata=metadata)
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.flush_every = max(1, int(flush_every))
        self._resume = bool(resume)
        self._fh = None
        self._writer = None
        self._n_unflushed = 0
        self._claim_fd = None
        self._final_table = None
        if self.run_dir is not None:
            self._claim()

    def _claim(self) -> None:
        """Claim the run directory for this run, atomically: the claim file is created exclusively
        (a second run on the directory is refused, whichever starts first) and locked while the
        run goes (a resume of a directory another process is writing is refused too)."""
        from districtfr.core.lock import try_lock

        d = self.run_dir
        try:
            d.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise RunDirError(f"{d}: exists and is not a directory; choose another --out") from None
        except NotADirectoryError:
            raise RunDirError(f"{d}: a parent of it is not a directory; choose another --out") from None
        except PermissionError:
            raise RunDirError(f"{d}: cannot create the run directory (permission denied); "
                              f"choose a writable --out") from None
        except OSError as exc:
            raise RunDirError(f"{d}: cannot create the run directory ({exc.strerror})") from None
        if not d.is_dir():
            raise RunDirError(f"{d}: not a directory; choose another --out")
        if not os.access(d, os.W_OK | os.X_OK):
            raise RunDirError(f"{d}: the run directory is not writable; choose a writable --out")
        claim = d / CLAIM_NAME
        flags = os.O_RDWR | getattr(os, "O_NOFOLLOW", 0)
        try:
            if self._resume:
                fd = os.open(claim, flags | os.O_CREAT, 0o644)
            else:
                if (d / META_NAME).exists() or (d / CSV_NAME).exists():
                    raise RunDirError(f"{d} already holds a run; choose another directory")
                fd = os.open(claim, flags | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            raise RunDirError(f"{d} is claimed by another run ({_claim_owner(claim)}); "
                              f"choose another directory") from None
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise RunDirError(f"{claim}: is a symlink; refusing to write through it") from None
            raise RunDirError(f"{d}: cannot claim the run directory ({exc.strerror})") from None
        if not try_lock(fd):
            os.close(fd)
            raise RunDirError(f"{d} is being written by another run ({_claim_owner(claim)}); "
                              f"choose another directory") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} since {_now()}\n".encode())
        self._claim_fd = fd

    def _release(self) -> None:
        if self._claim_fd is not None:
            try:
                os.close(self._claim_fd)   # closing releases the lock; the claim file stays
            finally:
                self._claim_fd = None

    def __del__(self):
        self._release()

    # -- master protocol --------------------------------------------------------------------------

    def begin(self, columns: list[str], *, start_k: int = 0) -> list[str]:
        """Open the trajectory with ``columns``; rows of steps ≥ ``start_k`` already present are dropped.

        Returns the columns actually used: ``columns`` followed by any column only the earlier part
        of a resumed run had (e.g. decision-info keys); rows must follow this order.
        """
        if self.run_dir is None:
            return super().begin(columns, start_k=start_k)
        self.columns = list(columns)
        self._final_table = None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        csv_path = self.run_dir / CSV_NAME
        previous = self._read_meta() if self._resume else None
        if "scenario" in self._extra:
            self._extra["scenario_sha256"] = scenario_hash(self._extra["scenario"])
        if previous is not None and start_k > 0:
            try:
                self._check_same_scenario(previous)
            except RunDirError:
                self._release()
                raise
        kept: list[list[str]] = []
        old_cols: list[str] = []
        if start_k > 0 and csv_path.exists():
            old_cols, kept = _read_csv_rows(csv_path)
            kept = [r for r in kept if int(float(r[0])) < start_k]
            have = [int(float(r[0])) for r in kept]
            if have != list(range(start_k)):
                raise RunDirError(f"{csv_path}: cannot resume at step {start_k}: the recording holds "
                                  f"steps {have[:1]}…{have[-1:]} ({len(have)} rows), not 0…{start_k - 1}")
            # columns the earlier part had that this part lacks (e.g. info keys) are kept
            self.columns += [c for c in old_cols if c not in self.columns]
        idx = {c: i for i, c in enumerate(old_cols)}
        self._rewrite_csv([[r[idx[c]] if c in idx else "" for c in self.columns] for r in kept])
        self.n_rows = len(kept)
        started = previous.get("started") if previous else None
        self.metadata = {
            "status": "running",
            "started": started or _now(),
            "resumed": ([*(previous.get("resumed") or []), {"at_step": start_k, "time": _now()}]
                        if previous is not None and start_k > 0 else []),
            "ended": None,
            "steps_completed": self.n_rows,
            "columns": self.columns,
            **self._extra,
            "versions": versions(),
            "git": git_commit(),
            "command": " ".join(sys.argv),
        }
        _write_json(self.run_dir / META_NAME, self.metadata, reserve=RESERVE_BYTES)
        return self.columns

    def _check_same_scenario(self, previous: dict) -> None:
        """A resume must continue the recorded scenario: refuse one whose resolved scenario differs
        (listing the differing entries)."""
        old, new = previous.get("scenario_sha256"), self._extra.get("scenario_sha256")
        if old is None or new is None or old == new:
            return
        a, b = _flat(previous.get("scenario")), _flat(self._extra.get("scenario"))
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise RunDirError(f"{self.run_dir}: cannot resume: the scenario differs from the recorded one "
                          f"(scenario hash {new[:12]} ≠ {old[:12]}; differing: {', '.join(diff[:10]) or '?'})")

    def _rewrite_csv(self, rows: list[list]) -> None:
        """Write the header and ``rows`` to a temporary file, rename it over the CSV, and keep
        appending to it: an interruption mid-rewrite leaves the previous, complete CSV."""
        path = self.run_dir / CSV_NAME

        def write(fh):
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(self.columns)
            w.writerows(rows)
        _atomic_write(path, write)
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | getattr(os, "O_NOFOLLOW", 0))
        self._fh = os.fdopen(fd, "a", newline="", encoding="utf-8")
        self._writer = csv.writer(self._fh, lineterminator="\n")

    def record(self, row) -> None:
        """Append one step's row, a mapping column name → value (a column it lacks stays empty)."""
        if self._writer is None:
            super().record(row)
            return
        try:
            self._writer.writerow([row.get(c) for c in self.columns])
            self._n_unflushed += 1
            if self._n_unflushed >= self.flush_every:
                self._fh.flush()
                self._n_unflushed = 0
        except OSError as exc:
            self._write_failed(exc)
        self.n_rows += 1

    def steps_on_disk(self) -> int:
        """Complete rows in the CSV as it is on disk now."""
        try:
            return max(0, _complete_text(self.run_dir / CSV_NAME).count("\n") - 1)
        except (OSError, UnicodeDecodeError):
            return 0

    def _write_failed(self, exc: OSError):
        # the row (and whatever was buffered) may be partly on disk: close, and count what is there
        fh, self._fh, self._writer = self._fh, None, None
        try:
            fh.close()
        except OSError:
            pass
        n = self.steps_on_disk()
        self._disk_error = exc
        what = "the disk is full" if exc.errno == errno.ENOSPC else exc.strerror or str(exc)
        raise RecordingError(exc.errno, f"cannot write {self.run_dir / CSV_NAME}: {what}; "
                                        f"{n} steps are on disk") from exc

    def extend_columns(self, names: list[str]) -> None:
        """Add columns (a decision-info key seen for the first time); earlier rows get empty cells.

        The CSV is rewritten once with the wider header; rare (only when a new key appears).
        """
        if self._writer is None:
            super().extend_columns(names)
            return
        names = [n for n in names if n not in self.columns]
        if not names:
            return
        self.columns += names
        self._fh.flush()
        self._fh.close()
        _, rows = _read_csv_rows(self.run_dir / CSV_NAME)
        pad = [""] * len(names)
        self._rewrite_csv([r + pad for r in rows])
        self.metadata["columns"] = self.columns
        _write_json(self.run_dir / META_NAME, self.metadata, reserve=RESERVE_BYTES)

    def finish(self, status: str, *, resume=None) -> None:
        """Close the CSV, write the Parquet copy and the final metadata (status, end time, resume point).

        ``resume``: a :class:`districtfr.cosim.loop.master.Checkpoint` (its k, t_s, x are stored) or None.
        """
        if self.run_dir is None:
            super().finish(status, resume=resume)
            return
        try:
            self._finish(status, resume)
        finally:
            self._release()

    def _finish(self, status: str, resume) -> None:
        resume = resume_entry(resume)
        if self._fh is not None:
            try:
                self._fh.flush()
                self._fh.close()
            except OSError as exc:
                self._disk_error = exc
        self._writer = None
        self._fh = None
        disk_error = getattr(self, "_disk_error", None)
        n = self.steps_on_disk() if disk_error is not None else self.n_rows
        if disk_error is not None:
            # the metadata describes what is on disk: the complete CSV rows, not the steps run
            resume = None
            self.metadata["disk_error"] = f"{disk_error.strerror or disk_error}: {n} steps on disk"
            what = {errno.ENOSPC: "disk full", errno.EROFS: "read-only file system",
                    errno.EDQUOT: "disk quota exceeded"}.get(disk_error.errno,
                                                              f"cannot write ({disk_error.strerror or disk_error})")
            self.metadata["interruption"] = status
            status = f"failed: {what} after {n} steps"
        self.metadata.update(status=status, ended=_now(), steps_completed=n, resume=resume)
        try:
            table = _read_trajectory_csv(self.run_dir / CSV_NAME)
            self._final_table = table   # what trajectory() returns now (the CSV is complete)
            _atomic_write(self.run_dir / PARQUET_NAME, lambda fh: table.to_parquet(fh, index=False),
                          binary=True)
        except Exception as exc:  # never lose the metadata over the optional copy
            self.metadata["parquet_error"] = f"{type(exc).__name__}: {exc}"
        try:
            _write_json(self.run_dir / META_NAME, self.metadata)
        except OSError as exc:
            # no room for a new file: overwrite the old one in the blocks it already has — all of
            # the metadata if it fits, else the old file's own content with the final status
            if _write_json_in_place(self.run_dir / META_NAME, self.metadata):
                return
            old = self._read_meta()
            keys = ("status", "ended", "steps_completed", "resume", "disk_error", "interruption")
            if old is not None and _write_json_in_place(
                    self.run_dir / META_NAME, {**old, **{k: self.metadata.get(k) for k in keys if k in self.metadata}}):
                return
            # the previous metadata.json is intact (atomic write); say why it is not updated
            warnings.warn(f"{self.run_dir / META_NAME}: not updated ({exc.strerror or exc}); it still "
                          f"says {self._read_meta_status()!r}; {n} steps are in {CSV_NAME}",
                          RuntimeWarning, stacklevel=3)

    def _read_meta_status(self) -> str:
        m = self._read_meta()
        return (m or {}).get("status", "?")

    # -- results ----------------------------------------------------------------------------------

    def trajectory(self) -> pd.DataFrame:
        """The recorded rows as a DataFrame (read back from the CSV when recording to a directory)."""
        if self.run_dir is None:
            return super().trajectory()
        if self._fh is not None:
            self._fh.flush()
        elif self._final_table is not None:   # finished: the table finish() read (and wrote)
            return self._final_table.copy()
        return _read_trajectory_csv(self.run_dir / CSV_NAME)

    def write_metrics(self, metrics: dict) -> None:
        """metrics.json (and a copy under metadata["metrics"] in memory)."""
        self.metadata["metrics"] = metrics
        if self.run_dir is not None:
            _write_json(self.run_dir / METRICS_NAME, _jsonable_metrics(metrics))

    def _read_meta(self) -> dict | None:
        p = self.run_dir / META_NAME
        if p.exists():
            try:
                return json.loads(p.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError, OSError):
                return None
        return None


def _claim_owner(claim: Path) -> str:
    try:
        return claim.read_text(errors="replace").strip()[:80] or "owner unknown"
    except OSError:
        return "owner unknown"


def _complete_text(path: Path) -> str:
    """The CSV's text up to its last complete line (a killed writer may leave half a line)."""
    data = path.read_text(encoding="utf-8")
    if data and not data.endswith("\n"):
        data = data[: data.rfind("\n") + 1]
    return data


def _read_csv_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    rows = list(csv.reader(io.StringIO(_complete_text(path))))
    if not rows:
        return [], []
    return rows[0], rows[1:]


def _read_trajectory_csv(path: Path) -> pd.DataFrame:
    text = _complete_text(path)
    if not text.strip():
        return pd.DataFrame()
    df = pd.read_csv(io.StringIO(text), keep_default_na=True, dtype={"status": str, "supervisor_event": str},
                     **_EXACT_FLOATS)
    return typed_trajectory(df)


def load_run(run_dir) -> tuple[pd.DataFrame, dict]:
    """(trajectory DataFrame, metadata dict) of a run directory.

    The Parquet copy is used when it holds all rows the CSV has; otherwise (a run still going, or a
    process killed before finishing) the CSV. ``metadata["metrics"]`` is filled from metrics.json if
    present.

    Raises :class:`RunDirError` if ``run_dir`` has neither trajectory.csv nor trajectory.parquet.
    """
    d = Path(run_dir)
    csv_path, pq_path, meta_path = d / CSV_NAME, d / PARQUET_NAME, d / META_NAME
    if not csv_path.exists() and not pq_path.exists():
        raise RunDirError(f"{d}: not a run directory (no {CSV_NAME} or {PARQUET_NAME})")
    meta: dict = {}
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            meta = {"status": f"unreadable metadata: {str(exc)[:200]}"}
    traj = None
    why = None
    if pq_path.exists():
        try:
            traj = pd.read_parquet(pq_path)
        except Exception as exc:   # a torn or foreign file: the CSV holds every completed step
            why = f"{PARQUET_NAME} is unreadable ({type(exc).__name__}: {str(exc)[:200]})"
        if traj is not None and csv_path.exists():
            n_csv = max(0, _complete_text(csv_path).count("\n") - 1)
            if n_csv != len(traj):
                traj = None
                why = f"{PARQUET_NAME} holds a different number of rows than {CSV_NAME}"
    elif csv_path.exists():
        why = f"no {PARQUET_NAME}"
    if traj is None:
        if not csv_path.exists():
            raise RunDirError(f"{d}: {why} and no {CSV_NAME} to fall back to")
        traj = _read_trajectory_csv(csv_path)
        meta["trajectory_source"] = f"{CSV_NAME} ({why})"
        if why and "different number" not in why and meta.get("status") not in (None, "running"):
            warnings.warn(f"{d}: {why}; read the trajectory from {CSV_NAME}", RuntimeWarning,
                          stacklevel=2)
    else:
        meta["trajectory_source"] = PARQUET_NAME
    if (d / METRICS_NAME).exists():
        try:
            meta["metrics"] = json.loads((d / METRICS_NAME).read_text())
        except json.JSONDecodeError:
            pass
    meta.setdefault("status", "unknown (no metadata.json)")
    return traj, meta


def resume_point(run_dir, k: int | None = None):
    """A :class:`districtfr.cosim.loop.master.Checkpoint` to continue a recorded run.

    ``k=None``: the metadata's resume point (the state before the first step not completed) if
    recorded, else the last recorded row (that step is then redone). ``k`` given: the state of row k,
    i.e. before step k. The checkpoint carries only the states (the columns the master writes after
    ``supervisor_event``, before the ``info_`` and ``meas_`` ones); the plant is re-initialized there
    and the controller reset (exact for controllers without memory, such as the feed-forward law).
    """
    traj, meta = load_run(run_dir)
    if k is None and meta.get("resume"):
        r = meta["resume"]
        return Checkpoint(k=int(r["k"]), t_s=float(r["t_s"]),
                          x=None if r["x"] is None else np.asarray(r["x"], dtype=float))
    if len(traj) == 0:
        raise RunDirError(f"{run_dir}: no recorded step to resume from")
    if k is None:
        k = int(traj["k"].iloc[-1])
    rows = traj.index[traj["k"] == k]
    if len(rows) != 1:
        raise RunDirError(f"{run_dir}: no recorded row for step {k} "
                          f"(steps {int(traj['k'].min())}…{int(traj['k'].max())} recorded)")
    row = traj.loc[rows[0]]
    cols = list(traj.columns)
    states = [c for c in cols[cols.index("supervisor_event") + 1:] if not c.startswith((INFO_PREFIX, MEAS_PREFIX))]
    return Checkpoint(k=k, t_s=float(row["t_s"]), x=np.array([float(row[n]) for n in states]))
