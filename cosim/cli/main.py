"""The ``cosim`` command.

::

    cosim run [SCENARIO] [--set KEY=VALUE …] [--plant python|fmu] [--out DIR] [--quiet] [--no-figures]
              [--check] [--main-only]
    cosim report RUN_DIR [RUN_DIR …] [--out DIR] [--no-figures]
    cosim report SWEEP_DIR [--metric NAME …] [--x AXIS] [--y AXIS] [--out DIR]
    cosim capacity CAPACITY.toml [--workers N | --scheduler ADDRESS] [--prices CSV] [--score S] [--journal-only]
    cosim fmu build [--force] [--output PATH]
    cosim fmu info PATH
    cosim sweep STUDY.toml [--workers N | --scheduler ADDRESS] [--out DIR] [--set KEY=VALUE …]
                [--retry-failed] [--check] [--quiet]
    cosim bench NAME [ARGS …]

``cosim run`` without a scenario runs ``scenarios/fig6.toml`` (the paper's main case) if it exists,
else ``scenarios/open_loop.toml``. A scenario with a ``[figure]`` section then runs the other runs
of that figure (e.g. Fig. 6 without the pressure constraint) and draws the paper's overlay figure;
``--main-only`` skips them. Exit codes: 0 success; 1 a run that failed part-way (its completed
steps are saved); 2 bad input (scenario, signal, FMU, run directory), reported without a traceback;
3 the run completed but the safety supervisor tripped (the plant left its safe region; see
``districtfr.cosim.loop.supervisor``); 130 interrupted with Ctrl-C, 143 terminated with SIGTERM (completed steps
saved, metadata "interrupted at step k"; a second signal while saving is ignored).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import json
import math
import os
import signal
import sys
import threading
import warnings
from pathlib import Path

from districtfr.core.paths import REPO

__all__ = ["main"]

BENCH_NAMES = ("plant", "fmu", "master", "controller", "compare", "sweep", "day", "qp", "estimator")



def _user_errors() -> tuple[type[BaseException], ...]:
    """What is bad input (exit 2, no traceback): the project's :class:`InputError`, and a file
    named on the command line that does not exist."""
    from districtfr.core.errors import InputError
    return (InputError, FileNotFoundError)


def _fmt(v, fmt: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    try:
        return fmt.format(int(v) if fmt.endswith("d}") else v)
    except (ValueError, TypeError):
        return str(v)


def metrics_table(columns: dict[str, dict], settings=None) -> str:
    """A text table: one row per metric of :func:`~districtfr.cosim.metrics.summary_rows` that some
    run has, one column per run (label → metrics); plant and market from ``settings``
    (:func:`~districtfr.cosim.runs.run_settings` of a run; default: the default plant and market)."""
    from districtfr.cosim.metrics import summary_rows
    if settings is None:
        from districtfr.cosim.market.base import market
        from districtfr.models import plant_model
        rows = summary_rows(plant_model(), market())
    else:
        rows = summary_rows(settings["model"], settings["market"])
    labels = list(columns)
    w0 = max(len(lab) for _, lab, _ in rows)
    widths = [max(12, len(lab)) for lab in labels]
    out = [" " * w0 + "  " + "  ".join(lab.rjust(w) for lab, w in zip(labels, widths))]
    for key, lab, fmt in rows:
        if not any(key in m for m in columns.values()):
            continue
        cells = [_fmt(columns[r].get(key), fmt).rjust(w) for r, w in zip(labels, widths)]
        out.append(lab.ljust(w0) + "  " + "  ".join(cells))
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------- run


def _cmd_run(args) -> int:
    from districtfr.cosim.loop.progress import ProgressBar
    from districtfr.cosim.prepare import prepare
    from districtfr.cosim.runs import run_scenario
    from districtfr.cosim.scenario import default_scenario_path, find_scenario, load_scenario

    path = find_scenario(args.scenario) if args.scenario else default_scenario_path()
    overrides = list(args.set or [])
    if args.plant == "fmu-measured":
        from districtfr.cosim.runs import measured_plant_overrides
        extra, note = measured_plant_overrides(load_scenario(path, overrides), overrides)
        if note:
            print(f"note: {note}", file=sys.stderr)
        overrides = extra + overrides
        args.plant = None
    scenario = load_scenario(path, overrides)
    if args.check or args.resolved:
        prep = prepare(scenario, plant_kind=args.plant)
        prep.plant.close()
        st = prep.settings
        if args.resolved:
            print(json.dumps(prep.resolved, indent=2, default=str))
            return 0
        print(f"{path}: valid; {st.n_steps} steps of {st.ts_s:g} s from t = {st.t0_s:g} s to "
              f"t = {st.t_at(st.n_steps):g} s; plant {prep.plant_info.get('kind')}; "
              f"controller {scenario.controller.type}")
        return 0
    progress = None if args.quiet else ProgressBar(sys.stderr, label=scenario.name)
    note = os.environ.get(_RUN_NOTE)
    if note:  # tell the guarding parent where the steps go, in case native code kills this process
        from districtfr.cosim.loop.recording import default_run_dir
        args.out = args.out or str(default_run_dir(scenario))
        Path(note).write_text(str(Path(args.out).resolve()) + "\n")
    with warnings.catch_warnings(), _interruptible() as guard:
        # the fallback warning is shown once, in the summary style, not as a Python warning line
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            result = run_scenario(scenario, run_dir=args.out, progress=progress, plant_kind=args.plant,
                                  figures=not args.no_figures, stop=guard.check)
        except BaseException as exc:
            if _interrupt_of(exc) is None:
                raise
            _print_saved(exc)
            return _interrupt_code(_interrupt_of(exc))
    _summary(result, scenario)
    if guard.fired is not None:   # a signal after the last step (while scoring or drawing)
        print(f"{signal.Signals(guard.fired).name} received after the last step: the run is complete",
              file=sys.stderr)
        return 128 + guard.fired
    if "tripped" in result.status:
        # the plant left its safe region: the run is recorded, but it is not a result to publish
        from districtfr.cosim.loop.supervisor import EXIT_TRIPPED
        print(f"  the safety supervisor tripped: see metadata.json \"supervisor\" and the trajectory's "
              f"safe_mode/supervisor_event columns (exit code {EXIT_TRIPPED})", file=sys.stderr)
        return EXIT_TRIPPED
    if scenario.figure is not None and not (args.no_figures or args.main_only) and result.status == "complete":
        with _interruptible() as guard:
            try:
                _paper_figure(args, scenario, result, overrides, stop=guard.check)
            except BaseException as exc:
                if _interrupt_of(exc) is None:
                    raise
                _print_saved(exc)
                return _interrupt_code(_interrupt_of(exc))
    return 0


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM during a run: handled alike (every completed step kept, the record
    finished as "interrupted at step k"); ``signum`` the signal (exit code 128 + signum)."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(f"{signal.Signals(signum).name} received")


def _interrupt_code(exc: BaseException) -> int:
    """130 for SIGINT (also a plain KeyboardInterrupt), 143 for SIGTERM."""
    return 128 + getattr(exc, "signum", signal.SIGINT)


def _interrupt_of(exc: BaseException | None) -> BaseException | None:
    """The KeyboardInterrupt behind ``exc`` (itself, or its cause/context: an interrupt raised inside
    native code may surface as another exception), or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


class _SignalGuard:
    """SIGINT and SIGTERM during a command: the first one is remembered and, once the loop runs,
    acted on at the next step boundary (:meth:`check`, called by the master before each step), so
    the interrupt is never raised inside a plant's or solver's native code; before the loop (set-up,
    compiling) it raises at once. Any further signal is ignored, so it cannot cut short the final
    write of the record."""

    def __init__(self) -> None:
        self.fired: int | None = None
        self.in_loop = False

    def handler(self, signum, frame) -> None:
        if self.fired is not None:
            # os.write, not print: a handler must not re-enter a buffered stream the code it
            # interrupted may be writing
            os.write(2, f"({signal.Signals(signum).name} again: still saving the record)\n".encode())
            return
        self.fired = signum
        if not self.in_loop:
            raise Interrupted(signum)

    def check(self) -> None:
        self.in_loop = True
        if self.fired is not None:
            raise Interrupted(self.fired)


@contextlib.contextmanager
def _interruptible():
    """A :class:`_SignalGuard` handling SIGINT and SIGTERM for the duration (main thread only)."""
    guard = _SignalGuard()
    if threading.current_thread() is not threading.main_thread():
        yield guard
        return
    old = {sig: signal.signal(sig, guard.handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield guard
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _paper_figure(args, scenario, result, overrides, stop=None) -> None:
    """The scenario's ``[figure]``: run the other runs it overlays and draw the paper's figure."""
    from districtfr.cosim.loop.progress import ProgressBar
    from districtfr.cosim.runs import run_figure, run_settings

    others = [r.label for r in scenario.figure.runs if not r.is_main]
    print(f"\n{scenario.figure.title or scenario.name}: {len(others)} more run(s) for the figure: "
          + "; ".join(others))
    factory = None if args.quiet else (lambda label: ProgressBar(sys.stderr, label=label))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        metrics = run_figure(scenario, result, overrides=overrides, progress_factory=factory, stop=stop,
                             plant_kind=args.plant)
    print(metrics_table(metrics, run_settings(scenario)))
    for label, m in metrics.items():
        _reversal_warning(label, m)
    fig_dir = result.run_dir / "figures"
    print(f"paper figure: {fig_dir / 'paper.png'} and {fig_dir / 'paper_portrait.png'} (and .pdf); "
          f"its other runs are in {result.run_dir / 'figure_runs'}/")


def _reversal_warning(label: str, m: dict) -> None:
    """A warning on stderr for a run whose steam flow reversed: with the authors' friction law the
    model is wrong there (k_F·U·U has the wrong sign), so the run's numbers need a second look."""
    t_rev = m.get("y2_reversal_time_s")
    if isinstance(t_rev, (int, float)) and t_rev > 0:
        print(f"warning: {label}: the steam flow between the sites reversed (y2 <= 0) for {t_rev:g} s "
              f"(min y2 {m.get('y2_min_mjps', float('nan')):.4f} MJ/s); with the default "
              f"plant.params.friction_law = \"authors\" the pipe friction has the wrong sign while it does",
              file=sys.stderr)


def _print_saved(exc: BaseException) -> None:
    for note in getattr(exc, "__notes__", []):
        print(note, file=sys.stderr)


def _chatter_warning(label: str, m: dict, model) -> None:
    from districtfr.cosim.metrics import CHATTER_WARN_PER_10MIN

    for v in model.inputs:
        n = m.get(f"{v.name}_chatter_max_per_10min")
        if isinstance(n, int) and n > CHATTER_WARN_PER_10MIN:
            print(f"warning: {label}: {v.name} reversed direction {n} times within 10 min (moves of at least "
                  f"1 % of its range): the input chatters, which wears the actuator", file=sys.stderr)


def _summary(result, scenario) -> None:
    from districtfr.cosim.runs import run_settings

    meta = result.metadata
    m = result.metrics
    plant = meta.get("plant", {})
    plant_text = plant.get("fmu", "python plant") if plant.get("kind") == "fmu" else "python plant"
    ts = scenario.run.ts_s
    t0 = scenario.run.t_start_s
    print(f"{scenario.name}: {result.status}, {result.k_end} steps of {ts:g} s "
          f"(t = {t0:g} … {t0 + result.k_end * ts:g} s)")
    print(f"  plant {plant_text}; controller {meta.get('controller', {}).get('name')}")
    for w in meta.get("warnings", []):
        print(f"  warning: {w}")
    if "note" in m:
        print(f"  {m['note']}")
    else:
        print(metrics_table({scenario.name: m}, run_settings(scenario)))
        _reversal_warning(scenario.name, m)
        _chatter_warning(scenario.name, m, scenario.plant_model)
    d = result.run_dir
    print(f"files in {d}/:")
    for name in ("trajectory.csv", "trajectory.parquet", "metadata.json", "metrics.json"):
        if (d / name).exists():
            print(f"  {name}")
    figs = sorted(p.name for p in (d / "figures").glob("*.png")) if (d / "figures").is_dir() else []
    if figs:
        print("  figures/" + ", figures/".join(figs) + " (and .pdf)")


# ------------------------------------------------------------------------------------------- report


def _run_label(d: Path, meta: dict) -> str:
    """How a recorded run is named in tables and legends: a figure run by its label in the main run's
    ``[figure]``, any other run by its scenario's name."""
    if d.parent.name == "figure_runs" and (d.parent.parent / "metadata.json").is_file():
        from districtfr.cosim.loop.recording import load_run
        from districtfr.cosim.runs import figure_run_slug

        main_meta = load_run(d.parent.parent)[1]
        for fr in ((main_meta.get("scenario") or {}).get("figure") or {}).get("runs") or []:
            if figure_run_slug(fr.get("label", "")) == d.name:
                return fr["label"]
    return (meta.get("scenario") or {}).get("name") or d.name


def _comparison_dir(run_dirs: list[Path]) -> Path:
    """Default place of ``report``'s comparison figures: ``comparison-<UTC time>`` beside the runs
    (in their common parent directory), never the working directory."""
    import datetime as _dt

    parents = [d.resolve().parent for d in run_dirs]
    common = Path(os.path.commonpath([str(p) for p in parents]))
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    out, i = common / f"comparison-{stamp}", 1
    while out.exists():
        i += 1
        out = common / f"comparison-{stamp}-{i}"
    return out


def _cmd_report(args) -> int:
    from districtfr.cosim.loop.recording import load_run
    from districtfr.cosim.plots import plot_comparison, save_figure
    from districtfr.cosim.runs import (
        draw_figures,
        draw_paper_figure,
        figure_runs_on_disk,
        portrait,
        score,
        settings_from_metadata,
    )
    from districtfr.cosim.studies.sweep import is_sweep_dir

    if any(is_sweep_dir(d) for d in args.run_dirs):
        return _sweep_report(args)
    runs = {}
    for d in map(Path, args.run_dirs):
        traj, meta = load_run(d)
        name = _run_label(d, meta)
        label, i = name, 1
        while label in runs:   # the same scenario twice: tell them apart by their folders
            i += 1
            label = f"{name} ({d.name})"
            if label in runs:
                label = f"{name} ({d.name}, {i})"
        runs[label] = (d, traj, meta)
    tables = {}
    for label, (d, traj, meta) in runs.items():
        m = score(traj, meta.get("scenario") or {})
        tables[label] = m
        status = meta.get("status", "?")
        print(f"{label}: {d}  [{status}; {len(traj)} steps]")
        if "note" in m:
            print(f"  {m['note']}")
        else:
            _reversal_warning(label, m)
        if not args.no_figures and len(traj):
            draw_figures(traj, d / "figures", meta.get("scenario") or {}, title=label)
            print(f"  figures redrawn in {d / 'figures'}")
            # a main run whose [figure] runs are on disk: its paper figure too
            members = figure_runs_on_disk(d, meta.get("scenario") or {})
            if members:
                trajs = {lab: (traj if md == d else load_run(md)[0]) for lab, md in members}
                draw_paper_figure(trajs, meta.get("scenario") or {}, d / "figures")
                print(f"  paper figure redrawn: {d / 'figures' / 'paper.png'}, paper_portrait.png "
                      f"({len(members)} runs)")
    first_settings = settings_from_metadata(next(iter(runs.values()))[2]) if runs else None
    print(metrics_table({k: v for k, v in tables.items() if "note" not in v}, first_settings) if any(
        "note" not in v for v in tables.values()) else "no run has metrics")
    if len(runs) > 1 and not args.no_figures:
        out = Path(args.out) if args.out else _comparison_dir([d for d, _, _ in runs.values()])
        trajs = {label: traj for label, (_, traj, _) in runs.items() if len(traj)}
        first_meta = next(iter(runs.values()))[2]
        kw = settings_from_metadata(first_meta)
        png, _ = save_figure(plot_comparison(trajs, band_kpa=kw["band_kpa"], model=kw["model"]), out / "comparison")
        fig = portrait(trajs, kw)
        if fig is not None:
            save_figure(fig, out / "comparison_portrait")
        from districtfr.cosim.studies.plots import plot_site_pressures
        sites = [s for s in kw["model"].roles.sites if all(s in tr for tr in trajs.values())]
        save_figure(plot_site_pressures(trajs, band_kpa=kw["band_kpa"], sites=sites), out / "comparison_sites")
        print(f"comparison figures: {png}, {out / 'comparison_portrait.png'} and "
              f"{out / 'comparison_sites.png'} (each site's pressure, y2) (and .pdf)")
    return 0


# -------------------------------------------------------------------------------------------- sweep


def _cmd_sweep(args) -> int:
    from districtfr.cosim.studies.sweep import (
        NoWorkersError,
        SweepProgress,
        check_workers,
        load_study,
        run_sweep,
        summary_table,
    )

    check_workers(args.workers)
    if args.no_worker_timeout is not None and not args.no_worker_timeout > 0:
        print(f"error: --no-worker-timeout: must be a positive number of seconds, got {args.no_worker_timeout}",
              file=sys.stderr)
        return 2
    from districtfr.cosim.scenario import find_study

    study = load_study(find_study(args.study), list(args.set or []), max_cases=args.max_cases)
    out = Path(args.out) if args.out else Path("sweeps") / study.name
    if args.check:
        print(f"{args.study}: valid; {len(study.cases)} case(s) of {study.base} over "
              f"{', '.join(study.axes) or 'no axis'}; results would go to {out}/")
        return 0
    progress = SweepProgress(None if args.quiet else sys.stderr)
    try:
        res = run_sweep(study, out, workers=args.workers, scheduler=args.scheduler,
                        retry_failed=args.retry_failed, progress=progress,
                        no_worker_timeout_s=args.no_worker_timeout or 120.0)
    except KeyboardInterrupt:
        print(f"interrupted: finished cases are kept in {out}/cases/; rerun the same command to "
              f"run only the unfinished ones", file=sys.stderr)
        return 130
    except NoWorkersError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for name, why in res.rejected.items():
        print(f"note: {out / 'cases' / name} did not count ({why}); its case was run again", file=sys.stderr)
    print(summary_table(res.results, study.axes))
    print(f"{len(res.ran)} case(s) run, {len(res.skipped)} already finished, {len(res.failed)} failed; "
          f"results: {out / 'results.parquet'}")
    for _, row in res.results[res.results["status"] == "failed"].iterrows():
        print(f"  case {row['case_index']} {row['overrides']}: {row['error']}", file=sys.stderr)
    return 1 if res.failed else 0


def _sweep_report(args) -> int:
    """``cosim report SWEEP_DIR``: the results table, a heat map of the metric over two axes and the
    metric against each varying axis (one curve per value of the other)."""
    from districtfr.cosim.plots import save_figure
    from districtfr.cosim.studies.plots import plot_heatmap, plot_metric_curves, varying_axes
    from districtfr.cosim.studies.sweep import AXIS_COLUMNS_KEY, read_results, summary_table

    if len(args.run_dirs) != 1:
        print("error: give one sweep directory (results of several sweeps are not merged)", file=sys.stderr)
        return 2
    from districtfr.cosim.studies.sweep import REJECTED_KEY

    d = Path(args.run_dirs[0])
    df = read_results(d)
    rejected = df.attrs.get(REJECTED_KEY, {})
    for name, why in rejected.items():
        print(f"rejected: {d / 'cases' / name}: {why}", file=sys.stderr)
    if df.empty:
        print(f"error: {d}: no finished case" + (f" that counts ({len(rejected)} rejected)" if rejected else " yet"),
              file=sys.stderr)
        return 2
    axes = [a for a in (df.attrs.get(AXIS_COLUMNS_KEY) or []) if a in df.columns]
    metrics = args.metric or ["pjm_composite"]
    unknown = [m for m in metrics if m not in df.columns]
    bad_axes = [a for a in (args.x, args.y) if a is not None and a not in df.columns]
    if unknown or bad_axes:
        print(f"error: {d}: unknown metric(s) {unknown + bad_axes}; axes: {', '.join(axes) or 'none'}; "
              f"metrics: {', '.join(c for c in df.columns if c not in axes)}", file=sys.stderr)
        return 2
    print(summary_table(df, axes, metrics=[m for m in metrics if m != "status"]))
    # bad files in the journal are bad input: named above, left out of the table and the figures
    rc = 2 if rejected else 0
    if rejected:
        print(f"{len(rejected)} case file(s) rejected; the table and figures use the {len(df)} verified",
              file=sys.stderr)
    if args.no_figures:
        return rc
    vary = varying_axes(df, axes)
    x = args.x or (vary[0] if vary else None)
    y = args.y or next((a for a in vary if a != x), None)
    out = Path(args.out) if args.out else d / "figures"
    written = []
    for m in metrics:
        slug = m.replace("/", "_")
        if x is not None and y is not None:
            written.append(save_figure(plot_heatmap(df, m, x, y), out / f"heatmap_{slug}")[0])
        for a in ([x] if args.x else vary):
            if a is None:
                continue
            other = y if a == x and y is not None else next((b for b in vary if b != a), None)
            written.append(save_figure(plot_metric_curves(df, m, a, other),
                                       out / f"curves_{slug}_vs_{a.replace('.', '_')}")[0])
    for p in written:
        print(f"figure: {p} (and .pdf)")
    return rc


# ------------------------------------------------------------------------------------------ capacity


def _cmd_capacity(args) -> int:
    from districtfr.cosim.studies.capacity import capacity_table, load_capacity_study, run_capacity
    from districtfr.cosim.studies.sweep import SweepProgress, check_workers

    check_workers(args.workers)

    from districtfr.cosim.scenario import find_study

    study = load_capacity_study(find_study(args.study), min_score=args.score, prices=args.prices,
                                overrides=list(args.set or []))
    out = Path(args.out) if args.out else Path("sweeps") / f"capacity-{study.name}"
    progress = SweepProgress(None if args.quiet else sys.stderr)
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr))
    try:
        res = run_capacity(study, out, workers=args.workers, scheduler=args.scheduler, progress=progress,
                           log=log, journal_only=args.journal_only)
    except KeyboardInterrupt:
        print(f"interrupted: finished runs are kept in {out}/sweep/; rerun the same command to continue",
              file=sys.stderr)
        return 130
    print(capacity_table(res.table))
    if "unpriced_hours" in res.table and res.table["unpriced_hours"].sum():
        print(f"note: {int(res.table['unpriced_hours'].sum())} scored hour(s) had no price in {study.prices} "
              f"and earned nothing (column unpriced_hours)", file=sys.stderr)
    runs = out / "runs.parquet"
    print(f"table: {out / 'capacity.csv'}" + (f"; runs: {runs}" if runs.is_file() else "")
          + (f"; figure: {res.figure} (and .pdf)" if res.figure else ""))
    return 0


# ---------------------------------------------------------------------------------------------- fmu


def _cmd_fmu(args) -> int:
    from districtfr.fmus import build

    if args.fmu_cmd == "build":
        if args.model is not None:
            return build.run_build(args)
        from districtfr.models import plant_model
        try:
            model = plant_model(args.plant)
        except ValueError as exc:
            print(f"error: --plant: {exc}", file=sys.stderr)
            return 2
        return build.run_build(args, spec=model.fmu_spec(measured_only=args.measured_only))
    p = Path(args.path)
    if not p.is_file():
        print(f"error: {p}: FMU file not found", file=sys.stderr)
        return 2
    if args.fmu_cmd == "sign":
        import zipfile

        from districtfr.cosim.plants.archive import FMUArchiveError, sign_fmu
        try:
            sums = sign_fmu(p)
        except (zipfile.BadZipFile, FMUArchiveError) as exc:
            print(f"error: {p}: cannot sign: {exc}", file=sys.stderr)
            return 2
        for name, h in sums.items():
            print(f"{h}  {name}")
        print(f"{p}: {len(sums)} binary checksum(s) recorded in extra/districtfr/SHA256SUMS")
        return 0
    try:
        print(build.fmu_info(p))
    except Exception as exc:  # fmpy raises plain Exceptions for archives it cannot read
        print(f"error: {p}: cannot read the FMU: {exc}", file=sys.stderr)
        return 2
    return 0


# -------------------------------------------------------------------------------------------- bench


def available_benchmarks() -> list[str]:
    """Benchmark names whose module ``districtfr.cosim.bench.<name>`` exists."""
    return [n for n in BENCH_NAMES if importlib.util.find_spec(f"districtfr.cosim.bench.{n}") is not None]


def _bench_list() -> str:
    """The benchmarks and the first line of each one's docstring (read from its source, not imported:
    building the parser must stay cheap)."""
    import ast

    lines = ["benchmarks:"]
    for name in available_benchmarks():
        spec = importlib.util.find_spec(f"districtfr.cosim.bench.{name}")
        try:
            doc = ast.get_docstring(ast.parse(Path(spec.origin).read_text(encoding="utf-8"))) or ""
        except (OSError, SyntaxError, TypeError):
            doc = ""
        first = doc.strip().splitlines()[0] if doc.strip() else ""
        first = first.removeprefix("Benchmark: ").removeprefix("Benchmark of ")
        lines.append(f"  {name:<11} {first}")
    return "\n".join(lines)


def _cmd_bench(args) -> int:
    names = available_benchmarks()
    if args.name not in names:
        print(f"error: unknown benchmark {args.name!r}; available: {', '.join(names) or 'none'}",
              file=sys.stderr)
        return 2
    mod = importlib.import_module(f"districtfr.cosim.bench.{args.name}")
    rc = mod.main(list(args.args))
    return rc if isinstance(rc, int) else 0


def _cmd_robustness(args) -> int:
    from districtfr.core.lock import FolderLock
    from districtfr.cosim.scenario import load_scenario
    from districtfr.cosim.studies import robustness as rb
    from districtfr.cosim.studies.sweep import check_workers

    check_workers(args.workers)
    base = Path(args.scenario) if args.scenario else REPO / "scenarios" / "fig6.toml"
    try:
        rb._order(rb.cases(0.0, load_scenario(base).plant_model.make_params()), args.case or None)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    day = args.day is not None
    overrides = list(args.set or [])
    if day:
        sc = load_scenario(base, [f"signal.file={args.day}"])
        s = sc.market.load_signal(sc.signal.file, column=sc.signal.column)
        span = float(s.t_s[-1] - s.t_s[0]) + s.dt_s
        overrides = [f"signal.file={args.day}", f"run.duration_s={span}", *overrides]
    out = Path(args.out or ("robustness-day" if day else "robustness-fig6"))
    ests = tuple(e.strip() for e in args.estimators.split(","))
    bad = [e for e in ests if e not in rb.ESTIMATORS]
    if bad:
        print(f"error: --estimators: unknown {', '.join(map(repr, bad))}; choose from "
              f"{', '.join(rb.ESTIMATORS)}", file=sys.stderr)
        return 2
    if out.exists() and not out.is_dir():
        print(f"error: --out {out}: exists and is not a folder; choose another --out", file=sys.stderr)
        return 2
    with FolderLock(out, "robustness matrix"):
        return _robustness_locked(args, rb, base, out, day, overrides, ests)


def _robustness_locked(args, rb, base, out, day, overrides, ests) -> int:
    print(f"robustness matrix on {base.name}{' with ' + args.day if day else ''}: "
          f"estimators {', '.join(ests)}; run directories in {out / 'runs'}")
    if args.workers:
        df = rb.run_matrix_sweep(base, out, workers=args.workers, extra_overrides=overrides,
                                 estimators=ests, only=args.case or None,
                                 reference_only=args.reference_only, plant=args.plant)
    else:
        df = rb.run_matrix(base, out, extra_overrides=overrides, estimators=ests,
                           only=args.case or None, plant=args.plant,
                           reference_only=args.reference_only)
    print(rb.format_table(df))
    title = f"robustness: {base.stem}" + (f" on {Path(args.day).name}" if day else "")
    fig = rb.plot(df, out / "robustness.png", title)
    print(f"table: {out / 'robustness.csv'}; figure: {fig}")
    met, n, missed = rb.summary(df)
    if n:
        unjudged = int((df.pjm[df.estimator == "ekf"] == "not judged").sum())
        off_unjudged = int((df.offset[df.estimator == "ekf"] == "not judged").sum())
        print(f"EKF cells meeting every criterion: {met} of {n}"
              + (f"; missed: {', '.join(missed)}" if missed else "")
              + (f"; PJM not judged in {unjudged} (no perfect-model run to compare with, or too short "
                 "for a score)" if unjudged else "")
              + (f"; offset not judged in {off_unjudged} (fewer than {rb.MIN_INACTIVE_STEPS} band-inactive "
                 f"steps: too short to tell an offset from the signal's trend)" if off_unjudged else ""))
    return 1 if missed else 0


# --------------------------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cosim", description="Co-simulate the two-site plant under a controller.")
    sub = ap.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="run a scenario file", description="Run a scenario: record, score, draw.")
    r.add_argument("scenario", nargs="?", help="scenario TOML (default: scenarios/fig6.toml if it exists, "
                                               "else scenarios/open_loop.toml)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario entry (repeatable), e.g. --set run.duration_s=600: the run "
                        "ends at t = 600 s, after the lead-in from run.t_start_s (-180 s in the paper's "
                        "scenarios)")
    r.add_argument("--plant", choices=("python", "fmu", "fmu-measured"),
                   help="override plant.kind; fmu-measured: the FMU exposing only its inputs and measured "
                        "outputs, with the EKF")
    r.add_argument("--out", metavar="DIR", help="run directory (default: <run.output_dir>/<name>-<time>)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--no-figures", action="store_true", help="do not draw figures")
    r.add_argument("--check", action="store_true", help="validate the scenario (and build its objects), do not run")
    r.add_argument("--resolved", action="store_true",
                   help="print the scenario as it would run (every default filled in, JSON), do not run")
    r.add_argument("--main-only", action="store_true",
                   help="skip the other runs of the scenario's [figure] (the paper's overlay figure)")
    r.set_defaults(func=_cmd_run)

    rp = sub.add_parser(
        "report", help="redraw and tabulate saved runs (or a sweep directory)",
        description="Score saved runs again from their trajectories and resolved scenarios, print one "
                    "table of their metrics, redraw each run's figures (and the paper figure of a run "
                    "whose [figure] runs are in its figure_runs/), and, for several runs, draw them "
                    "overlaid (comparison.png, comparison_portrait.png), labelled by scenario name. "
                    "Given a sweep directory (cosim sweep), map its metrics over the study's axes.")
    rp.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                    help="run directories written by cosim run, or one sweep directory")
    rp.add_argument("--out", metavar="DIR", help="where the comparison figures of several runs go (default: "
                                                  "comparison-<UTC time> beside the runs)")
    rp.add_argument("--no-figures", action="store_true", help="only the table: draw nothing")
    rp.add_argument("--metric", action="append", metavar="NAME",
                    help="sweep directory: the metric to map (repeatable; default pjm_composite)")
    rp.add_argument("--x", metavar="AXIS",
                    help="sweep directory: the heat map's x axis (default: the first varying axis)")
    rp.add_argument("--y", metavar="AXIS", help="sweep directory: the heat map's y axis (default: the next one)")
    rp.set_defaults(func=_cmd_report)

    cp = sub.add_parser("capacity", help="largest regulation capacity per heat demand and formulation",
                        description="Bisect signal.amplitude_mw per heat-demand level and formulation so that "
                                    "every day keeps each site's band, no y2 reversal and the PJM score.")
    cp.add_argument("study", metavar="CAPACITY.toml")
    cp.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: the CPU count)")
    cp.add_argument("--scheduler", metavar="ADDRESS", help="use a running Dask scheduler")
    cp.add_argument("--out", metavar="DIR", help="output directory (default: sweeps/capacity-<name>)")
    cp.add_argument("--score", type=float, metavar="S", help="required PJM composite (default: the file's, else 0.75)")
    cp.add_argument("--prices", metavar="CSV", help="hourly prices: hour, capability_usd_per_mwh, "
                                                  "performance_usd_per_mwh, mileage_ratio")
    cp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override for every formulation")
    cp.add_argument("--journal-only", action="store_true",
                    help="run nothing: the table and figure of the runs already in --out (an interrupted "
                         "study: unresolved levels with the bracket learnt so far)")
    cp.add_argument("--quiet", action="store_true")
    cp.set_defaults(func=_cmd_capacity)

    sw = sub.add_parser("sweep", help="run a study: many closed-loop runs on Dask",
                        description="Run every case of a study file (a base scenario and axes to vary) "
                                    "on a Dask cluster; rerunning continues an interrupted sweep.")
    sw.add_argument("study", metavar="STUDY.toml")
    sw.add_argument("--workers", type=int, metavar="N",
                    help="local worker processes, one thread each (default: the CPU count)")
    sw.add_argument("--scheduler", metavar="ADDRESS",
                    help="use a running Dask scheduler (e.g. tcp://127.0.0.1:8786) instead of a local cluster")
    sw.add_argument("--out", metavar="DIR", help="output directory (default: sweeps/<study name>)")
    sw.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a key of the base scenario for every case (repeatable)")
    sw.add_argument("--retry-failed", action="store_true", help="rerun cases whose row says failed")
    sw.add_argument("--max-cases", type=int, metavar="N",
                    help="allow a study of up to N cases (default: the file's max_cases, else 1000)")
    sw.add_argument("--no-worker-timeout", type=float, metavar="S",
                    help="end the sweep (exit 1, journal kept) after S seconds without a live worker "
                         "(default 120)")
    sw.add_argument("--check", action="store_true", help="validate the study, do not run")
    sw.add_argument("--quiet", action="store_true", help="no progress lines")
    sw.set_defaults(func=_cmd_sweep)

    f = sub.add_parser("fmu", help="build or inspect FMUs")
    fsub = f.add_subparsers(dest="fmu_cmd", required=True)
    fb = fsub.add_parser("build", help="build the plant FMU, or any CasADi model's (if missing or stale)")
    from districtfr.fmus.build import add_build_arguments
    add_build_arguments(fb)
    fb.add_argument("--plant", default="twosite", metavar="MODEL",
                    help="the plant description whose FMU to build (default twosite; ignored with --model)")
    fi = fsub.add_parser("info", help="print an FMU's interface")
    fi.add_argument("path")
    fs = fsub.add_parser("sign", help="record the SHA-256 of an FMU's binaries (after rebuilding them yourself "
                                      "from its sources, e.g. with fmpy compile)")
    fs.add_argument("path")
    f.set_defaults(func=_cmd_fmu)

    rb = sub.add_parser("robustness", help="the controller on a plant that is not its model: the mismatch matrix",
                        description="Run the robustness matrix (parameter errors and seeded random draws of them, "
                                    "heat-demand steps, sensor noise and faults) with the EKF, with the "
                                    "controller that knows each plant "
                                    "(its perfect-model run) and with the full-state assumption; table "
                                    "(CSV + printed) and one figure, each cell met/missed. Exit 0 when every "
                                    "EKF cell meets every criterion, 1 when one misses, 2 on bad options.")
    rb.add_argument("scenario", nargs="?", help="base scenario (default scenarios/fig6.toml, 40 min)")
    rb.add_argument("--day", metavar="SIGNAL_CSV",
                    help="run on this RegD day instead (e.g. regd_pjm_2020-07-17_2s.csv, the whole file)")
    rb.add_argument("--set", action="append", metavar="KEY=VALUE", help="override of the base scenario")
    rb.add_argument("--case", action="append", metavar="NAME", help="run only this case (repeatable)")
    rb.add_argument("--estimators", default="ekf,known,perfect",
                    help="comma-separated from ekf, perfect, known (default all three); known: the full "
                         "state with the true plant's parameters (and its mid-run changes) as the model, "
                         "each cell's own perfect-model reference")
    rb.add_argument("--reference-only", action="store_true",
                    help="run estimator 'perfect' on the nominal case only (the PJM reference), "
                         "not on every case")
    rb.add_argument("--plant", choices=("python", "fmu", "fmu-measured"), default="python",
                    help="the Python model, the FMU, or the FMU exposing only its inputs and measured "
                         "outputs (fmus/TwoSiteDHCMeasured.fmu; the full-state cells then use the FMU)")
    rb.add_argument("--workers", type=int, metavar="N",
                    help="run the cells on the Dask sweep engine with N local processes "
                         "(districtfr.cosim.studies.sweep)")
    rb.add_argument("--out", metavar="DIR", help="output directory (default robustness-fig6 / robustness-day)")
    rb.set_defaults(func=_cmd_robustness)

    b = sub.add_parser("bench", help="run a benchmark: " + ", ".join(BENCH_NAMES), add_help=True,
                       description="Speed benchmarks: median, p99 and max, with ratios against a baseline "
                                   "measured in the same process. `cosim bench NAME --help` shows the "
                                   "options of one.",
                       epilog=_bench_list(), formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("name", metavar="NAME", help="the benchmark (see the list below)")
    b.add_argument("args", nargs=argparse.REMAINDER, help="arguments passed to the benchmark")
    b.set_defaults(func=_cmd_bench)
    return ap


# ------------------------------------------------------------------------------------ crash guard

_CHILD = "COSIM_GUARDED_CHILD"
_RUN_NOTE = "COSIM_RUN_NOTE"
_PARENT = "COSIM_GUARD_PID"


def _follow_parent(parent_pid: int, poll_s: float = 0.5) -> None:
    """In the guarded child: end as if terminated (SIGTERM: the completed steps are saved, metadata
    "interrupted") once the guarding parent is gone — killed with SIGKILL, it cannot pass a signal
    on, and a run left going in the background would hold its run directory and the CPU."""
    import time

    def watch():
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:
                os.kill(os.getpid(), signal.SIGTERM)
                return

    if os.getppid() != parent_pid:   # already orphaned before the watch began
        os.kill(os.getpid(), signal.SIGTERM)
    threading.Thread(target=watch, name="cosim-parent-watch", daemon=True).start()


def _guarded_run(argv: list[str]) -> int:
    """``cosim run`` in a child process, so that a crash in native code (an FMU's binary, a compiled
    controller) ends with a message saying so and where the completed steps are, instead of the
    shell's bare "Segmentation fault". The child's exit code is returned as it is, or 128 + the
    signal that killed it. The child runs in its own process group and SIGINT (Ctrl-C), SIGTERM and
    SIGHUP sent to this process are passed on to it once, so it handles them as without the guard.
    ``COSIM_NO_GUARD=1`` runs in this process instead."""
    import signal
    import subprocess
    import tempfile

    fd, note = tempfile.mkstemp(prefix="cosim-run-", suffix=".txt")
    os.close(fd)
    crash = note + ".crash"
    env = dict(os.environ, **{_CHILD: "1", _RUN_NOTE: note, "COSIM_CRASH_LOG": crash,
                              _PARENT: str(os.getpid())})
    proc = subprocess.Popen([sys.executable, "-m", "districtfr.cosim.cli", *argv], env=env, process_group=0)
    forwarded = {}

    def forward(signum, _frame):
        proc.send_signal(signum)

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        forwarded[sig] = signal.signal(sig, forward)
    try:
        while True:
            try:
                rc = proc.wait()
                break
            except InterruptedError:  # pragma: no cover (PEP 475 retries; kept for clarity)
                continue
    finally:
        for sig, handler in forwarded.items():
            signal.signal(sig, handler)
    try:
        if rc < 0:
            _report_crash(-rc, Path(note).read_text().strip(), crash)
            return 128 - rc
        return rc
    finally:
        Path(note).unlink(missing_ok=True)
        Path(crash).unlink(missing_ok=True)


def _report_crash(signum: int, run_dir: str, crash_log: str) -> None:
    import signal
    try:
        name = signal.Signals(signum).name
    except ValueError:
        name = f"signal {signum}"
    import re
    where = ""
    try:  # the frames faulthandler wrote, innermost first: which call was in native code
        text = Path(crash_log).read_text(errors="replace")
    except OSError:
        text = ""
    # all threads are dumped; the crashing one is "Current thread" (the others, e.g. the parent
    # watch, were only sleeping)
    cur = re.search(r"Current thread[^\n]*\n(.*?)(?:\n\s*\n|\Z)", text, re.S)
    frames = re.findall(r'File "([^"]+)", line (\d+) in (\S+)', cur.group(1) if cur else text)
    if frames:
        def show(f):
            return f"{Path(f[0]).name}:{f[1]} in {f[2]}"
        ours = next((f for f in frames if "site-packages" not in f[0]), None)
        where = f" (in {show(frames[0])}" + (f", called from {show(ours)}" if ours and ours != frames[0] else "") + ")"
    print(f"error: the run was killed by {name} inside native code{where}: the plant FMU's binary "
          f"or compiled controller code crashed the process.", file=sys.stderr)
    if run_dir and Path(run_dir, "trajectory.csv").is_file():
        with open(Path(run_dir, "trajectory.csv"), "rb") as f:
            steps = max(0, sum(1 for _ in f) - 1)
        _mark_crashed(Path(run_dir), steps, name)
        print(f"  {steps} completed step(s) are kept in {Path(run_dir, 'trajectory.csv')} "
              f"(load_run reads them; metadata.json says the run crashed).", file=sys.stderr)
    elif run_dir:
        print(f"  no step was completed; the run directory was {run_dir}", file=sys.stderr)
    print("  If the FMU is not one of this project's, check it with `fmpy validate` and its "
          "vendor; for this project's FMU, rebuild it with `cosim fmu build --force`.", file=sys.stderr)


def _show_build_messages() -> None:
    """One-time build messages of the package ("compiling … once") on stderr, as plain lines."""
    import logging

    log = logging.getLogger("districtfr")
    if not any(getattr(h, "_cosim", False) for h in log.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(message)s"))
        h._cosim = True
        log.addHandler(h)
        log.setLevel(logging.INFO)


def _mark_crashed(run_dir: Path, steps: int, signal_name: str) -> None:
    """metadata.json of a run the child left "running": crashed at step k, with the end time."""
    import json

    from districtfr.cosim.loop.recording import _now, _write_json
    meta_path = run_dir / "metadata.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError):
        return
    if meta.get("status") != "running":
        return
    meta.update(status=f"crashed at step {steps}: {signal_name} in native code", steps_completed=steps,
                ended=_now())
    try:
        _write_json(meta_path, meta)
    except OSError:
        pass


def main(argv=None) -> int:
    if argv is None and sys.argv[1:2] == ["run"] and not os.environ.get(_CHILD) \
            and not os.environ.get("COSIM_NO_GUARD"):
        return _guarded_run(sys.argv[1:])
    if os.environ.get(_CHILD) and os.environ.get(_PARENT, "").isdigit():
        _follow_parent(int(os.environ[_PARENT]))
    if os.environ.get("COSIM_CRASH_LOG"):
        import faulthandler
        # the guarding parent reads the innermost frame from this file after a crash
        faulthandler.enable(open(os.environ["COSIM_CRASH_LOG"], "w"))  # noqa: SIM115 (kept open)
    args = build_parser().parse_args(argv)
    _show_build_messages()
    try:
        return args.func(args)
    except _user_errors() as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        _print_saved(exc)
        print("interrupted", file=sys.stderr)
        return _interrupt_code(exc)
    except Exception as exc:
        # a run that failed part-way: say where and what is saved, without a traceback
        # (COSIM_TRACEBACK=1 shows it, for debugging)
        if os.environ.get("COSIM_TRACEBACK"):
            raise
        if _interrupt_of(exc) is not None:   # an interrupt that surfaced as another exception
            _print_saved(exc)
            print("interrupted", file=sys.stderr)
            return _interrupt_code(_interrupt_of(exc))
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        _print_saved(exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
