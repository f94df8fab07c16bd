"""Scoring of the paper's experiments: per-run metrics, pooled rows, goal checks, the JSON table (pure).

Metric definitions: :mod:`sim.paper_trials` (errors are report minus truth at the front bumper, metres).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.closed_loop import VehicleRun
from sim.paper_setup import (
    GOAL_FACTOR,
    GOAL_LANE_CORRECT_PCT,
    GOAL_METRICS,
    METHODS,
    METRIC_LABELS,
    NO_PUBLISHED,
    PUBLISHED,
    Experiment,
    Trial,
)
from sim.truth import TruthSeries


@dataclass(slots=True)
class TrialOutcome:
    """One trial's scores per method (``error_m`` for field rows; pooled arrays for the others)."""

    trial: Trial
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)  # method -> metric -> value
    runs: dict[str, VehicleRun] = field(default_factory=dict)  # kept for plots only
    truth: TruthSeries | None = None


@dataclass(slots=True)
class Goal:
    scenario: str
    text: str
    value: float
    limit: float
    at_most: bool

    @property
    def passed(self) -> bool:
        if not math.isfinite(self.value):
            return False
        return self.value <= self.limit if self.at_most else self.value >= self.limit


@dataclass(slots=True)
class Row:
    """One table row: published / paper on the simulator / ours, by metric name."""

    experiment: Experiment
    base_seed: int
    trial_seeds: list[int]
    metric_names: list[str]
    published: dict[str, float]
    paper: dict[str, float]
    ours: dict[str, float]
    outcomes: list[TrialOutcome]

    @property
    def title(self) -> str:
        return self.experiment.title

    @property
    def sensors(self) -> str:
        return f"{self.experiment.sensors} ({self.experiment.profile})"

    @property
    def calibration(self) -> str:
        return self.experiment.calibration

    @property
    def trials(self) -> int:
        return len(self.trial_seeds)

    @property
    def seeds_text(self) -> str:
        s = self.trial_seeds
        return f"{s[0]}" if len(s) == 1 else f"{s[0]}..{s[-1]}"

    def metric_label(self, name: str) -> str:
        if name.startswith("error_trial"):
            return f"error trial {name[len('error_trial'):-2]} m"
        return METRIC_LABELS.get(name, name)

    def goal_text(self, name: str) -> str:
        if not self.experiment.paper_setup:
            return NO_PUBLISHED
        if name == "lane_correct_pct":
            return f">= {GOAL_LANE_CORRECT_PCT}"
        if name in GOAL_METRICS.get(self.experiment.key, ()):
            return f"<= {self.published[name] / GOAL_FACTOR:.3f}"
        return ""


@dataclass(slots=True)
class PaperReport:
    """Every row, the goal checks, what it took: ``total_runs`` closed-loop OBU runs over ``worlds`` simulated
    worlds (each trial's world is simulated once for every method and calibration mode: :mod:`sim.world_tape`)."""

    rows: list[Row]
    goals: list[Goal]
    total_runs: int
    seed: int
    trials_scale: float
    worlds: int = 0



def field_error_m(run: VehicleRun, truth: TruthSeries, start_route_s_m: float, length_m: float) -> float:
    """The reported along-lane error at the instant the true front bumper crosses ``start + length`` (see the
    module docstring); NaN if the truth never gets there or no positioned report brackets that instant."""
    rs = np.asarray(truth.route_s_m, dtype=np.float64)
    ok = np.isfinite(rs)
    end = start_route_s_m + length_m
    if not ok.any() or rs[ok][-1] < end:
        return math.nan
    t_rel = (truth.t_ns[ok] - truth.t_ns[0]).astype(np.float64)
    t_end = float(np.interp(end, np.maximum.accumulate(rs[ok]), t_rel)) + float(truth.t_ns[0])
    pos = np.isfinite(run.along_m)
    if pos.sum() < 2:
        return math.nan
    tp = run.t_ns[pos].astype(np.float64)
    if not tp[0] <= t_end <= tp[-1]:
        return math.nan
    return float(np.interp(t_end, tp, run.along_m[pos]))


def run_metrics(run: VehicleRun) -> dict[str, float]:
    pos = np.isfinite(run.x_m)
    lane = run.lane_correct[np.isfinite(run.lane_correct)]
    return {"mae_x_m": float(np.mean(np.abs(run.x_m[pos]))) if pos.any() else math.nan,
            "mae_y_m": float(np.mean(np.abs(run.y_m[pos]))) if pos.any() else math.nan,
            "lane_correct_pct": float(100.0 * lane.mean()) if len(lane) else math.nan,
            "samples": float(pos.sum()), "lane_samples": float(len(lane))}


def _pool(outcomes: Sequence[TrialOutcome], method: str, exp: Experiment) -> dict[str, float]:
    ms = [o.metrics[method] for o in outcomes]
    n_lane = sum(m["lane_samples"] for m in ms)
    lane = sum(m["lane_correct_pct"] * m["lane_samples"] for m in ms if m["lane_samples"]) / n_lane if n_lane else (
        math.nan)
    if exp.kind == "field":
        e = np.array([m["error_m"] for m in ms])
        out = {"mean_abs_error_m": float(np.mean(np.abs(e))), "mean_error_m": float(np.mean(e)),
               "max_abs_error_m": float(np.max(np.abs(e))), "mpe_pct": float(100.0 * np.mean(np.abs(e)) / exp.length_m)}
        if exp.key == "field1":
            out.update({f"error_trial{k + 1}_m": float(v) for k, v in enumerate(e)})
        else:
            out["mean_reckoned_m"] = float(exp.length_m + np.mean(e))
        out["lane_correct_pct"] = lane
        return out
    n = sum(m["samples"] for m in ms)
    return {"mae_x_m": sum(m["mae_x_m"] * m["samples"] for m in ms if m["samples"]) / n if n else math.nan,
            "mae_y_m": sum(m["mae_y_m"] * m["samples"] for m in ms if m["samples"]) / n if n else math.nan,
            "lane_correct_pct": lane}


def metric_names(exp: Experiment, n: int) -> list[str]:
    if exp.key == "field1":
        return [f"error_trial{k + 1}_m" for k in range(n)] + ["mean_abs_error_m", "mean_error_m", "mpe_pct",
                                                               "lane_correct_pct"]
    if exp.key == "field2":
        return ["mean_reckoned_m", "mean_error_m", "mean_abs_error_m", "mpe_pct", "lane_correct_pct"]
    return ["mae_x_m", "mae_y_m", "lane_correct_pct"]



def goals_of(row: Row) -> list[Goal]:
    """Ours at least :data:`GOAL_FACTOR` times below the published figure, and the lane-correct share; none for a
    row that does not reproduce the paper's setup (``paper_setup`` False: no published figure)."""
    if not row.experiment.paper_setup:
        return []
    out = []
    for name in GOAL_METRICS[row.experiment.key]:
        limit = row.published[name] / GOAL_FACTOR
        out.append(Goal(row.experiment.key, f"{METRIC_LABELS[name]} <= {limit:.3f} (published "
                        f"{row.published[name]:g} / {GOAL_FACTOR:g})", row.ours[name], limit, True))
    out.append(Goal(row.experiment.key, f"lane correct >= {GOAL_LANE_CORRECT_PCT} %",
                    row.ours["lane_correct_pct"], GOAL_LANE_CORRECT_PCT, False))
    return out



def _clean(value: float) -> float | None:
    return value if math.isfinite(value) else None


def report_to_dict(report: PaperReport) -> dict[str, Any]:
    """The table as JSON-ready data: one object per (row, method), metrics by name (m or %), published values."""
    rows: list[dict[str, Any]] = []
    for row in report.rows:
        exp = row.experiment
        for method in METHODS:
            values = row.paper if method == "paper" else row.ours
            obj: dict[str, Any] = {"scenario": exp.key, "title": exp.title, "method": method,
                                   "profile": exp.profile, "sensors": exp.sensors, "calibration": exp.calibration,
                                   "paper_setup": exp.paper_setup, "trials": row.trials,
                                   "seed": row.base_seed, "trial_seeds": row.trial_seeds}
            obj.update({name: _clean(values[name]) for name in row.metric_names})
            obj["published"] = {k: v for k, v in row.published.items()}
            if not exp.paper_setup:
                obj["note"] = NO_PUBLISHED
            obj["per_trial"] = [{"trial": o.trial.k + 1, "seed": o.trial.seed, "description": o.trial.description,
                                 **{k: int(v) if k in ("samples", "lane_samples") else _clean(v)
                                    for k, v in o.metrics[method].items()}} for o in row.outcomes]
            rows.append(obj)
    goals = [{"scenario": g.scenario, "goal": g.text, "value": _clean(g.value), "limit": g.limit,
              "passed": g.passed} for g in report.goals]
    return {"seed": report.seed, "trials_scale": report.trials_scale, "runs": report.total_runs,
            "worlds": report.worlds, "rows": rows, "goals": goals}


def build_row(exp: Experiment, base_seed: int, trial_seeds: list[int], outcomes: list[TrialOutcome]) -> Row:
    """A row from its trials' outcomes: metric names, the published figures, both methods' pooled figures."""
    names = metric_names(exp, len(outcomes))
    published = {k: v for k, v in PUBLISHED.get(exp.key, {}).items() if k in names}
    return Row(exp, base_seed, trial_seeds, names, published, _pool(outcomes, "paper", exp),
               _pool(outcomes, "ours", exp), outcomes)
