"""Session fixtures shared by the FMU tests: each FMU is compiled at most once per test session."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def fmu_path() -> Path:
    """The plant FMU at its default place (``fmus/TwoSiteDHC.fmu``), built if missing or stale."""
    from districtfr.fmus.build import ensure_fmu
    from tests.helpers import twosite_spec

    path = ensure_fmu(twosite_spec())
    if path is None:  # the documented fallback: no C compiler on this machine
        pytest.skip("no C compiler: the plant FMU cannot be built here")
    return Path(path)


@pytest.fixture(scope="session")
def fmu3_path() -> Path:
    """The plant as an FMI 3.0 FMU (``fmus/TwoSiteDHC-fmi3.fmu``), built if missing or stale."""
    from districtfr.fmus.build import ensure_fmu
    from tests.helpers import twosite_spec

    path = ensure_fmu(twosite_spec(), fmi_version=3)
    if path is None:
        pytest.skip("no C compiler: the plant FMU cannot be built here")
    return Path(path)


def pytest_terminal_summary(terminalreporter):
    """Checks that exist but could not run here are named after the summary, not only in the list of
    skips: an FMU check by an independent importer that silently never ran would be worth nothing."""
    import sys
    mod = sys.modules.get("tests.test_fmu_thirdparty")
    for why in getattr(mod, "NOT_RUN", []):
        terminalreporter.write_sep("!", "NOT RUN", red=True, bold=True)
        terminalreporter.write_line(why, red=True)
