"""Running a scenario end to end: prepare, run, record, score, draw (what ``cosim run`` and
``cosim report`` do on top of the loop in :mod:`districtfr.cosim.loop.master`).

Resolve once, carry forward: a scenario is resolved once (:func:`districtfr.cosim.scenario.resolve`, every
default filled in, the dict that ``metadata.json`` stores); scoring and figures take their limits,
reference scale and model from that dict through :func:`run_settings`, both right after a run and
when ``cosim report`` redraws a saved one, so the three cannot disagree.
"""
from __future__ import annotations

import dataclasses
import math
import re
import warnings
from collections.abc import Mapping
from pathlib import Path

from districtfr.cosim.loop.master import OK_STATUSES, Checkpoint, RunResult
from districtfr.cosim.loop.recording import RunDirError, RunRecorder, default_run_dir, load_run
from districtfr.cosim.market.base import DEFAULT_MARKET
from districtfr.cosim.market.base import market as market_named
from districtfr.cosim.metrics import compute_metrics
from districtfr.cosim.plots import plot_comparison, plot_portrait, plot_run, save_figure
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import Scenario, load_scenario, resolve
from districtfr.models import DEFAULT_PLANT, plant_model

__all__ = ["run_scenario", "measured_plant_overrides", "score", "draw_figures", "portrait", "run_figure",
           "run_settings", "figure_run_slug", "figure_runs_on_disk", "draw_paper_figure",
           "settings_from_metadata", "SHARED_OVERRIDE_PREFIXES"]


def run_scenario(scenario, *, run_dir=None, progress=None, plant_kind: str | None = None,
                 figures: bool = True, start: Checkpoint | None = None, stop=None) -> RunResult:
    """Prepare, run, record, score and draw one scenario (what ``cosim run`` does).

    ``run_dir``: the run directory (must not hold a previous run; default
    ``<run.output_dir>/<name>-<UTC timestamp>``); ``plant_kind`` overrides ``plant.kind``;
    ``figures=False`` skips the figures. Writes trajectory.csv/.parquet, metadata.json,
    metrics.json and figures/ (see :mod:`districtfr.cosim.loop.recording`). On an exception the recording is
    finished as interrupted (every completed step kept) and the exception propagates.
    """
    prep = prepare(scenario, plant_kind=plant_kind)
    try:
        meta = {"scenario": prep.resolved, "plant": prep.plant_info,
                "controller": {"type": scenario.controller.type, "name": prep.controller.name},
                "n_steps": prep.settings.n_steps, "warnings": list(prep.warnings)}
        for attempt in range(100):
            out = Path(run_dir) if run_dir is not None else default_run_dir(scenario)
            try:
                recorder = RunRecorder(out, metadata=meta, resume=start is not None)
                break
            except RunDirError:
                # a default name taken by a run started in the same second: take the next one
                if run_dir is not None or attempt == 99:
                    raise
        result = prep.run(recorder, progress=progress, start=start, stop=stop)
    finally:
        prep.plant.close()
    traj = recorder.trajectory()
    result.metrics = score(traj, prep.resolved)
    recorder.write_metrics(result.metrics)
    if figures and recorder.run_dir is not None and len(traj):
        try:
            draw_figures(traj, recorder.run_dir / "figures", prep.resolved)
        except Exception as exc:  # the recorded run stays valid; `cosim report` can redraw it
            msg = f"figures not drawn: {type(exc).__name__}: {exc}"
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
            recorder.metadata.setdefault("warnings", []).append(msg)
    result.metadata = recorder.metadata
    return result


def measured_plant_overrides(scenario: Scenario, overrides=()) -> tuple[list[str], str | None]:
    """What ``--plant fmu-measured`` adds to a scenario's overrides: the plant's FMU that exposes only
    its inputs and measured outputs, and (the plant's state being hidden) the EKF where the scenario
    reads the state directly. Returns (overrides, a note to show the user or None); an
    :class:`~districtfr.core.errors.InputError` for a plant without a measured-only FMU of its own."""
    from districtfr.cosim.scenario import ScenarioError, named_fmus

    measured = [p for p, (only, version) in named_fmus(scenario.plant_model).items() if only and version == 2]
    if not measured:
        from districtfr.core.errors import InputError
        raise InputError(f"--plant fmu-measured: the plant model {scenario.plant_model.name!r} has no "
                         f"measured-only FMU of its own; name one with --set plant.fmu=PATH")
    out = ["plant.kind=fmu", f"plant.fmu={measured[0]}"]
    if scenario.controller.settings.get("estimator", "perfect") == "perfect":
        try:   # a controller with an estimator stage (one that reads no state needs none)
            load_scenario(scenario.source, [*overrides, *out, "controller.estimator=ekf"])
        except ScenarioError:
            return out, None
        out.append("controller.estimator=ekf")
        return out, '--plant fmu-measured exposes no plant state: estimator set to "ekf"'
    return out, None


def relief_set_kpa(model, params) -> float | None:
    """The safety-valve set pressure [kPa] of a plant whose description has one (``relief_set_kpa``),
    else None."""
    fn = getattr(model, "relief_set_kpa", None)
    return fn(params) if fn is not None else None


def score(traj, scenario) -> dict:
    """Metrics of a trajectory (:func:`districtfr.cosim.metrics.compute_metrics` over t ≥ 0, the
    market's score from the recorded ``signal``); plant, market, limits and reference scale from
    ``scenario`` (a resolved scenario dict or a :class:`~districtfr.cosim.scenario.Scenario`, see
    :func:`run_settings`). A scenario whose controller does not enforce a band is still scored against
    the plant's supply band, the band promised to customers, so that runs with and without the
    constraint compare on one yardstick (paper Fig. 5 vs 6). An empty dict with a ``"note"`` if the
    run is too short (fewer than 2 samples at t ≥ 0)."""
    kw = run_settings(scenario)
    band = tuple(kw["band_kpa"]) if kw["band_kpa"] is not None else (-math.inf, math.inf)
    try:
        return compute_metrics(traj, model=kw["model"], market=kw["market"], band_kpa=band,
                               u_min=tuple(kw["u_min"]), u_max=tuple(kw["u_max"]), t_from_s=0.0,
                               signal=traj["signal"].to_numpy(dtype=float), amplitude_mw=kw["amplitude_mw"],
                               nominal_mw=kw["nominal_mw"], ok_status=OK_STATUSES,
                               relief_kpa=relief_set_kpa(kw["model"], kw["params"]))
    except (ValueError, KeyError) as exc:
        return {"note": f"no metrics: {exc}"}


def draw_figures(traj, fig_dir: Path, scenario, *, label: str | None = None, title: str | None = None) -> list[Path]:
    """The run figure (outputs with references and the pressure band, inputs, solve times) and, for
    a plant that has one, the (y1, y2) portrait with the equilibrium and input-limit lines (paper
    Fig. 9), PNG and PDF in ``fig_dir`` (``run.*``, ``portrait.*``). Limits and model from
    ``scenario`` (resolved dict or :class:`~districtfr.cosim.scenario.Scenario`, see
    :func:`run_settings`)."""
    kw = run_settings(scenario)
    title = title or kw["name"]
    written = list(save_figure(plot_run(traj, title=title, band_kpa=kw["band_kpa"], label=label,
                                        model=kw["model"]),
                               Path(fig_dir) / "run"))
    fig = portrait({label or "run": traj}, kw, title=title)
    if fig is not None:
        written += save_figure(fig, Path(fig_dir) / "portrait")
    return written


def portrait(trajs: dict, settings: Mapping, *, title=None):
    """(y1 [MW], y2 [MJ/s]) portrait of ``trajs`` (label → trajectory) with the guides the plant's
    description draws beside it (``portrait_guides``: the two-site plant's equilibrium line, the
    lines of the input limits for quasi-steady flows, points A and B of paper Fig. 9); None for a
    plant without them. ``settings``: :func:`run_settings` of the run."""
    guides = getattr(settings["model"], "portrait_guides", None)
    if guides is None:
        return None
    g = guides(settings["params"], tuple(settings["u_min"]), tuple(settings["u_max"]))
    return plot_portrait(trajs, equilibrium_line=g["equilibrium_line"], input_limit_lines=g["input_limit_lines"],
                         title=title, points=g["points"])


#: override prefixes that a figure's other runs share with the main run (``--set run.duration_s=…``)
SHARED_OVERRIDE_PREFIXES = ("run.", "plant.", "signal.")


def run_figure(scenario, main: RunResult, *, overrides=(), progress_factory=None,
               plant_kind: str | None = None, stop=None) -> dict:
    """Run the other runs of the scenario's ``[figure]`` and draw the paper's overlay figure.

    Each other run is recorded as a full run directory under ``<main run>/figure_runs/<label>/``.
    The command-line ``overrides`` apply to them too: all of them to a variant of this scenario (an
    entry with ``set`` only), those of the run, plant and signal sections to another scenario file,
    so a shortened main run is compared with equally short runs. Draws ``figures/paper.*`` (outputs,
    band, inputs) and ``figures/paper_portrait.*`` (the (y1, y2) portrait) in the main run directory.
    Returns label → run metrics.
    """
    spec = scenario.figure
    shared = [o for o in overrides if o.split("=", 1)[0].strip().startswith(SHARED_OVERRIDE_PREFIXES)]
    trajs, metrics = {}, {}
    for fr in spec.runs:
        if fr.is_main:
            trajs[fr.label] = load_run(main.run_dir)[0]
            metrics[fr.label] = main.metrics
            continue
        # a variant of this scenario takes every command-line override; another scenario file only
        # those of the run, plant and signal (its controller settings are its own)
        inherited = list(overrides) if fr.scenario is None else shared
        other = load_scenario(fr.scenario or scenario.source, [*inherited, *fr.overrides])
        other = dataclasses.replace(other, figure=None)
        res = run_scenario(other, run_dir=main.run_dir / "figure_runs" / figure_run_slug(fr.label),
                           progress=progress_factory(fr.label) if progress_factory else None,
                           plant_kind=plant_kind, figures=False, stop=stop)
        trajs[fr.label] = load_run(res.run_dir)[0]
        metrics[fr.label] = res.metrics
    draw_paper_figure(trajs, main.metadata.get("scenario") or resolve(scenario), main.run_dir / "figures")
    return metrics


def figure_run_slug(label: str) -> str:
    """The directory name of a figure run under ``<main run>/figure_runs/``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_") or "run"


def figure_runs_on_disk(run_dir: Path, resolved: Mapping) -> list[tuple[str, Path]] | None:
    """(label, run directory) of each run of the paper figure of a recorded main run, in colour
    order, from its resolved scenario's ``figure`` section; ``None`` if it has no figure or one of
    its other runs is not on disk (e.g. a ``--main-only`` run)."""
    spec = (resolved or {}).get("figure") or {}
    out = []
    for fr in spec.get("runs") or []:
        is_main = not fr.get("scenario") and not fr.get("set")
        d = Path(run_dir) if is_main else Path(run_dir) / "figure_runs" / figure_run_slug(fr["label"])
        if not (d / "metadata.json").is_file():
            return None
        out.append((fr["label"], d))
    return out or None


def draw_paper_figure(trajs: Mapping, resolved: Mapping, fig_dir: Path) -> list[Path]:
    """The paper's overlay figure of a ``[figure]``: ``paper.*`` (outputs, band, inputs, solve
    times) and ``paper_portrait.*`` in ``fig_dir``; ``trajs`` label → trajectory in colour order,
    limits and model from the main run's ``resolved`` scenario."""
    kw = run_settings(resolved)
    title = ((resolved or {}).get("figure") or {}).get("title") or kw["name"]
    fig = plot_comparison(trajs, title=title, band_kpa=kw["band_kpa"], model=kw["model"])
    written = list(save_figure(fig, Path(fig_dir) / "paper"))
    fig = portrait(trajs, kw, title=title)
    if fig is not None:
        written += save_figure(fig, Path(fig_dir) / "paper_portrait")
    return written


def run_settings(scenario) -> dict:
    """What scoring and figures need from a resolved scenario (the dict
    :func:`districtfr.cosim.scenario.resolve` returns and ``metadata["scenario"]`` stores; a
    :class:`~districtfr.cosim.scenario.Scenario` is resolved first): ``model`` (the plant's
    description), ``market``, ``band_kpa`` (the enforced band, else the plant's supply band),
    ``u_min``, ``u_max``, ``nominal_mw``, ``amplitude_mw``, ``params`` (the plant's parameters of
    ``plant.params``), ``name``. Missing entries (a run directory from an older version) take the
    defaults; unusable plant parameters fall back to the default model with a warning."""
    if isinstance(scenario, Scenario):
        scenario = resolve(scenario)
    sc = scenario if isinstance(scenario, Mapping) else {}
    cons, sig, pl = sc.get("constraints", {}), sc.get("signal", {}), sc.get("plant", {})
    model = plant_model(pl.get("model") or DEFAULT_PLANT)
    op = model.operating_point
    band = cons.get("pressure_band_kpa") or op.band_kpa
    names = {f.name for f in model.parameter_fields}
    try:
        params = model.make_params(**{k: v for k, v in (pl.get("params") or {}).items() if k in names})
    except (TypeError, ValueError) as exc:
        warnings.warn(f"the run's plant parameters are unusable ({exc}); figures use the default "
                      f"model's equilibrium and input-limit lines", RuntimeWarning, stacklevel=2)
        params = model.make_params()
    return {"model": model, "market": market_named(sig.get("market") or DEFAULT_MARKET),
            "band_kpa": None if band is None else tuple(band),
            "u_min": tuple(cons.get("u_min") or (v.min for v in model.inputs)),
            "u_max": tuple(cons.get("u_max") or (v.max for v in model.inputs)),
            "nominal_mw": sig.get("nominal_mw", op.nominal_mw),
            "amplitude_mw": sig.get("amplitude_mw", op.amplitude_mw), "params": params, "name": sc.get("name")}


def settings_from_metadata(meta: dict) -> dict:
    """:func:`run_settings` of a run's metadata (its resolved scenario)."""
    return run_settings(meta.get("scenario") or {})
