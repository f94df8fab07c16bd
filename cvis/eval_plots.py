"""Plots of ``cvis eval`` (matplotlib, Agg backend, PNG files): the pictures of the paper's Figures 13 and 14.

Each figure has two panels: the reckoned trajectories (one per method) over the true one, with the calibration
points marked, in the local frame (x east, y north, metres); and the errors against the distance driven since
the last calibration (metres), two components per method (e.g. x along the vehicle heading and y along the lane
heading for the simulator trials, along- and cross-track for the real drive). For ``cvis eval paper`` the
trajectory is the row's first trial and the errors are every trial's, so that one trial does not stand for the row.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from road_db.index import RoadIndex
    from sim.closed_loop import VehicleRun
    from sim.paper_trials import PaperReport
    from sim.truth import TruthSeries

FloatArray = npt.NDArray[np.float64]

__all__ = ["MethodSeries", "TrajectoryFigure", "paper_figures", "plot_trajectory_figure"]

_COLOURS = {"paper": "tab:orange", "ours": "tab:blue"}


@dataclass(frozen=True, slots=True)
class MethodSeries:
    """One method's reckoned trajectory (m) and its per-sample errors (m) against distance since calibration (m)."""

    label: str
    x_m: FloatArray
    y_m: FloatArray
    distance_since_fix_m: FloatArray
    error_a_m: FloatArray
    error_b_m: FloatArray


@dataclass(frozen=True, slots=True)
class TrajectoryFigure:
    """Everything one figure shows. ``error_a_name``/``error_b_name`` name the two error components."""

    title: str
    truth_x_m: FloatArray
    truth_y_m: FloatArray
    methods: Sequence[MethodSeries]
    fixes_xy_m: FloatArray
    error_a_name: str
    error_b_name: str
    equal_aspect: bool = True
    view_xy_m: tuple[float, float, float, float] | None = None
    """Optional trajectory panel limits ``(x_min, x_max, y_min, y_max)``, metres."""


def _colour(label: str) -> str:
    for key, colour in _COLOURS.items():
        if label.startswith(key):
            return colour
    return "tab:green"


def _break_jumps(x_m: FloatArray, y_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """NaN-separated copies of a path, broken where a step is far longer than usual (a calibration reset)."""
    if len(x_m) < 3:
        return x_m, y_m
    step = np.hypot(np.diff(x_m), np.diff(y_m))
    limit = max(10.0 * float(np.nanmedian(step)), 0.05)
    cut = np.flatnonzero(step > limit) + 1
    return np.insert(x_m.astype(np.float64), cut, np.nan), np.insert(y_m.astype(np.float64), cut, np.nan)


def plot_trajectory_figure(fig_data: TrajectoryFigure, path: str | Path) -> Path:
    """Write the figure as a PNG at ``path`` (parent directories created); returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(14.0, 6.4))
    grid = fig.add_gridspec(2, 2, width_ratios=[1.15, 1.0])
    ax_t = fig.add_subplot(grid[:, 0])
    ax_a = fig.add_subplot(grid[0, 1])
    ax_b = fig.add_subplot(grid[1, 1], sharex=ax_a)
    try:
        ax_t.plot(fig_data.truth_x_m, fig_data.truth_y_m, "-", color="black", lw=2.4, alpha=0.4, label="actual")
        for m in fig_data.methods:
            bx, by = _break_jumps(m.x_m, m.y_m)
            ax_t.plot(bx, by, "--", color=_colour(m.label), lw=1.3, label=f"reckoned ({m.label})")
        if len(fig_data.fixes_xy_m):
            ax_t.plot(fig_data.fixes_xy_m[:, 0], fig_data.fixes_xy_m[:, 1], "s", color="tab:red", ms=6,
                      label="calibration point")
        ax_t.set_xlabel("x east (m)")
        ax_t.set_ylabel("y north (m)")
        if fig_data.view_xy_m is not None:
            x0, x1, y0, y1 = fig_data.view_xy_m
            ax_t.set_xlim(x0, x1)
            ax_t.set_ylim(y0, y1)
        if fig_data.equal_aspect:
            ax_t.set_aspect("equal", adjustable="box" if fig_data.view_xy_m is not None else "datalim")
        ax_t.grid(True, alpha=0.3)
        ax_t.legend(loc="best", fontsize=8)
        ax_t.set_title("trajectory")
        for ax, name, attr in ((ax_a, fig_data.error_a_name, "error_a_m"), (ax_b, fig_data.error_b_name, "error_b_m")):
            for m in fig_data.methods:
                ax.plot(m.distance_since_fix_m, getattr(m, attr), ".", color=_colour(m.label), ms=2.0, alpha=0.7,
                        label=m.label)
            ax.axhline(0.0, color="black", lw=0.8)
            ax.set_ylabel(f"{name} error (m)")
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best", fontsize=8, markerscale=4)
        ax_a.set_title("error vs distance since calibration")
        ax_b.set_xlabel("distance since calibration (m)")
        fig.suptitle(fig_data.title)
        fig.tight_layout()
        fig.savefig(out, dpi=100)
    finally:
        plt.close(fig)
    return out


def _errors(run: VehicleRun) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A run's distance since calibration and its errors x (along the vehicle heading) and y (across it), metres,
    where it reported a position and had been calibrated."""
    keep = np.isfinite(run.x_m) & np.isfinite(run.since_cal_m)
    return run.since_cal_m[keep], run.x_m[keep], run.y_m[keep]


def _method_series(runs: Sequence[VehicleRun], truth: TruthSeries) -> MethodSeries:
    """The first run's reported front bumper rebuilt from its errors (the truth's front bumper plus the error
    rotated back from the truth's vehicle-heading frame, the snapshot at or before each report, as
    :mod:`sim.closed_loop` scores them); the errors of every run against distance since calibration."""
    run = runs[0]
    pos = np.isfinite(run.x_m)
    t = run.t_ns[pos]
    j = np.clip(np.searchsorted(truth.t_ns, t, side="right") - 1, 0, len(truth) - 1)
    h = truth.heading_rad[j]
    ex, ey = run.x_m[pos], run.y_m[pos]
    fx, fy = truth.at(t, "front_x_m"), truth.at(t, "front_y_m")
    d, ax, ay = (np.concatenate(parts) for parts in zip(*(_errors(r) for r in runs), strict=True))
    return MethodSeries(run.method, fx + np.cos(h) * ex - np.sin(h) * ey, fy + np.sin(h) * ex + np.cos(h) * ey,
                        d, ax, ay)


def _turn_view(truth: TruthSeries, half_m: float = 55.0) -> tuple[float, float, float, float] | None:
    """A square around the middle of the turn (where half of the total heading change is reached)."""
    h = np.unwrap(np.asarray(truth.heading_rad, dtype=np.float64))
    if len(h) < 2 or abs(h[-1] - h[0]) < 0.5:
        return None
    k = int(np.argmin(np.abs(h - 0.5 * (h[0] + h[-1]))))
    cx, cy = float(truth.front_x_m[k]), float(truth.front_y_m[k])
    return (cx - half_m, cx + half_m, cy - half_m, cy + half_m)


def paper_figures(index: RoadIndex, report: PaperReport) -> list[tuple[str, TrajectoryFigure]]:
    """(file name, figure) for every row whose runs were kept (``keep_plot_runs``): the first trial's trajectory
    and every trial's errors. ``fig13_lane_change*.png`` and ``fig14_turn*.png`` (suffix ``_realistic`` for the
    realistic-sensor rows, ``_loop`` for the loop-calibration rows), ``field1.png`` and ``field2.png``."""
    out = []
    for row in report.rows:
        exp = row.experiment
        if not row.outcomes:
            continue
        first = row.outcomes[0]
        truth = first.truth
        if truth is None or not first.runs:
            continue
        series = [_method_series([o.runs[m] for o in row.outcomes if m in o.runs], truth)
                  for m in ("paper", "ours") if m in first.runs]
        fixes = []
        for rec in next(iter(first.runs.values())).association:
            if rec.outcome == "correct":
                loop = index.loop(rec.loop_id)
                pose = index.pose_at(loop.section_id, loop.s_m, index.lane(loop.lane_id).centre_offset_m)
                fixes.append((pose.x_m, pose.y_m))
        if exp.kind == "field":
            name = f"{exp.key}.png"
        else:
            stem = "fig13_lane_change" if exp.kind == "lane_change" else "fig14_turn"
            name = stem + ("" if exp.sensors == "perfect" else f"_{exp.sensors}") + (
                "_loop" if exp.calibration == "loop" else "") + ".png"
        said = [f"{exp.sensors} sensors", f"{exp.calibration} calibration"]  # unless the title says it already
        extra = "".join(f", {w}" for w, key in zip(said, (exp.sensors, exp.calibration), strict=True)
                        if key not in exp.title)
        n = sum(1 for o in row.outcomes if o.runs)
        title = (f"{exp.title}{extra}\ntrajectory: trial 1 ({first.trial.description}), seed {first.trial.seed}; "
                 f"errors: {'the one trial' if n == 1 else f'all {n} trials'}")
        view = _turn_view(truth) if exp.kind == "turn" else None
        out.append((name, TrajectoryFigure(
            title, truth.front_x_m, truth.front_y_m, series, np.array(fixes, dtype=np.float64).reshape(-1, 2),
            "x (vehicle heading)", "y (across heading)", equal_aspect=exp.kind == "turn", view_xy_m=view)))
    return out
