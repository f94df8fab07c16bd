"""The paper's experiments (Wang et al. 2012, sections 4.1-4.2, Tables 3-5) as simulator trials, and their scoring.

Pure: scenarios are built from seeds, the world and the OBU cores run closed loop (:func:`sim.closed_loop.
run_closed_loop`, report rate 20 Hz = the paper's 0.05 s samples, calibration messages delivered to the vehicle
that caused them: ``association="own"``, as in the paper's single-vehicle trials); no files, no clock.

All trials drive the bundled corridor eastbound from the start of ``e_link`` (just after I1): the calibration
loop 5 m into the lane (``lp_e_link_<lane>``), then 276.6 m of link, I2 (timed to pass on green: the world clock's
start is shifted so that the car reaches the stop line inside its green window), and the loop 5 m into the
outbound lane after I2. Rows (:data:`EXPERIMENTS`):

* ``field1`` -- Table 3, 5 trials: OBD speed only (profile ``cvis_sim_car_obd``: 1 km/h, 5 Hz; sensors
  ``realistic``: tyre scale +-1 %, noise, dropped frames), speeds 20-40 km/h, lanes 0/1/2 in turn; a pre-measured
  segment of 37.5 m starting at the calibration loop's entry edge.
* ``field2`` -- Table 4, 10 trials, the same car at 30-55 km/h over the 276.6 m segment from that loop edge.
* ``sim_lane_change`` / ``sim_turn`` -- Table 5, the driving-simulator trials: the car of wheelbase 2.686 m
  (``cvis_sim_car``), sensors ``perfect`` (exact signals every 0.05 s, only the CAN resolution), **virtual**
  calibration points at the outbound lanes (where the loops are, see below). 13 lane changes on ``e_link``
  (20-60 km/h, left/right in turn, 3-6 s, starting 60-140 m after the loop) and 5 turns at I2 (left onto
  ``n2_out``, radius 20 m / right onto ``s2_out``, 11.25 m, in turn; approach 25-50 km/h, lateral acceleration
  limit 1.5-3 m/s^2, so different turn speeds).
* ``real_lane_change`` / ``real_turn`` -- the same trials with realistic CAN sensor errors (``realistic``), still
  with virtual calibration points (the paper's setup, noisier car).
* ``loop_lane_change`` / ``loop_turn`` / ``loop_real_lane_change`` / ``loop_real_turn`` -- the same four rows
  again (the same trials: same row code, so the same seeds, cars and drivers) calibrated by the **real loops**
  instead. Not the paper's setup: no published figure, no goal; they show what a real loop gives.

Calibration modes (:attr:`Experiment.calibration`, passed to :func:`sim.closed_loop.run_closed_loop`):

* ``"virtual"`` -- the paper's driving simulator: "virtual calibration points were set at outbound lanes of each
  intersection", and its Figures 13/14 start the reckoned and the actual trajectory at the same point. A simulator
  knows the vehicle's pose, so a virtual point calibrates with it: at the event (and time) a loop would give, the
  OBU gets the sim's exact front-bumper position and heading (sigmas 0.02 m / 0.02 m / 0.002 rad, the
  simulator's resolution; :class:`sim.closed_loop.VirtualFixSigmas`). For the paper's method its step 3
  (x = v * t_latency, y = 0, omega = 0) then applies in the frame of that actual pose. Table 5 thus measures the
  reckoning from an exact calibration, and so do these rows.
* ``"loop"`` -- a real inductive-loop crossing through the RSU's calibration message: it tells the along-road
  position (to the detector timing) but not where in the lane the car was (the sim driver wanders, SDLP ~0.17 m)
  nor its heading (a car leaving a turn crosses the loop at an angle), so the y error is floored by the in-lane
  wander and the turning x error by that heading. The field rows (Tables 3-4: real cars, a start line) and the
  ``loop_*`` rows use it.

Metrics (errors are reported position minus truth at the front bumper, metres):

* field rows: the paper measured "the distance of the trajectory from the segment start line when leaving the
  segment". Here: at the instant ``t_end`` the true front bumper crosses the end line (the start line = the loop's
  entry edge, plus the segment length along the lane), the reckoned along-lane distance of the reported front
  bumper from the start line minus the true length, i.e. the reported along-lane error at ``t_end`` (reports
  interpolated to ``t_end``; the end line lies before the next loop, so no calibration at the end helps).
  ``mean_abs_error_m``, ``mean_error_m`` (reckoned - actual; the paper prints its ME as actual - reckoned),
  ``max_abs_error_m``, ``mpe_pct`` = 100 mean(|e|) / length, per-trial ``error_trial<k>_m`` (Table 3).
* simulator rows: ``mae_x_m`` (along the true vehicle heading) and ``mae_y_m`` (perpendicular to it, the
  paper's "lane heading" column), mean absolute values pooled over every positioned report of every trial, from
  the first calibration to the end of the trial (a turning trial thus includes its 276.6 m approach on
  ``e_link``: the corridor has no loop closer before I2); ``lane_correct_pct`` the share of those reports
  (outside intersection boxes) whose lane is the true one (also computed for the field rows; the paper published
  none).

Goals (:func:`goals_of`) apply to the rows that reproduce the paper's setup (:attr:`Experiment.paper_setup`:
the field rows and the virtual-calibration rows); the ``loop_*`` rows are reported beside them with their figures,
marked "no published figure".

Our method starts each trial with the calibration it learned on the previous drives of the same car (a warm-up
drive ``e_link`` -> ``e_drop`` in lane 1 at 40 km/h before the first trial, with the row's calibration mode, not
scored; then the trials in
order): the OBU persists its learned parameters across trips (:meth:`obu.tracker.Tracker.learned`). The
paper's method learns nothing. Every trial of a row is the same car (one ECU seed per row, so the same tyre and
steering errors) with its own trial seed (detector jitter, lane change timing). Seeds: trial ``k`` of row code
``c`` has seed ``base_seed * 1_000_000 + c * 1000 + k``; the car ``... + 999``, the warm-up ``... + 998``.

Running (:func:`run_experiments`): rows that share a row code run the same trials on the same car, so their worlds
are the same (the world does not depend on the OBU): each trial's world (and each warm-up's) is simulated once and
replayed into the OBU cores of both methods and of every row of that code (:mod:`sim.world_tape`; identical
results to one :func:`sim.closed_loop.run_closed_loop` per run). The groups of rows of one code are independent:
with ``workers`` > 1 they run in a ``spawn`` process pool (each worker rebuilds the index and plans from the seed),
progress reported through a queue. Modules: :mod:`sim.paper_setup` (rows, published figures, plans),
:mod:`sim.paper_scoring` (metrics, goals, JSON), this one (running).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
import time
from collections.abc import Callable, Sequence
from typing import Any

from obu.profile import VehicleProfile, find_profile
from obu.reckoning.types import LearnedParams
from road_db.index import RoadIndex
from sim.ecu import EcuModel
from sim.paper_scoring import (
    Goal,
    PaperReport,
    Row,
    TrialOutcome,
    build_row,
    field_error_m,
    goals_of,
    report_to_dict,
    run_metrics,
)
from sim.paper_setup import (
    DEPART_S,
    EXPERIMENTS,
    FIELD1_LENGTH_M,
    FIELD2_LENGTH_M,
    GOAL_FACTOR,
    GOAL_LANE_CORRECT_PCT,
    GOAL_METRICS,
    LOOP_S_M,
    METHODS,
    METRIC_LABELS,
    NO_PUBLISHED,
    PUBLISHED,
    REPORT_RATE_HZ,
    TABLE3_ERRORS_M,
    Experiment,
    ExperimentPlan,
    Trial,
    plan_experiment,
    plan_experiments,
    trial_seed,
)
from sim.world_tape import WorldTape, record_world, replay_closed_loop

__all__ = [
    "DEPART_S", "EXPERIMENTS", "FIELD1_LENGTH_M", "FIELD2_LENGTH_M", "GOAL_FACTOR", "GOAL_LANE_CORRECT_PCT",
    "GOAL_METRICS", "LOOP_S_M", "METHODS", "METRIC_LABELS", "NO_PUBLISHED", "PUBLISHED", "REPORT_RATE_HZ",
    "TABLE3_ERRORS_M", "Experiment", "ExperimentPlan", "Goal", "PaperReport", "Row", "Trial", "TrialOutcome",
    "count_runs", "count_worlds", "field_error_m", "goals_of", "plan_experiment", "plan_experiments",
    "report_to_dict", "run_experiments", "run_group", "trial_seed",
]  # fmt: skip

MAX_WALL_S = 3600.0  # the parallel run gives up (TimeoutError) after this long


def _groups(plans: Sequence[ExperimentPlan]) -> list[list[ExperimentPlan]]:
    """Plans by row code (same code: same trials, same worlds), in first-seen order."""
    out: dict[int, list[ExperimentPlan]] = {}
    for p in plans:
        out.setdefault(p.experiment.code, []).append(p)
    return list(out.values())


def count_worlds(plans: Sequence[ExperimentPlan]) -> int:
    """Worlds :func:`run_experiments` simulates: per row code, the warm-up and every trial once."""
    return sum(1 + len(g[0].trials) for g in _groups(plans))


def count_runs(plans: Sequence[ExperimentPlan]) -> int:
    """Closed-loop OBU runs :func:`run_experiments` makes: per row, the warm-up (ours only) and per trial one per
    method."""
    return sum(1 + len(p.trials) * len(METHODS) for p in plans)


def run_group(index: RoadIndex, plans: Sequence[ExperimentPlan], *, progress: Callable[[str], None] | None = None,
              keep_runs: bool = False, models: dict[str, EcuModel] | None = None,
              profiles: dict[str, VehicleProfile] | None = None) -> list[Row]:
    """The rows of one row code (same trials): each world simulated once, replayed for both methods and every row
    (ours carrying each row's learned calibration from trial to trial); ``keep_runs`` keeps every trial's runs and
    the first trial's truth (for plots). Progress: one tick per world and per OBU run."""
    first = plans[0]
    for p in plans:
        if p.experiment.code != first.experiment.code or [t.seed for t in p.trials] != [t.seed for t in first.trials]:
            raise ValueError(f"run_group: {p.experiment.key} does not share the trials of {first.experiment.key}")
    names = {p.experiment.profile for p in plans}
    profs = profiles if profiles is not None else {n: find_profile(n) for n in names}
    mdl = models if models is not None else {n: EcuModel(profs[n]) for n in names}
    tick = progress or (lambda _label: None)

    def record(trial: Trial) -> WorldTape:
        tape = record_world(index, trial.scenario, profiles=profs, world_config=trial.world, rate_hz=REPORT_RATE_HZ,
                            models=mdl)
        tick(f"code {first.experiment.code} {'warm-up' if trial.k < 0 else f'trial {trial.k + 1}'} (world)")
        return tape

    # the warm-up only matters to ours (the paper's method learns nothing and starts every trial afresh)
    warm = record(first.warmup)
    learned: dict[str, LearnedParams | None] = {}
    for p in plans:
        runs = replay_closed_loop(index, warm, method="ours", profiles=profs, calibration=p.experiment.calibration)
        learned[p.experiment.key] = runs[0].learned if runs else None
        tick(f"{p.experiment.key} warm-up (ours)")
    outcomes: dict[str, list[TrialOutcome]] = {p.experiment.key: [] for p in plans}
    for i, trial in enumerate(first.trials):
        tape = record(trial)
        truth = tape.truths.get("car0")
        for p in plans:
            exp = p.experiment
            out = TrialOutcome(p.trials[i])
            keep = keep_runs
            for method in METHODS:
                prior = learned[exp.key]
                params = {"car0": prior} if method == "ours" and prior is not None else None
                run = replay_closed_loop(index, tape, method=method, profiles=profs, calibration=exp.calibration,
                                         params_by_vehicle=params)[0]
                metrics = run_metrics(run)
                if exp.kind == "field" and truth is not None:
                    metrics["error_m"] = field_error_m(run, truth, trial.start_route_s_m, exp.length_m)
                out.metrics[method] = metrics
                if method == "ours":
                    learned[exp.key] = run.learned
                if keep:
                    out.runs[method] = run
                tick(f"{exp.key} trial {trial.k + 1} ({method})")
            if keep and trial.k == 0:
                out.truth = truth
            outcomes[exp.key].append(out)
    return [build_row(p.experiment, p.base_seed, [t.seed for t in p.trials], outcomes[p.experiment.key])
            for p in plans]


_WORKER_INDEX: RoadIndex | None = None


def _group_worker(seed: int, trials_scale: float, keys: list[str], keep_plot_runs: bool, ticks: Any) -> list[Row]:
    """Pool worker: rebuild the index and the plans (deterministic from the seed) and run one group."""
    global _WORKER_INDEX
    from road_db import default_db_path
    from road_db.formats.json import load_road_db

    if _WORKER_INDEX is None:
        _WORKER_INDEX = RoadIndex.build(load_road_db(default_db_path()))
    plans = plan_experiments(_WORKER_INDEX, seed=seed, trials_scale=trials_scale, keys=keys)
    return run_group(_WORKER_INDEX, plans, progress=ticks.put, keep_runs=keep_plot_runs)


def _run_parallel(plans: Sequence[ExperimentPlan], groups: list[list[ExperimentPlan]], workers: int,
                  trials_scale: float, keep_plot_runs: bool, tick: Callable[[str], None]) -> list[list[Row]]:
    seed = plans[0].base_seed
    # largest groups first: the pool hands the next group to the first free worker
    order = sorted(range(len(groups)), key=lambda i: -count_runs(groups[i]) - count_worlds(groups[i]))
    ctx = mp.get_context("spawn")
    deadline = time.monotonic() + MAX_WALL_S
    with ctx.Manager() as manager:
        ticks = manager.Queue()
        with ctx.Pool(min(workers, len(groups))) as pool:
            pending = {i: pool.apply_async(_group_worker, (seed, trials_scale, [p.experiment.key for p in groups[i]],
                                                          keep_plot_runs, ticks)) for i in order}
            while not all(r.ready() for r in pending.values()):
                if time.monotonic() > deadline:
                    pool.terminate()
                    raise TimeoutError(f"run_experiments: the worker pool did not finish within {MAX_WALL_S:g} s")
                with contextlib.suppress(queue.Empty):
                    tick(ticks.get(timeout=0.2))
            for _ in range(count_runs(plans) + count_worlds(plans)):  # what is left: at most one tick per run
                try:
                    tick(ticks.get_nowait())
                except queue.Empty:
                    break
            results = {i: r.get() for i, r in pending.items()}
    return [results[i] for i in range(len(groups))]


def run_experiments(index: RoadIndex, plans: Sequence[ExperimentPlan], *, trials_scale: float = 1.0,
                    progress: Callable[[str], None] | None = None, keep_plot_runs: bool = False,
                    workers: int = 1) -> PaperReport:
    """Every row (grouped by row code, see the module docstring), with the goal check; ``trials_scale`` is only
    recorded (and, with ``workers`` > 1, used to re-plan in the workers: ``plans`` must then come from
    :func:`plan_experiments` with that seed and scale). Rows come back in the order of ``plans``."""
    if workers < 1:
        raise ValueError(f"run_experiments: workers must be >= 1, got {workers}")
    tick = progress or (lambda _label: None)
    groups = _groups(plans)
    if workers > 1 and len(groups) > 1:
        group_rows = _run_parallel(plans, groups, workers, trials_scale, keep_plot_runs, tick)
    else:
        names = {p.experiment.profile for p in plans}
        profs = {n: find_profile(n) for n in names}
        models = {n: EcuModel(p) for n, p in profs.items()}
        group_rows = [run_group(index, g, progress=tick, keep_runs=keep_plot_runs, models=models, profiles=profs)
                      for g in groups]
    by_key = {r.experiment.key: r for rows in group_rows for r in rows}
    rows = [by_key[p.experiment.key] for p in plans]
    goals = [g for r in rows for g in goals_of(r)]
    seed = plans[0].base_seed if plans else 0
    return PaperReport(rows, goals, count_runs(plans), seed, trials_scale, count_worlds(plans))
