"""The paper's experiments as simulator trials (sim.paper_trials): plans, timing through I2, the field metric, rows.

Real components throughout: the bundled corridor, the world, the closed-loop OBU cores.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from obu.profile import VehicleProfile
from road_db.index import RoadIndex
from sim import paper_trials as pt
from sim.closed_loop import VirtualFixSigmas, run_closed_loop, virtual_fix
from sim.ecu import EcuModel
from sim.world import World

PAIRS = {"sim_lane_change": "loop_lane_change", "sim_turn": "loop_turn", "real_lane_change": "loop_real_lane_change",
         "real_turn": "loop_real_turn"}


def test_plans_have_the_papers_trial_counts_and_derived_seeds(index: RoadIndex) -> None:
    plans = {p.experiment.key: p for p in pt.plan_experiments(index, seed=7)}
    assert {k: len(p.trials) for k, p in plans.items()} == {
        "field1": 5, "field2": 10, "sim_lane_change": 13, "sim_turn": 5, "real_lane_change": 13, "real_turn": 5,
        "loop_lane_change": 13, "loop_turn": 5, "loop_real_lane_change": 13, "loop_real_turn": 5}
    assert [t.seed for t in plans["field1"].trials] == [7_001_000 + k for k in range(5)]
    assert plans["real_turn"].trials[2].seed == 7_014_002
    assert plans["field2"].warmup.k == -1 and plans["field2"].warmup.seed == 7_002_998
    # every trial of a row is the same car (same ECU seed: same tyre and steering errors)
    for p in plans.values():
        cars = {t.scenario.vehicles[0].seed for t in (p.warmup, *p.trials)}
        assert cars == {pt.trial_seed(7, p.experiment.code, 999)}
    small = pt.plan_experiments(index, seed=0, trials_scale=0.2)
    assert [len(p.trials) for p in small] == [1, 2, 3, 3, 1, 1, 3, 3, 1, 1]
    with pytest.raises(ValueError, match="trials_scale"):
        pt.plan_experiments(index, trials_scale=0.0)
    with pytest.raises(ValueError, match="unknown experiment 'nope'"):
        pt.plan_experiments(index, keys=["nope"])


def test_rows_come_in_both_calibration_modes_over_the_same_trials(index: RoadIndex) -> None:
    exps = {e.key: e for e in pt.EXPERIMENTS}
    assert len(exps) == len(pt.EXPERIMENTS) == 10
    assert {k: (e.calibration, e.paper_setup) for k, e in exps.items()} == {
        "field1": ("loop", True), "field2": ("loop", True),
        **{k: ("virtual", True) for k in PAIRS}, **{k: ("loop", False) for k in PAIRS.values()}}
    plans = {p.experiment.key: p for p in pt.plan_experiments(index, seed=5, trials_scale=0.3)}
    for virt, loop in PAIRS.items():
        # the loop row re-runs its virtual row's trials: same seeds, same car, same drivers and routes
        a, b = plans[virt], plans[loop]
        assert exps[virt].sensors == exps[loop].sensors and exps[virt].kind == exps[loop].kind
        assert [t.seed for t in a.trials] == [t.seed for t in b.trials]
        for ta, tb in zip(a.trials, b.trials, strict=True):
            va, vb = ta.scenario.vehicles[0], tb.scenario.vehicles[0]
            assert (ta.description, ta.world, va.seed, va.route.section_ids, va.lane_changes, va.driver) == (
                tb.description, tb.world, vb.seed, vb.route.section_ids, vb.lane_changes, vb.driver)
        assert pt.PUBLISHED[virt] and loop not in pt.PUBLISHED and loop not in pt.GOAL_METRICS


def test_virtual_fix_is_the_true_front_bumper_pose_between_and_past_snapshots(
    index: RoadIndex, ecu_models: dict[str, EcuModel],
) -> None:
    trial = pt.plan_experiments(index, keys=["sim_turn"], trials_scale=0.2)[0].trials[0]
    fine_cfg = trial.world.model_copy(update={"truth_period_ns": 2_000_000})
    fine = World(index, ecu_models, fine_cfg, trial.scenario.vehicles)
    coarse = World(index, ecu_models, trial.world, trial.scenario.vehicles)  # 20 ms snapshots
    fine.advance_to(trial.world.t0_ns + round(trial.scenario.duration_s * 1e9))
    ref = fine.truth("car0")
    k_turn = int(np.argmax(np.abs(ref.yaw_rate_rps)))  # the middle of the turn: the hardest place to interpolate
    assert abs(ref.yaw_rate_rps[k_turn]) > 0.3
    t_turn = int(ref.t_ns[k_turn]) + 1_000_000 * (int(ref.t_ns[k_turn]) % 20_000_000 == 0)  # not on a snapshot
    t_turn -= (t_turn - trial.world.t0_ns) % 2_000_000
    sig = VirtualFixSigmas(0.05, 0.03, 0.004)
    for stop_ns in (t_turn - 10_000_000, t_turn):  # the last snapshot is 2..20 ms before the query: extrapolation
        coarse.advance_to(stop_ns)
        truth = coarse.truth("car0")
        for t_ns in (stop_ns - 2_000_000 - 7 * 2_000_000, stop_ns - 2_000_000, stop_ns):
            assert int(truth.t_ns[-1]) < stop_ns
            fix = virtual_fix(truth, t_ns, sig)
            k = int(np.searchsorted(ref.t_ns, t_ns))
            assert int(ref.t_ns[k]) == t_ns  # the 2 ms truth has a snapshot exactly there
            assert math.hypot(fix.x_m - ref.front_x_m[k], fix.y_m - ref.front_y_m[k]) < 1e-3
            assert abs(math.remainder(fix.road_heading_rad - ref.heading_rad[k], 2 * math.pi)) < 1e-4
            assert (fix.t_ns, fix.sigma_along_m, fix.sigma_across_m, fix.sigma_heading_rad) == (t_ns, 0.05, 0.03, 0.004)
    with pytest.raises(ValueError, match="outside the truth"):
        virtual_fix(truth, int(truth.t_ns[-1]) + 1_000_000_000)


def test_virtual_calibration_needs_own_delivery_and_a_known_mode(index: RoadIndex) -> None:
    trial = pt.plan_experiments(index, keys=["sim_turn"], trials_scale=0.2)[0].trials[0]
    with pytest.raises(ValueError, match="calibration='virtual' needs association='own'"):
        run_closed_loop(index, trial.scenario, calibration="virtual", association="all", duration_s=1.0)
    with pytest.raises(ValueError, match="calibration must be 'loop' or 'virtual', got 'gps'"):
        run_closed_loop(index, trial.scenario, calibration="gps", duration_s=1.0)  # type: ignore[arg-type]


def test_virtual_calibration_beats_loop_calibration_on_the_same_turn(index: RoadIndex) -> None:
    plans = pt.plan_experiments(index, seed=1, trials_scale=0.2, keys=["sim_turn", "loop_turn"])
    report = pt.run_experiments(index, plans, trials_scale=0.2, keep_plot_runs=True)
    virt, loop = report.rows
    assert (virt.calibration, loop.calibration) == ("virtual", "loop") and virt.trial_seeds == loop.trial_seeds
    # the same trial, calibrated by the sim's exact pose instead of a loop crossing: the y error is no longer
    # floored by the in-lane wander at the loop, nor x by the heading of a car leaving the turn
    for method in ("ours", "paper"):
        v, lp = (virt.ours, loop.ours) if method == "ours" else (virt.paper, loop.paper)
        assert v["mae_y_m"] < lp["mae_y_m"], method
    assert virt.ours["mae_x_m"] < loop.ours["mae_x_m"]
    assert 0.0 < virt.ours["mae_x_m"] < 0.2 and 0.0 < virt.ours["mae_y_m"] < 0.5
    # virtual points reach the tracker as own fixes (no message), every one applied; loops come as messages
    for method in ("paper", "ours"):
        rv, rl = virt.outcomes[0].runs[method], loop.outcomes[0].runs[method]
        assert [r.outcome for r in rv.association] == ["correct"] * 2 == [r.outcome for r in rl.association]
        assert [r.loop_id for r in rv.association] == [r.loop_id for r in rl.association]
        assert rv.counters["own_fixes"] == rv.counters["fixes_applied"] == 2 and rv.counters["own_fixes"] == 2
        assert rv.counters["calibrations_received"] == 0 and rl.counters["calibrations_received"] == 2
        assert rl.counters["own_fixes"] == 0 and rl.counters["fixes_applied"] == 2
        assert {r.reason for r in rv.association} == {"own_fix"}
    # goals only for the paper's setup; the loop row is printed with "no published figure"
    assert {g.scenario for g in report.goals} == {"sim_turn"} and len(report.goals) == 3
    assert loop.published == {} and loop.goal_text("mae_x_m") == pt.NO_PUBLISHED
    data = json.loads(json.dumps(pt.report_to_dict(report)))
    assert [(r["scenario"], r["method"], r["calibration"], r["paper_setup"]) for r in data["rows"]] == [
        ("sim_turn", "paper", "virtual", True), ("sim_turn", "ours", "virtual", True),
        ("loop_turn", "paper", "loop", False), ("loop_turn", "ours", "loop", False)]
    assert data["rows"][3]["note"] == pt.NO_PUBLISHED and data["rows"][3]["published"] == {}
    assert "note" not in data["rows"][1]


def test_trials_vary_speed_direction_duration_and_turn(index: RoadIndex) -> None:
    plans = {p.experiment.key: p for p in pt.plan_experiments(index)}
    lc = plans["sim_lane_change"].trials
    speeds = [t.scenario.vehicles[0].initial_speed_mps for t in lc]
    assert speeds[0] == pytest.approx(20 / 3.6) and speeds[-1] == pytest.approx(60 / 3.6)
    changes = [t.scenario.vehicles[0].lane_changes[0] for t in lc]
    assert [c.direction for c in changes[:4]] == [1, -1, 1, -1]
    assert all(3.0 <= c.duration_s <= 6.0 for c in changes)
    assert len({round(c.duration_s, 3) for c in changes}) == len(changes)
    turns = [t.scenario.vehicles[0].route.section_ids[-1] for t in plans["sim_turn"].trials]
    assert turns == ["n2_out", "s2_out", "n2_out", "s2_out", "n2_out"]
    assert {t.scenario.vehicles[0].profile for t in plans["field2"].trials} == {"cvis_sim_car_obd"}
    assert {t.scenario.vehicles[0].sensors.name for t in plans["real_turn"].trials} == {"realistic"}
    assert {t.scenario.vehicles[0].sensors.name for t in plans["sim_turn"].trials} == {"perfect"}


def test_the_slowest_lane_change_passes_i2_on_green_and_finishes(index: RoadIndex,
                                                                 ecu_models: dict[str, EcuModel]) -> None:
    trial = pt.plan_experiments(index, keys=["sim_lane_change"])[0].trials[0]  # 20 km/h: the longest approach
    spec = trial.scenario.vehicles[0]
    world = World(index, ecu_models, trial.world, trial.scenario.vehicles)
    world.advance_to(trial.world.t0_ns + round(trial.scenario.duration_s * 1e9))
    truth = world.truth("car0")
    assert truth.route_s_m[-1] > spec.route.length_m - 1.0  # reached the end of the route
    assert float(np.min(truth.speed_mps)) > 0.8 * (spec.initial_speed_mps or 0.0)  # never stopped at a red
    assert {c.loop_id for c in world.crossings} == {"lp_e_link_1", "lp_e_drop_2"}  # left lane change, two loops


def test_field_error_is_the_along_error_when_the_truth_leaves_the_segment(
    index: RoadIndex, ecu_models: dict[str, EcuModel], profiles: dict[str, VehicleProfile],
) -> None:
    trial = pt.plan_experiments(index, keys=["field1"], trials_scale=0.2)[0].trials[0]
    run = run_closed_loop(index, trial.scenario, method="paper", rate_hz=pt.REPORT_RATE_HZ, world_config=trial.world,
                          profiles=profiles)[0]
    world = World(index, ecu_models, trial.world, trial.scenario.vehicles)
    world.advance_to(trial.world.t0_ns + round(trial.scenario.duration_s * 1e9))
    truth = world.truth("car0")
    err = pt.field_error_m(run, truth, trial.start_route_s_m, pt.FIELD1_LENGTH_M)
    # independently: the report nearest the first truth snapshot past the end line
    end = trial.start_route_s_m + pt.FIELD1_LENGTH_M
    t_end = int(truth.t_ns[np.argmax(truth.route_s_m >= end)])
    nearest = int(np.argmin(np.abs(run.t_ns - t_end)))
    assert abs(run.t_ns[nearest] - t_end) <= 30_000_000
    assert err == pytest.approx(float(run.along_m[nearest]), abs=0.02)
    assert 0.0 < abs(err) < 3.0  # the paper's method on 1 km/h OBD speed at 5 Hz, with a speed-wandering driver
    assert math.isnan(pt.field_error_m(run, truth, trial.start_route_s_m, 10_000.0))  # never leaves the segment


def test_a_field_row_scores_both_methods_against_the_published_figures(index: RoadIndex) -> None:
    plans = pt.plan_experiments(index, seed=3, trials_scale=0.2, keys=["field1"])
    ticks: list[str] = []
    report = pt.run_experiments(index, plans, trials_scale=0.2, progress=ticks.append)
    # one world each for the warm-up and the trial, replayed for the warm-up (ours), the paper's method and ours
    assert pt.count_worlds(plans) == 2 and pt.count_runs(plans) == 3
    assert len(ticks) == 5 and sum(t.endswith("(world)") for t in ticks) == 2
    (row,) = report.rows
    assert row.trial_seeds == [3_001_000]
    assert row.metric_names == ["error_trial1_m", "mean_abs_error_m", "mean_error_m", "mpe_pct",
                                "lane_correct_pct"]
    assert row.published["error_trial1_m"] == -0.21 and row.published["mean_abs_error_m"] == 0.188
    for values in (row.paper, row.ours):
        assert values["mean_abs_error_m"] == pytest.approx(abs(values["error_trial1_m"]))
        assert values["mpe_pct"] == pytest.approx(100 * values["mean_abs_error_m"] / 37.5)
        assert 99.0 <= values["lane_correct_pct"] <= 100.0
    assert row.ours["mean_abs_error_m"] < 0.1  # ours learned the tyre scale on the warm-up drive
    assert row.ours["mean_abs_error_m"] < row.paper["mean_abs_error_m"]
    goals = {g.text: g for g in report.goals}
    g = goals["mean |error| m <= 0.063 (published 0.188 / 3)"]
    assert g.value == row.ours["mean_abs_error_m"] and g.passed is (g.value <= 0.188 / 3)
    data = json.loads(json.dumps(pt.report_to_dict(report)))
    assert [(r["scenario"], r["method"]) for r in data["rows"]] == [("field1", "paper"), ("field1", "ours")]
    assert data["rows"][1]["mean_abs_error_m"] == pytest.approx(row.ours["mean_abs_error_m"])
    assert data["rows"][1]["published"]["mpe_pct"] == 0.5
    assert data["rows"][0]["per_trial"][0]["seed"] == 3_001_000
