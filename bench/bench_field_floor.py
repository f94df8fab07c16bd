"""The floor the OBD speed puts under the field rows of ``cvis eval paper`` (Tables 3 and 4): the distance over each
trial's scored segment (37.5 m, 276.6 m from the calibration loop's entry edge) integrated from the OBD reading of
the car's *true* speed -- 1 km/h, rounded to the nearest step as the sim's ECU does, held for 0.2 s (5 Hz) --
minus the true distance, with an exact speed scale (no tyre error, no noise, no detector timing). A reckoner fed
that reading cannot know better than this, whatever it does between loops; the figure to beat is the row's mean
|error| over its trials, printed beside ours.

The same trials as ``cvis eval paper --seed K`` (:func:`sim.paper_setup.plan_experiment`: same scenarios, same
worlds), seeds 0-2, for two phases of the 5 Hz readings against the trial's clock (the ECU's phase is a detail of
the simulator; the spread between the two shows how much the floor itself depends on it). About a minute.
Run: ``python -m bench field_floor``.
"""

from __future__ import annotations

import numpy as np

from obu.profile import find_profile
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from sim.ecu import EcuModel
from sim.paper_setup import EXPERIMENTS, plan_experiment
from sim.world_tape import record_world

SEEDS = (0, 1, 2)
PHASES_S = (0.0, 0.1)
OBD_PERIOD_S = 0.2
OBD_STEP_MPS = 1.0 / 3.6
DT_S = 0.001


def quantised_distance_error_m(t_s: np.ndarray, speed_mps: np.ndarray, t0_s: float, t1_s: float,
                               phase_s: float) -> float:
    """Distance from ``t0_s`` to ``t1_s`` of the speed read every 0.2 s (at ``phase_s`` + k 0.2 s), rounded to the
    nearest 1 km/h and held, minus the distance of the true speed (both on a 1 ms grid), metres."""
    tt = np.arange(t0_s, t1_s, DT_S)
    read_at = np.floor((tt - phase_s) / OBD_PERIOD_S) * OBD_PERIOD_S + phase_s
    held = np.round(np.interp(read_at, t_s, speed_mps) / OBD_STEP_MPS) * OBD_STEP_MPS
    return float(np.sum(held - np.interp(tt, t_s, speed_mps)) * DT_S)


def trial_errors_m(index: RoadIndex, key: str, seed: int) -> list[list[float]]:
    """Per phase of :data:`PHASES_S`, the floor error of each trial of row ``key`` (seed ``seed``)."""
    exp = next(e for e in EXPERIMENTS if e.key == key)
    profile = find_profile(exp.profile)
    out: list[list[float]] = [[] for _ in PHASES_S]
    for trial in plan_experiment(index, exp, seed).trials:
        tape = record_world(index, trial.scenario, profiles={exp.profile: profile}, world_config=trial.world,
                            rate_hz=20.0, models={exp.profile: EcuModel(profile)})
        truth = tape.truths["car0"]
        route_s = np.maximum.accumulate(np.nan_to_num(truth.route_s_m, nan=-1e9))
        t_s = (truth.t_ns - truth.t_ns[0]) * 1e-9
        t0 = float(np.interp(trial.start_route_s_m, route_s, t_s))
        t1 = float(np.interp(trial.start_route_s_m + exp.length_m, route_s, t_s))
        for k, phase in enumerate(PHASES_S):
            out[k].append(quantised_distance_error_m(t_s, truth.speed_mps, t0, t1, phase))
    return out


def main() -> None:
    index = RoadIndex.build(load_road_db(default_db_path()))
    for key in ("field1", "field2"):
        for seed in SEEDS:
            per_phase = trial_errors_m(index, key, seed)
            means = ", ".join(f"{np.mean(np.abs(e)):.3f}" for e in per_phase)
            trials = " ".join(f"{x:+.2f}" for x in per_phase[0])
            print(f"   {key} seed {seed}: OBD quantisation alone, mean |error| {means} m (phases "
                  f"{', '.join(f'{p:g}' for p in PHASES_S)} s); trials (phase 0) {trials}", flush=True)
    print("   compare: the row's 'ours' mean |error| in `cvis eval paper --seed K`")


if __name__ == "__main__":
    main()
