"""A market's regulation signal: a normalized signal on a uniform grid, and its CSV loader.

A signal file is a comma-separated CSV with one header line naming at least ``t_s`` (seconds from the
first sample) and the market's signal column (``regd`` for PJM's RegD); extra columns are allowed. Values are
normalized, dimensionless, in [-1, 1] (+1 = the full regulation capability up, -1 = full down).

Line numbers in error messages are 1-based line numbers of the file, the header being line 1, so the
first data row is line 2.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from districtfr.core.errors import InputError, clip_text

__all__ = ["SignalError", "MarketSignal", "load_signal", "require_duration", "MAX_HEADER_CHARS"]

# Relative tolerance on the sampling step: file times are written as decimals, so an exact float
# comparison would reject legitimate grids such as 0.1-s steps.
_STEP_RTOL = 1e-6
# Guards floor() against times that sit on a grid point but land a hair below it in floating point.
_GRID_EPS = 1e-9


class SignalError(InputError):
    """A signal file or a signal is unusable; the message names the file and, where it applies,
    the 1-based line number in the file (header = line 1)."""


@dataclass(frozen=True, eq=False)
class MarketSignal:
    """A market's normalized regulation signal on a uniform grid.

    Attributes
    ----------
    t_s : np.ndarray, shape (n,)
        Sample times [s], strictly increasing, uniform step ``dt_s``; read-only.
    values : np.ndarray, shape (n,)
        The normalized signal [-], in [-1, 1]; read-only.
    dt_s : float
        Sampling step [s].
    source : str
        Where the samples came from (file path, or a description).

    The signal is sample-and-hold: sample k applies on ``[t_s[k], t_s[k] + dt_s)``. Before the first
    sample it is 0.0 (the reference held at nominal, as in the warm-up before t = 0); from the last
    sample on it holds the last sample (the paper authors instead fall back to nominal; holding avoids
    an artificial step at the end of the data).

    ``eq=False``: equality and hashing are by identity, since element-wise array comparison has no
    single truth value.
    """

    t_s: np.ndarray
    values: np.ndarray
    dt_s: float
    source: str

    def __post_init__(self) -> None:
        t = np.array(self.t_s, dtype=float, copy=True).reshape(-1)
        r = np.array(self.values, dtype=float, copy=True).reshape(-1)
        if t.shape != r.shape:
            raise SignalError(f"{self.source}: t_s has {t.size} samples but the signal has {r.size}")
        if t.size < 2:
            raise SignalError(f"{self.source}: need at least 2 samples, got {t.size}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise SignalError(f"{self.source}: dt_s must be a positive number, got {self.dt_s!r}")
        t.setflags(write=False)
        r.setflags(write=False)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "values", r)
        object.__setattr__(self, "dt_s", float(self.dt_s))

    @property
    def n_samples(self) -> int:
        """Number of samples."""
        return int(self.t_s.size)

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample [s] (2400 s for a 1201-sample 2-s file)."""
        return float(self.t_s[-1] - self.t_s[0])

    def _index(self, t_s: np.ndarray) -> np.ndarray:
        k = np.floor((t_s - self.t_s[0]) / self.dt_s + _GRID_EPS)
        return np.minimum(k, self.n_samples - 1)

    def value_at(self, t_s: float | np.ndarray) -> float | np.ndarray:
        """Signal value [-] at time(s) ``t_s`` [s], sample-and-hold on the grid.

        Before the first sample: 0.0 (nominal). At or past the last sample: the last sample is held.
        Returns a float for a scalar argument, else an array of the argument's shape.
        """
        t = np.asarray(t_s, dtype=float)
        k = self._index(t)
        before = k < 0
        out = np.where(before, 0.0, self.values[np.where(before, 0, k).astype(np.int64)])
        if out.ndim == 0:
            return float(out)
        return out

    def preview(self, t_s: float, n_samples: int) -> np.ndarray:
        """Samples at ``t_s, t_s + dt_s, …, t_s + (n_samples − 1)·dt_s`` [-], shape (n_samples,).

        Each sample follows :meth:`value_at`: 0.0 before the first sample (reference held at nominal),
        the last sample held past the end.
        """
        if n_samples < 0:
            raise ValueError(f"n_samples must be >= 0, got {n_samples}")
        times = float(t_s) + self.dt_s * np.arange(int(n_samples), dtype=float)
        return np.atleast_1d(self.value_at(times)).astype(float)


#: longest header line read [characters]: a signal header is a few names, not megabytes
MAX_HEADER_CHARS = 4096


def _not_utf8(path: Path, exc: UnicodeDecodeError) -> SignalError:
    try:
        with path.open("rb") as fh:
            head = fh.read(exc.start + 1) if exc.start < (1 << 26) else b""
        line = head[:exc.start].count(b"\n") + 1
        where = f"line {line}: " if head else ""
    except OSError:
        where = ""
    return SignalError(f"{path}: {where}not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset "
                       f"{exc.start}); save the signal as a UTF-8 (or ASCII) CSV")


def _read_header(path: Path) -> list[str]:
    with path.open("r", encoding="utf-8-sig", newline="") as fh:
        first = fh.readline(MAX_HEADER_CHARS + 1)
    if len(first) > MAX_HEADER_CHARS and not first.endswith("\n"):
        raise SignalError(f"{path}: line 1: the header is longer than {MAX_HEADER_CHARS} characters "
                          f"(starts {clip_text(first, 60)!r}); expected 't_s,regd'")
    if not first.strip():
        raise SignalError(f"{path}: line 1: empty file or empty header (expected 't_s,regd')")
    # names are taken without surrounding spaces: "t_s, regd" is the header t_s,regd
    return [name.strip() for name in first.rstrip("\r\n").split(",")]


def _parse_slow(path: Path, names: list[str], t_col: int, v_col: int) -> tuple[np.ndarray, np.ndarray]:
    """Line-by-line parse; authoritative about what is wrong and where. Only used when the fast
    path failed or produced non-finite values, so its cost is paid only on bad files."""
    with path.open("r", encoding="utf-8-sig", newline="") as fh:
        lines = fh.read().splitlines()
    # Trailing blank lines are an editor artefact, not missing data.
    while len(lines) > 1 and not lines[-1].strip():
        lines.pop()
    n_fields = len(names)
    t = np.empty(len(lines) - 1)
    v = np.empty(len(lines) - 1)
    for i, line in enumerate(lines[1:]):
        lineno = i + 2
        if not line.strip():
            raise SignalError(f"{path}: line {lineno}: empty line inside the data")
        fields = line.split(",")
        if len(fields) != n_fields:
            raise SignalError(
                f"{path}: line {lineno}: expected {n_fields} comma-separated fields "
                f"({clip_text(','.join(names))}), found {len(fields)}: {clip_text(line)!r}"
            )
        for col, dest in ((t_col, t), (v_col, v)):
            text = fields[col].strip()
            try:
                x = float(text)
            except ValueError:
                raise SignalError(
                    f"{path}: line {lineno}: column {names[col]!r} is not a number: {clip_text(text)!r}"
                ) from None
            if not math.isfinite(x):
                raise SignalError(f"{path}: line {lineno}: column {names[col]!r} is {clip_text(text)!r} "
                                  f"(must be finite)")
            dest[i] = x
    return t, v


def load_signal(path: str | os.PathLike, *, column: str) -> MarketSignal:
    """Load a normalized regulation signal from a CSV file.

    Parameters
    ----------
    path : path-like
        CSV with one header line containing ``t_s`` and ``column``; extra columns are allowed.
    column : str
        Name of the signal column (the market's: ``Market.signal_column``, ``regd`` for PJM).

    Returns
    -------
    MarketSignal
        With ``dt_s`` the (uniform) step of the file and ``source`` the path.

    Raises
    ------
    SignalError
        Missing file; header without ``t_s`` or ``column`` (or with duplicates); a malformed row
        (non-numeric value, wrong number of fields, empty line); NaN or inf; time not strictly
        increasing; non-uniform sampling or a gap (step differing from the median step by more than
        1e-6·dt); values outside [-1, 1]; fewer than 2 samples. Row problems name the line.
    """
    path = Path(path)
    if not path.is_file():
        raise SignalError(f"{path}: file not found")
    try:
        return _load_signal(path, column)
    except UnicodeDecodeError as exc:
        raise _not_utf8(path, exc) from None


def _load_signal(path: Path, column: str) -> MarketSignal:
    names = _read_header(path)
    for required in ("t_s", column):
        if required not in names:
            raise SignalError(
                f"{path}: line 1: header has no column {required!r} (found {clip_text(names)}); "
                f"expected 't_s,{column}'"
            )
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise SignalError(f"{path}: line 1: duplicate column name(s) {clip_text(dupes)} in header")
    t_col, v_col = names.index("t_s"), names.index(column)

    t = v = None
    raw = path.read_bytes()
    try:
        # Cheap whole-file field-count screen: pandas pads short rows silently, so a row missing a
        # field of an unused column would otherwise pass. Too many fields make pandas raise; blank
        # lines are kept (NaN rows) so they are reported, not skipped. Any of these sends the file to
        # the line-by-line parser, which names the line.
        if raw.count(b",") != (len(names) - 1) * len(raw.splitlines()):
            raise ValueError("field count")
        frame = pd.read_csv(
            io.BytesIO(raw),
            sep=",",
            header=0,
            names=names,          # the stripped names (a header "t_s, regd" is accepted)
            dtype={"t_s": np.float64, column: np.float64},
            skip_blank_lines=False,
            keep_default_na=False,
            na_values={"t_s": [""], column: [""]},
            encoding="utf-8-sig",
            engine="c",
        )
        t = frame["t_s"].to_numpy()
        v = frame[column].to_numpy()
        if frame.shape[1] != len(names) or frame.isna().to_numpy().any() or not (
            np.isfinite(t).all() and np.isfinite(v).all()
        ):
            t = v = None
    except (ValueError, KeyError, pd.errors.ParserError):
        t = v = None
    if t is None:
        t, v = _parse_slow(path, names, t_col, v_col)

    if t.size < 2:
        raise SignalError(f"{path}: need at least 2 samples, found {t.size}")

    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0])
        raise SignalError(
            f"{path}: line {i + 3}: time not strictly increasing (t_s = {t[i + 1]:g} after {t[i]:g})"
        )
    dt = float(np.median(steps))
    bad = np.flatnonzero(np.abs(steps - dt) > _STEP_RTOL * dt)
    if bad.size:
        i = int(bad[0])
        raise SignalError(
            f"{path}: line {i + 3}: step {steps[i]:g} s (t_s {t[i]:g} -> {t[i + 1]:g}) differs from the "
            f"sampling step {dt:g} s: gap or non-uniform sampling ({bad.size} such step(s))"
        )
    out = np.flatnonzero(np.abs(v) > 1.0)
    if out.size:
        i = int(out[0])
        raise SignalError(
            f"{path}: line {i + 2}: {column} = {v[i]:g} is outside [-1, 1] "
            f"({out.size} value(s) out of range in total)"
        )
    return MarketSignal(t_s=t, values=v, dt_s=dt, source=str(path))


def require_duration(signal: MarketSignal, t_end_s: float) -> None:
    """Raise :class:`SignalError` unless ``signal`` has samples up to ``t_end_s`` [s].

    The run is taken to start at t = 0 (before it the reference is nominal and needs no data); the
    check is that the last sample is at or after ``t_end_s`` (within 1e-9·dt).
    """
    t_last = float(signal.t_s[-1])
    if t_end_s > t_last + _GRID_EPS * signal.dt_s:
        raise SignalError(
            f"{signal.source}: signal covers {signal.t_s[0]:g}–{t_last:g} s, run needs 0–{t_end_s:g} s"
        )
