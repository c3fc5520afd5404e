"""Where the project's own files are: the checkout (or installed package) and the shared data.

``REPO`` is the top of a source checkout (the folder holding ``pyproject.toml``), or, for an installed
package, the ``districtfr`` package directory (which then holds no ``pyproject.toml``:
:func:`is_checkout` tells the two apart).
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["REPO", "SHARED_DATA_ENV", "is_checkout", "shared_data_dir"]

#: the checkout's top (``core/`` is one of its folders), or the installed package's directory
REPO = Path(__file__).resolve().parents[1]
SHARED_DATA_ENV = "DISTRICTFR_SHARED_DATA"


def is_checkout() -> bool:
    """Whether the code runs from a source checkout (else from an installed package)."""
    return (REPO / "pyproject.toml").is_file()


def shared_data_dir() -> Path:
    """Directory holding the shared reference data (RegD CSVs, golden trajectories, prices).

    ``$DISTRICTFR_SHARED_DATA`` if set and non-empty, else ``<checkout>/../shared/data`` (the layout of
    a checkout next to the shared folder). The directory is not required to exist.
    """
    env = os.environ.get(SHARED_DATA_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    return REPO.parent / "shared" / "data"
