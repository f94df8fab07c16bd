"""The paper's experiments as simulator trials: the rows, their published figures and goals, and the trial plans
(pure: scenarios are built from seeds; no files, no clock). What the rows are, how they are calibrated and scored:
:mod:`sim.paper_trials`.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from road_db.index import RoadIndex
from sim.closed_loop import Calibration
from sim.driver import DriverParams, LaneChangeSpec
from sim.ecu import SENSOR_PRESETS
from sim.route import Route, plan_route
from sim.scenarios import Scenario
from sim.world import DEFAULT_T0_NS, VehicleSpec, WorldConfig

REPORT_RATE_HZ = 20.0
LOOP_S_M = 5.0  # the loops' entry edge, metres into every outbound lane (bundled corridor)
FIELD1_LENGTH_M = 37.5
FIELD2_LENGTH_M = 276.6
DEPART_S = 1.0
METHODS = ("paper", "ours")
GOAL_FACTOR = 3.0
GOAL_LANE_CORRECT_PCT = 99.5

# The paper's published figures. Table 4's ME is printed as -0.94 with 277.54 m reckoned for 276.60 m actual:
# reckoned - actual = +0.94 m (the paper gives ME only; mean |error| >= |ME|, so 0.94 is the smallest it can be).
TABLE3_ERRORS_M = (-0.21, 0.06, 0.33, -0.17, -0.17)
PUBLISHED: dict[str, dict[str, float]] = {
    "field1": {"mean_abs_error_m": 0.188, "mean_error_m": -0.032, "max_abs_error_m": 0.33, "mpe_pct": 0.50,
               **{f"error_trial{k + 1}_m": e for k, e in enumerate(TABLE3_ERRORS_M)}},
    "field2": {"mean_abs_error_m": 0.94, "mean_error_m": 0.94, "mean_reckoned_m": 277.54, "mpe_pct": 0.34},
    "sim_lane_change": {"mae_x_m": 0.56, "mae_y_m": 0.27},
    "sim_turn": {"mae_x_m": 0.03, "mae_y_m": 0.58},
    "real_lane_change": {"mae_x_m": 0.56, "mae_y_m": 0.27},
    "real_turn": {"mae_x_m": 0.03, "mae_y_m": 0.58},
}
NO_PUBLISHED = "no published figure"
GOAL_METRICS = {"field1": ("mean_abs_error_m",), "field2": ("mean_abs_error_m",),
                "sim_lane_change": ("mae_x_m", "mae_y_m"), "sim_turn": ("mae_x_m", "mae_y_m"),
                "real_lane_change": ("mae_x_m", "mae_y_m"), "real_turn": ("mae_x_m", "mae_y_m")}
METRIC_LABELS = {"mean_abs_error_m": "mean |error| m", "mean_error_m": "mean error m (reckoned-actual)",
                 "max_abs_error_m": "max |error| m", "mpe_pct": "mean |error| / length %",
                 "mean_reckoned_m": "mean reckoned distance m", "mae_x_m": "MAE x (vehicle heading) m",
                 "mae_y_m": "MAE y (across heading) m", "lane_correct_pct": "lane correct %"}


@dataclass(frozen=True, slots=True)
class Experiment:
    """One row's definition: trial count (the paper's), the car, the calibration mode and what is scored.

    ``code`` derives the seeds (rows sharing a code run the same trials); ``calibration`` is ``"virtual"`` or
    ``"loop"`` (module docstring); ``paper_setup`` is True when the row reproduces the paper's setup (goals apply).
    """

    key: str
    code: int
    title: str
    kind: str  # "field" | "lane_change" | "turn"
    n_paper: int
    profile: str
    sensors: str
    length_m: float = 0.0
    calibration: Calibration = "loop"
    paper_setup: bool = True


EXPERIMENTS = (
    Experiment("field1", 1, "field scenario 1 (37.5 m, Table 3)", "field", 5, "cvis_sim_car_obd", "realistic",
               FIELD1_LENGTH_M),
    Experiment("field2", 2, "field scenario 2 (276.6 m, Table 4)", "field", 10, "cvis_sim_car_obd", "realistic",
               FIELD2_LENGTH_M),
    Experiment("sim_lane_change", 3, "simulator lane change (Table 5)", "lane_change", 13, "cvis_sim_car", "perfect",
               calibration="virtual"),
    Experiment("loop_lane_change", 3, "lane change, loop calibration", "lane_change", 13, "cvis_sim_car", "perfect",
               paper_setup=False),
    Experiment("sim_turn", 4, "simulator turning (Table 5)", "turn", 5, "cvis_sim_car", "perfect",
               calibration="virtual"),
    Experiment("loop_turn", 4, "turning, loop calibration", "turn", 5, "cvis_sim_car", "perfect", paper_setup=False),
    Experiment("real_lane_change", 13, "lane change, realistic CAN errors (vs Table 5)", "lane_change", 13,
               "cvis_sim_car", "realistic", calibration="virtual"),
    Experiment("loop_real_lane_change", 13, "lane change, realistic CAN errors, loop calibration", "lane_change", 13,
               "cvis_sim_car", "realistic", paper_setup=False),
    Experiment("real_turn", 14, "turning, realistic CAN errors (vs Table 5)", "turn", 5, "cvis_sim_car",
               "realistic", calibration="virtual"),
    Experiment("loop_real_turn", 14, "turning, realistic CAN errors, loop calibration", "turn", 5, "cvis_sim_car",
               "realistic", paper_setup=False),
)


@dataclass(frozen=True, slots=True)
class Trial:
    """One trial: its scenario, the world configuration (clock shifted for the green) and what defines it."""

    experiment: str
    k: int  # -1: the warm-up drive
    seed: int
    scenario: Scenario
    world: WorldConfig
    start_route_s_m: float
    description: str


@dataclass(frozen=True, slots=True)
class ExperimentPlan:
    experiment: Experiment
    base_seed: int
    warmup: Trial
    trials: tuple[Trial, ...]


def trial_seed(base_seed: int, code: int, k: int) -> int:
    return base_seed * 1_000_000 + code * 1000 + k


def _spread(lo: float, hi: float, n: int, k: int) -> float:
    return 0.5 * (lo + hi) if n == 1 else lo + (hi - lo) * k / (n - 1)


def _arrival_s(route: Route, driver: DriverParams, to_route_s_m: float) -> float:
    """Time (s) to drive from the route start to ``to_route_s_m`` on the driver's speed profile."""
    v = route.speed_profile(driver.desired_speed_factor, driver.lat_accel_max_mps2, driver.decel_mps2)
    s = route.profile_s_m
    sel = s <= to_route_s_m
    return float(np.sum(np.diff(s[sel]) / np.maximum(0.5 * (v[sel][1:] + v[sel][:-1]), 0.5)))


def _world_for_green(index: RoadIndex, route: Route, driver: DriverParams, seed: int) -> WorldConfig:
    """World clock shifted so that the car reaches I2's stop line inside its green window (40 % into it)."""
    leg = route.legs[0]
    if leg.signal is None:
        return WorldConfig(seed=seed)
    inter_id, group = leg.signal
    plan = index.intersection(inter_id).signal_plan
    if plan is None:
        return WorldConfig(seed=seed)
    start, end = plan.green_windows_s[group]
    width = (end - start) % plan.cycle_s
    target = plan.offset_s + start + 0.4 * width
    t_arr = DEPART_S + _arrival_s(route, driver, leg.route_s(leg.s_end_m))
    shift_s = (target - t_arr) % plan.cycle_s
    return WorldConfig(t0_ns=DEFAULT_T0_NS + round(shift_s * 1e9), seed=seed)


def _trial(index: RoadIndex, exp: Experiment, base_seed: int, k: int, route: Route, driver: DriverParams,
           lane_changes: tuple[LaneChangeSpec, ...], description: str, seed: int) -> Trial:
    car_seed = trial_seed(base_seed, exp.code, 999)
    speed = driver.desired_speed_factor * route.legs[0].speed_limit_mps
    spec = VehicleSpec("car0", route, depart_s=DEPART_S, initial_speed_mps=speed, profile=exp.profile,
                       sensors=SENSOR_PRESETS[exp.sensors], driver=driver, lane_changes=lane_changes, seed=car_seed)
    duration = DEPART_S + _arrival_s(route, driver, route.length_m) + (15.0 if exp.kind == "turn" else 8.0)
    scen = Scenario(f"{exp.key}_{k}", seed, [spec], duration, description)
    return Trial(exp.key, k, seed, scen, _world_for_green(index, route, driver, seed),
                 route.legs[0].route_s(LOOP_S_M), description)


def _straight(index: RoadIndex, lane: int) -> Route:
    return plan_route(index, ["e_link", "e_drop"], start_lane_id=f"e_link_{lane}", to_lanes=[f"e_drop_{lane}"],
                      end_s_m=30.0)


def _driver(index: RoadIndex, speed_kph: float, lat_accel_mps2: float = 2.0) -> DriverParams:
    limit = index.section("e_link").speed_limit_mps
    return DriverParams(desired_speed_factor=speed_kph / 3.6 / limit, lat_accel_max_mps2=lat_accel_mps2)


def plan_experiment(index: RoadIndex, exp: Experiment, base_seed: int = 0, trials_scale: float = 1.0
                    ) -> ExperimentPlan:
    """The warm-up and the trials of one row (``max(1, round(n_paper * trials_scale))`` trials)."""
    if not (math.isfinite(trials_scale) and trials_scale > 0.0):
        raise ValueError(f"trials_scale must be > 0, got {trials_scale!r}")
    n = max(1, round(exp.n_paper * trials_scale))
    warm_seed = trial_seed(base_seed, exp.code, 998)
    warmup = _trial(index, exp, base_seed, -1, _straight(index, 1), _driver(index, 40.0), (),
                    "warm-up: lane 1, 40 km/h (not scored)", warm_seed)
    trials = []
    for k in range(n):
        seed = trial_seed(base_seed, exp.code, k)
        rng = random.Random(seed)
        if exp.kind == "field":
            lo, hi = (20.0, 40.0) if exp.key == "field1" else (30.0, 55.0)
            v = _spread(lo, hi, n, k)
            lane = k % 3
            trials.append(_trial(index, exp, base_seed, k, _straight(index, lane), _driver(index, v), (),
                                 f"lane {lane}, {v:.0f} km/h", seed))
        elif exp.kind == "lane_change":
            v = _spread(20.0, 60.0, n, k)
            direction = 1 if k % 2 == 0 else -1
            dur = rng.uniform(3.0, 6.0)
            s_lc = rng.uniform(60.0, 140.0)
            route = plan_route(index, ["e_link", "e_drop"], start_lane_id="e_link_1",
                               to_lanes=[f"e_drop_{1 + direction}"], end_s_m=90.0)
            lc = (LaneChangeSpec("e_link", s_lc, direction, dur),)
            trials.append(_trial(index, exp, base_seed, k, route, _driver(index, v), lc,
                                 f"{v:.0f} km/h, {'left' if direction > 0 else 'right'} in {dur:.1f} s at "
                                 f"{s_lc:.0f} m", seed))
        else:
            v = _spread(25.0, 50.0, n, k)
            a_lat = _spread(1.5, 3.0, n, (k * 3) % n)
            left = k % 2 == 0
            route = (plan_route(index, ["e_link", "n2_out"], start_lane_id="e_link_2", end_s_m=90.0) if left else
                     plan_route(index, ["e_link", "s2_out"], start_lane_id="e_link_0", end_s_m=90.0))
            trials.append(_trial(index, exp, base_seed, k, route, _driver(index, v, a_lat), (),
                                 f"{'left' if left else 'right'} turn, {v:.0f} km/h approach, "
                                 f"{a_lat:.1f} m/s^2 in the turn", seed))
    return ExperimentPlan(exp, base_seed, warmup, tuple(trials))


def plan_experiments(index: RoadIndex, seed: int = 0, trials_scale: float = 1.0,
                     keys: Sequence[str] | None = None) -> list[ExperimentPlan]:
    """Every row's plan (or only ``keys``)."""
    known = {e.key: e for e in EXPERIMENTS}
    chosen = list(known) if keys is None else list(keys)
    for key in chosen:
        if key not in known:
            raise ValueError(f"unknown experiment {key!r}; known: {', '.join(known)}")
    return [plan_experiment(index, known[key], seed, trials_scale) for key in chosen]

