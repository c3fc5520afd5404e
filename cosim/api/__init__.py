"""The Python API: what the ``cosim`` commands do, from a script or a notebook (docs/api.md).

    from districtfr.cosim import api

    sc = api.load("fig6", set=["run.duration_s=600"])     # a shipped scenario by name, or a path
    run = api.run(sc)                                     # prepare, run, record, score, draw
    run.trajectory                                        # pandas DataFrame, one row per 2-s step
    run.summary                                           # the run table: label → value
    run.figures                                           # paths of figures/run.png, …
    api.open_run(run.run_dir)                             # the same object for a saved run

    res = api.sweep("my_study.toml", out="sweeps/mine", workers=2)
    res.results                                           # one row per case (DataFrame)

Every function raises the same errors as the commands (:class:`~districtfr.core.errors.InputError`
subclasses carrying every ``problems`` of a bad scenario or study).
"""
from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from pathlib import Path

import pandas as pd

__all__ = ["load", "run", "open_run", "Run", "sweep", "load_study", "summary", "site_pressures_kpa"]


def load(scenario, set: Iterable[str] = ()):   # noqa: A002 — the CLI's --set, by the same name
    """A validated :class:`~districtfr.cosim.scenario.Scenario` from a path or a shipped scenario's
    name (``"fig6"``, ``"fig6.toml"``), with ``set`` overrides (``"section.key=value"``, as
    ``cosim run --set``). A Scenario passed in is returned unchanged (``set`` must then be empty)."""
    from districtfr.cosim.scenario import Scenario, load_scenario

    if isinstance(scenario, Scenario):
        if list(set):
            raise ValueError("load: overrides apply to a scenario file or name, not to a loaded Scenario")
        return scenario
    return load_scenario(scenario, list(set))


@dataclasses.dataclass
class Run:
    """One run, fresh or read back from its directory.

    ``status``: the recorded status ("complete", "tripped at step k: …", "interrupted at step k: …");
    ``ok``: the run finished and its plant never left the safe region (``cosim run`` exits 0);
    ``run_dir``: where its files are; ``trajectory``: the recorded steps (pandas DataFrame; columns as
    in trajectory.csv, pressures of the sites also in kPa, ``<site>_kpa``); ``metrics``: metrics.json
    (keys as stored); ``metadata``: metadata.json (the resolved scenario under ``"scenario"``).
    """

    status: str
    run_dir: Path | None
    trajectory: pd.DataFrame
    metrics: dict
    metadata: dict

    @property
    def ok(self) -> bool:
        return self.status == "complete"

    @property
    def summary(self) -> pd.Series:
        """The run table ``cosim run`` prints, as a Series: the table's labels → values."""
        return summary(self.metrics, self.metadata.get("scenario"))

    @property
    def figures(self) -> list[Path]:
        d = self.run_dir / "figures" if self.run_dir is not None else None
        return sorted(d.glob("*.png")) if d is not None and d.is_dir() else []

    def sites_kpa(self) -> pd.DataFrame:
        """Each site's pressure [kPa] over time (index t_s), one column per site of the plant."""
        from districtfr.cosim.runs import run_settings
        return site_pressures_kpa(self.trajectory, run_settings(self.metadata["scenario"])["model"])

    def __repr__(self) -> str:
        name = self.metadata.get("scenario", {}).get("name", "run")
        return f"Run({name!r}, status={self.status!r}, steps={len(self.trajectory)}, run_dir={self.run_dir})"


def summary(metrics: Mapping, scenario=None) -> pd.Series:
    """The rows of the run table (:func:`~districtfr.cosim.metrics.summary_rows`) that ``metrics``
    has, label → value, for the plant and market of ``scenario`` (resolved dict or Scenario;
    default: the default plant and market)."""
    from districtfr.cosim.metrics import summary_rows

    if scenario is None:
        from districtfr.cosim.market.base import market
        from districtfr.models import plant_model
        rows = summary_rows(plant_model(), market())
    else:
        from districtfr.cosim.runs import run_settings
        kw = run_settings(scenario)
        rows = summary_rows(kw["model"], kw["market"])
    return pd.Series({label: metrics[key] for key, label, _ in rows if key in metrics}, dtype=object,
                     name="value")


def site_pressures_kpa(traj: pd.DataFrame, model=None) -> pd.DataFrame:
    """The site pressures of a trajectory [kPa] (the plant's truth: the outputs its description names
    as sites, e.g. ``p1_kpa``, ``p2_kpa``), indexed by time [s], one column per site. ``model``: the
    plant description (default: the default plant)."""
    if model is None:
        from districtfr.models import plant_model
        model = plant_model()
    cols = list(model.roles.sites)
    out = traj.set_index("t_s")[cols]
    out.columns = [c.removesuffix("_kpa") for c in cols]
    return out


def run(scenario, *, set: Iterable[str] = (), out=None, plant: str | None = None,   # noqa: A002
        figures: bool = True, progress: bool = False) -> Run:
    """Run a scenario end to end, as ``cosim run`` does (without the paper's overlay figure).

    ``scenario``: a Scenario, a path or a shipped name (see :func:`load`); ``set``: overrides;
    ``out``: the run directory (default ``<run.output_dir>/<name>-<UTC time>``); ``plant``:
    ``"python"``, ``"fmu"`` or ``"fmu-measured"`` (the measured-only FMU with the EKF, as
    ``cosim run --plant fmu-measured``); ``progress``: a progress bar on stderr.
    A tripped run returns normally with ``ok`` False; an interrupted one raises, its steps kept.
    """
    import sys

    from districtfr.cosim.runs import run_scenario
    from districtfr.cosim.scenario import Scenario

    overrides = list(set)
    if plant == "fmu-measured":
        if isinstance(scenario, Scenario):
            raise ValueError("run: plant='fmu-measured' needs a scenario file or name (it sets the FMU "
                             "and the estimator as overrides)")
        from districtfr.cosim.runs import measured_plant_overrides
        from districtfr.cosim.scenario import find_scenario
        scenario = find_scenario(scenario)
        overrides = measured_plant_overrides(load(scenario, overrides), overrides)[0] + overrides
        plant = None
    sc = load(scenario, overrides)
    bar = None
    if progress:
        from districtfr.cosim.loop.progress import ProgressBar
        bar = ProgressBar(sys.stderr, label=sc.name)
    result = run_scenario(sc, run_dir=out, progress=bar, plant_kind=plant, figures=figures)
    return Run(status=result.status, run_dir=Path(result.run_dir).resolve(), trajectory=result.trajectory(),
               metrics=dict(result.metrics), metadata=dict(result.metadata))


def open_run(run_dir) -> Run:
    """A saved run directory as a :class:`Run` (what ``cosim report`` reads)."""
    from districtfr.cosim.loop.recording import load_run

    traj, meta = load_run(run_dir)
    metrics = meta.pop("metrics", None)
    if metrics is None and (Path(run_dir) / "metrics.json").is_file():
        metrics = json.loads((Path(run_dir) / "metrics.json").read_text(encoding="utf-8"))
    return Run(status=str(meta.get("status", "unknown")), run_dir=Path(run_dir).resolve(), trajectory=traj,
               metrics=dict(metrics or {}), metadata=meta)


def load_study(study, set: Iterable[str] = ()):   # noqa: A002
    """A validated study (:class:`~districtfr.cosim.studies.sweep.Study`) from a path, a shipped
    study's name, or a dict of the study file's keys (its ``base`` found as in a file beside the
    working directory)."""
    from districtfr.cosim.studies.sweep import Study, parse_study
    from districtfr.cosim.studies.sweep import load_study as _load

    if isinstance(study, Study):
        return study
    if isinstance(study, Mapping):
        return parse_study(dict(study), source=Path.cwd() / f"{study.get('name', 'study')}.toml",
                           overrides=list(set))
    from districtfr.cosim.scenario import find_study
    return _load(find_study(study), list(set))


def sweep(study, *, out=None, set: Iterable[str] = (), workers: int | None = None,   # noqa: A002
          scheduler: str | None = None, retry_failed: bool = False, progress: bool = False):
    """Run a study's unfinished cases on Dask, as ``cosim sweep`` does; returns its
    :class:`~districtfr.cosim.studies.sweep.SweepResult` (``.results``: one row per case).

    ``study``: see :func:`load_study`; ``out``: the results folder (default ``sweeps/<name>``), held
    for the call (a second sweep on it is refused); ``workers`` local processes or ``scheduler`` a
    running cluster's address. Rerunning continues where an interrupted call stopped."""
    import sys

    from districtfr.cosim.studies.sweep import SweepProgress, run_sweep

    st = load_study(study, set)
    out = Path(out) if out is not None else Path("sweeps") / st.name
    return run_sweep(st, out, workers=workers, scheduler=scheduler, retry_failed=retry_failed,
                     progress=SweepProgress(sys.stderr if progress else None))
