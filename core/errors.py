"""The project's errors: one base class that carries every problem found.

Two kinds, told apart by class:

* :class:`InputError` — bad input from a user (a scenario, a study, a signal file, an FMU that does not
  fit, a run directory, an untrusted cache): reported without a traceback, exit code 2, *before*
  anything runs;
* any other :class:`DistrictfrError` — something failed while running (an FMI call, a write to disk, a
  controller's answer the plant cannot take): the run's record is finished as interrupted and the
  command exits 1.

Each keeps ``problems`` (every thing that is wrong, one item each — ``"dotted.path: what is wrong"``
where there is a path) and ``source`` (what they are about: a file, an FMU, a setting; may be empty),
so that a caller can list them, count them or re-raise them under another source.
"""
from __future__ import annotations

from collections.abc import Iterable

__all__ = ["DistrictfrError", "InputError", "clip_text"]


class DistrictfrError(Exception):
    """Base of the project's errors (module docstring).

    ``DistrictfrError(message)`` is one problem; ``DistrictfrError(message, problems=[…],
    source=…)`` keeps the list beside the message that formats it."""

    def __init__(self, message: str = "", *, problems: Iterable[str] | None = None, source: str = "") -> None:
        self.problems = [str(message)] if problems is None else [str(p) for p in problems]
        self.source = str(source)
        super().__init__(message or "; ".join(self.problems))


class InputError(DistrictfrError, ValueError):
    """Bad input from a user: named, listed, exit code 2, nothing run or written."""


def clip_text(text: str, n: int = 120) -> str:
    """``text`` shortened to at most ``n`` characters for an error message (bad content is
    echoed, but never whole: a 100-MB line must not become a 100-MB message)."""
    text = str(text)
    return text if len(text) <= n else f"{text[:n]}… ({len(text):,} characters)"
