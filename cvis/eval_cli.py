"""``cvis eval ...``: argument parsing and printing only (the work is in :mod:`sim.paper_trials`,
:mod:`obu.eval_real` and :mod:`cvis.eval_plots`).

* ``cvis eval paper``: the paper's experiments (Tables 3-5) on the simulator, published figure / the paper's
  method / ours, with the goal check; the driving-simulator rows with virtual calibration points (the paper's
  setup, goals apply) and again with real loop calibration (no published figure, no goal; see
  :mod:`sim.paper_trials`);
* ``cvis eval real DIR``: the reckoning on a real drive with virtual loops every N metres.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Sequence
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from cvis.errors import CliError, check_output_file
from cvis.termination import sigterm_raises

if TYPE_CHECKING:
    from obu.eval_real import Drive, RealGoal
    from obu.reckoning.realdrive import DriveResult
    from sim.paper_trials import PaperReport

app = typer.Typer(no_args_is_help=True, help="Evaluation: the paper's experiments, and a real drive.")


class MethodChoice(StrEnum):
    OURS = "ours"
    PAPER = "paper"
    BOTH = "both"


class YawChoice(StrEnum):
    STEERING = "steering"
    FUSED = "fused"


@app.callback()
def _eval() -> None:
    """Evaluation: the paper's experiments, and a real drive."""


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.{digits}f}"


def _stdout_console() -> Console:
    """Tables to stdout; wide when not a terminal (pipes, files, tests) so that columns are not squeezed."""
    return Console(file=sys.stdout, width=None if sys.stdout.isatty() else 220)


def _write_json(path: Path, data: Any) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise CliError(f"--json {path}: cannot write: {exc}") from None


def _plot_dir(path: Path | None) -> Path | None:
    if path is None:
        return None
    if path.exists() and not path.is_dir():
        raise CliError(f"--plot {path}: not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--plot {path}: cannot create: {exc}") from None
    return path


def _parse_spacings(text: str) -> list[float]:
    out = []
    for item in text.split(","):
        item = item.strip()
        try:
            value = float(item)
        except ValueError:
            raise CliError(f"--spacing {text!r}: {item!r} is not a number (expected e.g. 100,250,500)") from None
        if not (math.isfinite(value) and 10.0 <= value <= 100_000.0):
            raise CliError(f"--spacing {text!r}: {item!r} must be between 10 and 100000 m")
        out.append(value)
    if not out:
        raise CliError(f"--spacing {text!r}: no spacing given")
    return out


# ---------------------------------------------------------------------------------------------------------------- paper
@app.command("paper")
def paper_cmd(
    trials_scale: Annotated[float, typer.Option("--trials-scale", help="multiply every trial count (>= 1 trial "
                                                "each); 1.0 = the paper's counts")] = 1.0,
    seed: Annotated[int, typer.Option("--seed", help="base seed; every trial's seed is derived from it")] = 0,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the table as JSON")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="write the Figure 13/14 plots (PNG) here")] = None,
    only: Annotated[str | None, typer.Option("--only", help="comma-separated rows to run (default all): "
                                             "field1, field2, sim_lane_change, loop_lane_change, sim_turn, "
                                             "loop_turn, real_lane_change, loop_real_lane_change, real_turn, "
                                             "loop_real_turn (sim_*/real_*: virtual calibration points as in "
                                             "the paper; loop_*: real loops)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
    workers: Annotated[int, typer.Option("--workers", help="processes (spawn pool) running the row groups in "
                                         "parallel; 1: in this process")] = 2,
) -> None:
    """Reproduce the paper's experiments (Tables 3-5) on the simulator: published / paper's method / ours."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from sim import paper_trials as pt

    if not (math.isfinite(trials_scale) and 0.0 < trials_scale <= 10.0):
        raise CliError(f"--trials-scale {trials_scale}: must be in (0, 10]")
    if seed < 0:
        raise CliError(f"--seed {seed}: must be >= 0")
    if not 1 <= workers <= 16:
        raise CliError(f"--workers {workers}: must be between 1 and 16")
    if json_path is not None:
        check_output_file(json_path, "--json")  # now, not after the experiments
    from road_db import default_db_path
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex

    plot_dir = _plot_dir(plot)
    index = RoadIndex.build(load_road_db(default_db_path()))
    keys = None if only is None else [k.strip() for k in only.split(",") if k.strip()]
    if keys is not None:
        known = [e.key for e in pt.EXPERIMENTS]
        bad = [k for k in keys if k not in known]
        if bad or not keys:
            raise CliError(f"--only {only!r}: unknown row(s) {', '.join(bad) or '(none given)'}; known: "
                           f"{', '.join(known)}")
    plan = pt.plan_experiments(index, seed=seed, trials_scale=trials_scale, keys=keys)
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} worlds + runs"), TimeElapsedColumn(), console=console,
                  disable=quiet, transient=False) as progress:
        task = progress.add_task("paper trials", total=pt.count_runs(plan) + pt.count_worlds(plan))

        def tick(label: str) -> None:
            progress.update(task, advance=1, description=f"{label:<40s}")

        with sigterm_raises():  # a kill ends the worker pool too (its context terminates it)
            report = pt.run_experiments(index, plan, trials_scale=trials_scale, progress=tick,
                                        keep_plot_runs=plot_dir is not None, workers=workers)
    wall_s = time.perf_counter() - t0
    out = _stdout_console()
    out.print(_paper_table(report))
    out.print(_goal_table(report))
    only_arg = "" if keys is None else f" --only {','.join(keys)}"
    out.print(f"{report.total_runs} closed-loop OBU runs over {report.worlds} simulated worlds in {wall_s:.1f} s "
              f"({workers} worker{'s' if workers > 1 else ''}); reproduce with: "
              f"cvis eval paper --seed {seed} --trials-scale {trials_scale:g}{only_arg}")
    if json_path is not None:
        data = pt.report_to_dict(report)
        data["wall_s"] = wall_s
        _write_json(json_path, data)
        out.print(f"wrote {json_path}")
    if plot_dir is not None:
        from cvis.eval_plots import paper_figures, plot_trajectory_figure

        for name, fig in paper_figures(index, report):
            out.print(f"wrote {plot_trajectory_figure(fig, plot_dir / name)}")


def _paper_table(report: PaperReport) -> Table:
    table = Table(title="The paper's experiments on the simulator (published | paper's method | ours)",
                  show_lines=False)
    for col, justify in (("scenario", "left"), ("sensors", "left"), ("calibration", "left"), ("trials", "right"),
                         ("seeds", "left"),
                         ("metric", "left"), ("published", "right"), ("paper (sim)", "right"), ("ours", "right"),
                         ("goal (ours)", "right")):
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    for row in report.rows:
        first = True
        for metric in row.metric_names:
            goal = row.goal_text(metric)
            table.add_row(
                row.title if first else "", row.sensors if first else "", row.calibration if first else "",
                str(row.trials) if first else "",
                row.seeds_text if first else "", row.metric_label(metric), _fmt(row.published.get(metric), 3),
                _fmt(row.paper.get(metric), 3), _fmt(row.ours.get(metric), 3), goal,
                end_section=metric == row.metric_names[-1],
            )
            first = False
    return table


def _goal_table(report: PaperReport) -> Table:
    table = Table(title="Goal check (ours): >= 3x smaller than the published figure, lane correct >= 99.5 %")
    for col in ("scenario", "goal", "ours", "result"):
        table.add_column(col)
    for g in report.goals:
        table.add_row(g.scenario, g.text, _fmt(g.value, 4), "[green]pass[/green]" if g.passed else "[red]FAIL[/red]")
    n_fail = sum(not g.passed for g in report.goals)
    unchecked = [r.experiment.key for r in report.rows if not r.experiment.paper_setup]
    table.caption = f"{len(report.goals) - n_fail} pass, {n_fail} FAIL" + (
        f"; not checked (loop calibration, not the paper's setup: no published figure): {', '.join(unchecked)}"
        if unchecked else "")
    return table


# ----------------------------------------------------------------------------------------------------------------- real
@app.command("real")
def real_cmd(
    data_dir: Annotated[Path, typer.Argument(help="drive directory (can0.log, ground_truth.csv)")],
    spacing: Annotated[str, typer.Option("--spacing", help="virtual loop spacings, m, comma-separated")] = (
        "100,250,500"),
    json_path: Annotated[Path | None, typer.Option("--json", help="write the rows as JSON")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="write trajectory / error plots (PNG) here")] = None,
    method: Annotated[MethodChoice, typer.Option("--method", help="ours, paper or both")] = MethodChoice.BOTH,
    yaw_source: Annotated[YawChoice, typer.Option("--yaw-source", help="ours: heading from the steering, or "
                                                  "fused with the gyro")] = YawChoice.STEERING,
    profile: Annotated[str, typer.Option("--profile", help="vehicle profile of the drive")] = "toyota_rav4_2017",
) -> None:
    """Reckoning on a real drive with virtual loops every N metres of the ground-truth path."""
    from obu.eval_real import DriveDataError, goal_checks, load_drive, result_to_dict, run_real

    spacings = _parse_spacings(spacing)
    plot_dir = _plot_dir(plot)
    if json_path is not None:
        check_output_file(json_path, "--json")
    methods = ("ours", "paper") if method is MethodChoice.BOTH else (method.value,)
    try:
        drive = load_drive(data_dir, profile)
    except DriveDataError as exc:
        raise CliError(str(exc)) from None
    rows = run_real(drive, spacings, methods, yaw_source.value)
    goals = goal_checks(rows)
    out = _stdout_console()
    out.print(_real_table(drive, rows, yaw_source.value))
    out.print(_real_goal_table(goals, rows))
    if json_path is not None:
        _write_json(json_path, {
            "data_dir": str(data_dir), "profile": drive.profile.name, "yaw_source": yaw_source.value,
            "samples": len(drive.samples), "path_length_m": drive.length_m, "duration_s": drive.duration_s,
            "rows": [result_to_dict(r, yaw_source.value) for r in rows],
            "goals": [{"goal": g.name, "method": g.method, "value_m": g.value, "limit_m": g.limit,
                       "passed": g.passed} for g in goals],
        })
        out.print(f"wrote {json_path}")
    if plot_dir is not None:
        for path in _real_plots(drive, spacings, methods, yaw_source.value, plot_dir):
            out.print(f"wrote {path}")


def _real_table(drive: Drive, rows: Sequence[DriveResult], yaw_source: str) -> Table:
    table = Table(title=f"Real drive {drive.path} ({drive.profile.name}, {drive.length_m:.0f} m, "
                        f"{drive.duration_s:.0f} s, {len(drive.samples)} samples): |error| in m from the first loop "
                        f"(p95 from the second loop in brackets)")
    for col in ("spacing m", "method", "loops", "along mean", "along p95", "along max", "cross mean", "cross p95",
                "cross max", "cross in 2σ", "speed scale", "steer offset mrad", "understeer s²/m", "gyro bias mrad/s"):
        table.add_column(col, justify="right")
    for i, r in enumerate(rows):
        lp = r.learned
        label = f"ours ({yaw_source})" if r.method == "ours" else r.method
        last_of_spacing = i + 1 == len(rows) or rows[i + 1].spacing_m != r.spacing_m
        table.add_row(
            f"{r.spacing_m:g}", label, str(r.n_fixes),
            _fmt(r.along.mean_m), f"{_fmt(r.along.p95_m)} ({_fmt(r.along_converged.p95_m)})", _fmt(r.along.max_m),
            _fmt(r.cross.mean_m), f"{_fmt(r.cross.p95_m)} ({_fmt(r.cross_converged.p95_m)})", _fmt(r.cross.max_m),
            f"{100 * r.cross_within_2sigma:.0f} %" if math.isfinite(r.cross_within_2sigma) else "-",
            "-" if lp is None else f"{lp.speed_scale:.4f} ± {lp.sigma_speed_scale:.4f}",
            "-" if lp is None else f"{1e3 * lp.steering_offset_rad:.3f} ± {1e3 * lp.sigma_steering_offset_rad:.3f}",
            "-" if lp is None else f"{lp.understeer_gradient_s2pm:.4f}",
            "-" if lp is None or yaw_source == "steering" else f"{1e3 * lp.yaw_rate_bias_rps:.2f}",
            end_section=last_of_spacing,
        )
    return table


def _real_goal_table(goals: Sequence[RealGoal], rows: Sequence[DriveResult]) -> Table:
    table = Table(title="Goal check at 250 m loop spacing (p95 from the first loop on)")
    for col in ("method", "goal", "value m", "result", "from the 2nd loop (info)"):
        table.add_column(col)
    conv = {(r.method, "cross"): r.cross_converged.p95_m for r in rows if abs(r.spacing_m - 250.0) < 1e-9}
    conv.update({(r.method, "along"): r.along_converged.p95_m for r in rows if abs(r.spacing_m - 250.0) < 1e-9})
    for g in goals:
        info = conv.get((g.method, "cross" if g.name.startswith("cross") else "along"))
        table.add_row(g.method, g.name, _fmt(g.value), "[green]pass[/green]" if g.passed else "[red]FAIL[/red]",
                      _fmt(info))
    if not goals:
        table.caption = "no 250 m spacing evaluated: no goal checked"
    return table


def _real_plots(drive: Drive, spacings: Sequence[float], methods: Sequence[str], yaw_source: str,
                plot_dir: Path) -> list[Path]:
    import numpy as np

    from cvis.eval_plots import MethodSeries, TrajectoryFigure, plot_trajectory_figure
    from obu.eval_real import trace_for_plot

    paths = []
    for spacing_m in spacings:
        series = []
        fixes = np.zeros((0, 2))
        for m in methods:
            tr = trace_for_plot(drive, spacing_m, m, yaw_source)
            fixes = tr.fix_xy_m
            label = f"ours, {yaw_source}" if m == "ours" else m
            series.append(MethodSeries(label, tr.x_m, tr.y_m, tr.s_since_fix_m, tr.along_m, tr.cross_m))
        fig = TrajectoryFigure(f"Real drive {drive.path.name}: virtual loops every {spacing_m:g} m",
                               drive.truth.x_m, drive.truth.y_m, series, fixes, "along-track", "cross-track",
                               equal_aspect=False)
        paths.append(plot_trajectory_figure(fig, plot_dir / f"real_drive_{spacing_m:g}m.png"))
    return paths
