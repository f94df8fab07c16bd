"""Each trial's world simulated once (sim.world_tape) and replayed into the OBU cores of every method and calibration
mode gives the runs of one closed loop per run; the row groups in a spawn process pool give the same table."""

from __future__ import annotations

import numpy as np
import pytest

from obu.profile import VehicleProfile
from road_db.index import RoadIndex
from sim import paper_trials as pt
from sim.closed_loop import VehicleRun, run_closed_loop
from sim.world_tape import record_world, replay_closed_loop

ARRAYS = ("t_ns", "along_m", "across_m", "x_m", "y_m", "sigma_along_m", "sigma_across_m", "since_cal_m",
          "lane_correct", "report_lane", "status")


def same_run(a: VehicleRun, b: VehicleRun) -> bool:
    for f in ARRAYS:
        x, y = getattr(a, f), getattr(b, f)
        if not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            return False
    return a.counters == b.counters and a.learned == b.learned and a.association == b.association


@pytest.mark.parametrize("key", ["real_turn", "field1"])
def test_a_replayed_world_gives_the_closed_loop_runs(index: RoadIndex, profiles: dict[str, VehicleProfile],
                                                     key: str) -> None:
    plan = pt.plan_experiments(index, seed=4, trials_scale=0.2, keys=[key])[0]
    trial = plan.trials[0]
    tape = record_world(index, trial.scenario, profiles=profiles, world_config=trial.world,
                        rate_hz=pt.REPORT_RATE_HZ)
    assert len(tape.steps) > 100 and set(tape.truths) == {"car0"}
    assert sum(len(st.deliveries) for st in tape.steps) == 2  # the two loops the car crosses
    for method in ("paper", "ours"):
        for calibration in ("loop", "virtual"):
            ref = run_closed_loop(index, trial.scenario, method=method, rate_hz=pt.REPORT_RATE_HZ,
                                  world_config=trial.world, profiles=profiles, calibration=calibration)
            got = replay_closed_loop(index, tape, method=method, profiles=profiles, calibration=calibration)
            assert len(ref) == len(got) == 1
            assert same_run(ref[0], got[0]), (method, calibration)
            assert np.isfinite(got[0].x_m).sum() > 50


def test_bad_replay_arguments_are_named(index: RoadIndex, profiles: dict[str, VehicleProfile]) -> None:
    trial = pt.plan_experiments(index, seed=4, trials_scale=0.2, keys=["field1"])[0].trials[0]
    with pytest.raises(ValueError, match="rate_hz"):
        record_world(index, trial.scenario, profiles=profiles, rate_hz=0.0)
    tape = record_world(index, trial.scenario, profiles=profiles, world_config=trial.world, rate_hz=5.0)
    with pytest.raises(ValueError, match="method"):
        replay_closed_loop(index, tape, method="kalman", profiles=profiles)
    with pytest.raises(ValueError, match="calibration"):
        replay_closed_loop(index, tape, profiles=profiles, calibration="gps")  # type: ignore[arg-type]


def test_rows_sharing_a_code_share_their_worlds_and_a_pool_gives_the_same_table(index: RoadIndex) -> None:
    keys = ["field1", "sim_turn", "loop_turn"]
    plans = pt.plan_experiments(index, seed=5, trials_scale=0.2, keys=keys)
    assert pt.count_worlds(plans) == 2 + 2  # field1: warm-up + 1 trial; sim_turn and loop_turn: the same 2 worlds
    assert pt.count_runs(plans) == 3 * (1 + 2)
    ticks: list[str] = []
    serial = pt.run_experiments(index, plans, trials_scale=0.2, progress=ticks.append)
    assert len(ticks) == pt.count_worlds(plans) + pt.count_runs(plans)
    assert (serial.total_runs, serial.worlds) == (9, 4)
    ticks_pool: list[str] = []
    pooled = pt.run_experiments(index, plans, trials_scale=0.2, progress=ticks_pool.append, workers=2)
    assert sorted(ticks_pool) == sorted(ticks)
    assert [r.experiment.key for r in pooled.rows] == keys
    for a, b in zip(serial.rows, pooled.rows, strict=True):
        assert a.paper == b.paper and a.ours == b.ours and a.trial_seeds == b.trial_seeds
    assert [g.value for g in serial.goals] == [g.value for g in pooled.goals]
    with pytest.raises(ValueError, match="workers"):
        pt.run_experiments(index, plans, workers=0)
