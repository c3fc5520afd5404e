"""An output folder held by one process at a time.

A study (sweep, capacity study, robustness matrix) writes many files into one folder over minutes or
hours. :class:`FolderLock` makes that folder exclusive for the writer's lifetime: an advisory lock on
``<folder>/.lock`` (``flock`` on POSIX, ``msvcrt.locking`` on Windows), taken without waiting. A second
writer is refused at once with :class:`FolderBusyError` naming the holder (pid, host, start time,
command), which the lock file records. The operating system drops the lock when the holder exits,
however it exits (kill -9 included), so a stale lock file never blocks anyone: only a live holder does.
"""
from __future__ import annotations

import datetime as _dt
import errno
import os
import socket
import sys
from pathlib import Path

from districtfr.core.errors import InputError

__all__ = ["FolderLock", "FolderBusyError", "LOCK_NAME", "ensure_writable_folder", "try_lock"]

LOCK_NAME = ".lock"


class FolderBusyError(InputError):
    """The folder is held by another live process (exit 2: choose another folder or wait)."""


def try_lock(fd: int) -> bool:
    """Lock the open file ``fd`` exclusively without waiting (``flock`` on POSIX, ``msvcrt.locking``
    on Windows); False if another process holds it. Closing ``fd`` releases it."""
    if os.name == "nt":   # pragma: no cover — exercised on Windows only
        import msvcrt
        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    import fcntl
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


def ensure_writable_folder(folder: Path, what: str) -> Path:
    """Create ``folder`` (and parents) if needed and check that files can be created in it; an
    :class:`InputError` naming the folder otherwise (read-only, not a directory, permission)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(f"{folder}: exists and is not a folder; choose another {what}") from None
    except NotADirectoryError:
        raise InputError(f"{folder}: a parent of it is not a folder; choose another {what}") from None
    except OSError as exc:
        raise InputError(f"{folder}: cannot create the folder ({exc.strerror}); choose another {what}") from None
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder; choose another {what}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{folder}: not writable; choose a writable {what}")
    return folder


class FolderLock:
    """Hold ``folder`` exclusively (module docstring); a context manager.

    ``what`` names the holder's kind in messages ("sweep", "capacity study"); ``option`` the
    command-line option that chooses the folder (for the advice in the error)."""

    def __init__(self, folder, what: str = "study", option: str = "--out") -> None:
        self.folder = Path(folder)
        self.what = what
        self.option = option
        self._fd: int | None = None

    @property
    def path(self) -> Path:
        return self.folder / LOCK_NAME

    def holder(self) -> str:
        """What the lock file says about its last holder ("unknown" if unreadable)."""
        try:
            text = self.path.read_text(encoding="utf-8", errors="replace").strip()
        except OSError:
            return "unknown holder"
        return text.splitlines()[0][:300] if text else "unknown holder"

    def acquire(self) -> FolderLock:
        if self._fd is not None:
            return self
        ensure_writable_folder(self.folder, self.option)
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(self.path, flags, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise InputError(f"{self.path}: is a symlink; refusing to write through it") from None
            raise InputError(f"{self.folder}: cannot lock the folder ({exc.strerror}); "
                             f"choose another {self.option}") from None
        if not try_lock(fd):
            os.close(fd)
            raise FolderBusyError(f"{self.folder} is in use by another {self.what} ({self.holder()}); "
                                  f"wait for it to end or choose another {self.option}")
        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        cmd = " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv))[:200]
        os.ftruncate(fd, 0)
        os.write(fd, f"{self.what}: pid {os.getpid()} on {socket.gethostname()} since {now} ({cmd})\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)   # closing drops the lock; the file stays (it names the last holder)
            finally:
                self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()
