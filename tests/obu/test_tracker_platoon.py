"""The platoon at 1 s headway, offline: the demo scenario's p0 and p1 (the end-to-end test's cars) simulated, every
actuation turned into its calibration message by the RSU core, and each car's OBU core replaying its own CAN log with
**all** the messages. The two cars cross the e_drop row in the same lane ~1 s (~12 m) apart, 316 m after their
first fixes, with unlearned wheel-speed scales: the position gate (~6 m along sigma) holds both crossings; the
odometry-time signature tells each car its own."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from cvis.sim_run import load_actuations, start_hints
from obu.association import AcquireMode, Decision
from obu.can.source import iter_log_samples
from obu.profile import find_profile
from obu.replay import run_replay
from obu.tracker import CalibrationOutcome, Tracker, TrackerConfig
from protocol.calibration import CalibrationMessage
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.detector_files import read_actuations_jsonl
from rsu.replay import build_messages
from sim.demo_scenario import write_demo_run

INDEX = RoadIndex.build(load_road_db(default_db_path()))
OWN_LOOPS = {"p0": ["lp_e_link_1", "lp_e_drop_2"], "p1": ["lp_e_link_2", "lp_e_drop_2"]}
_PARTNER = {"p0": "p1", "p1": "p0"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    out = tmp_path_factory.mktemp("platoon") / "run"
    write_demo_run(INDEX, out, seed=0)
    yield out


def _messages(run: Path) -> list[CalibrationMessage]:
    acts, problems = read_actuations_jsonl(run / "actuations.jsonl")
    assert not problems
    return build_messages(INDEX, acts)


def _replay(run: Path, vid: str, *, odometry: bool) -> list[CalibrationOutcome]:
    hint = start_hints(run, INDEX)[vid]
    base = TrackerConfig()
    assoc = base.association.model_copy(update={"acquire": AcquireMode.HINT, "start_section_id": hint.section_id,
                                                 "start_lane_id": hint.lane_id, "odometry_check": odometry})
    profile = find_profile("cvis_sim_car")
    tracker = Tracker(INDEX, profile, vehicle_id=vid, config=base.model_copy(update={"association": assoc}))
    for _ in run_replay(tracker, iter_log_samples(profile, run / "can" / f"{vid}.log"), _messages(run),
                        latency_ns=5_000_000):
        pass
    return tracker.drain_outcomes()


def test_each_platoon_car_takes_only_its_own_crossings(run_dir: Path) -> None:
    caused = {(a.loop_id, a.on_time_ns): a.vehicle_ids for a in load_actuations(run_dir)}
    e_drop = sorted((t, ids[0]) for (loop, t), ids in caused.items() if loop == "lp_e_drop_2" and ids[0] in OWN_LOOPS)
    assert [v for _, v in e_drop] == ["p0", "p1"] and 0.7e9 < e_drop[1][0] - e_drop[0][0] < 1.3e9  # 1 s apart
    for vid, loops in OWN_LOOPS.items():
        outcomes = _replay(run_dir, vid, odometry=True)
        accepted = [o for o in outcomes if o.decision is Decision.ACCEPTED]
        assert [o.loop_id for o in accepted] == loops, (vid, accepted)
        assert all(caused[(o.loop_id, o.actuate_time_ns)] == (vid,) for o in accepted), vid
        (other,) = [o for o in outcomes if o.loop_id == "lp_e_drop_2"
                    and caused[(o.loop_id, o.actuate_time_ns)] == (_PARTNER[vid],)]
        assert other.decision is Decision.REJECTED and other.gate is not None
        if vid == "p1":  # p0's crossing, 0.9 s before p1's own, was inside p1's position gate: the odometer said no
            assert other.reason == "odometry_mismatch", other
            assert other.gate.chi2 < TrackerConfig().association.gate_chi2, other.gate
            assert abs(other.gate.odometry_residual_m) > other.gate.odometry_tolerance_m
        # (p0 takes its own first, and p1's crossing after it is far outside its gate, tight after the fix)


def test_without_the_odometry_signature_both_second_crossings_are_ambiguous(run_dir: Path) -> None:
    caused = {(a.loop_id, a.on_time_ns): a.vehicle_ids for a in load_actuations(run_dir)}
    for vid in OWN_LOOPS:
        outcomes = _replay(run_dir, vid, odometry=False)
        platoon = [o for o in outcomes if o.loop_id == "lp_e_drop_2"
                   and caused[(o.loop_id, o.actuate_time_ns)][0] in OWN_LOOPS]
        assert [o.decision for o in platoon] == [Decision.AMBIGUOUS] * 2, (vid, platoon)


def test_a_crossing_the_samples_have_not_reached_is_never_decided_on_an_extrapolated_pose(run_dir: Path) -> None:
    """A host falling behind: p1's CAN samples stop 0.3 s before its own e_drop crossing while its calibration has
    arrived; once max_wait_s has passed the crossing is rejected ``samples_late`` -- not accepted (nor rejected) on
    the pose extrapolated over the gap -- and the samples that come later do not revive it."""
    caused = {(a.loop_id, a.on_time_ns): a.vehicle_ids for a in load_actuations(run_dir)}
    (own_t,) = [t for (loop, t), ids in caused.items() if loop == "lp_e_drop_2" and ids == ("p1",)]
    hint = start_hints(run_dir, INDEX)["p1"]
    base = TrackerConfig()
    assoc = base.association.model_copy(update={"acquire": AcquireMode.HINT, "start_section_id": hint.section_id,
                                                 "start_lane_id": hint.lane_id})
    profile = find_profile("cvis_sim_car")
    tracker = Tracker(INDEX, profile, vehicle_id="p1", config=base.model_copy(update={"association": assoc}))
    msgs = sorted(_messages(run_dir), key=lambda m: m.actuate_time_ns)
    samples = list(iter_log_samples(profile, run_dir / "can" / "p1.log"))
    stop_ns = own_t - 300_000_000
    mi = 0
    for s in samples:  # everything before the gap, in time order, as a replay feeds it
        if s.t_ns > stop_ns:
            break
        while mi < len(msgs) and msgs[mi].actuate_time_ns + 5_000_000 < s.t_ns:
            tracker.on_calibration(msgs[mi], msgs[mi].actuate_time_ns + 5_000_000)
            mi += 1
        tracker.on_sample(s)
    before = {(o.loop_id, o.actuate_time_ns): o for o in tracker.drain_outcomes()}
    assert before[("lp_e_link_2", next(t for (lp, t), ids in caused.items() if lp == "lp_e_link_2"
                                       and ids == ("p1",)))].decision is Decision.ACCEPTED
    own = next(m for m in msgs if m.loop_id == "lp_e_drop_2" and m.actuate_time_ns == own_t)
    tracker.on_calibration(own, own_t + 5_000_000)  # arrives; the samples are 0.3 s behind it
    tracker.report(own_t + 5_000_000 + 2_100_000_000)  # the host's clock moves on past max_wait_s
    late = [o for o in tracker.drain_outcomes() if o.actuate_time_ns == own_t]
    assert [(o.decision, o.reason) for o in late] == [(Decision.REJECTED, "samples_late")]
    for s in samples:
        if s.t_ns > stop_ns:
            tracker.on_sample(s)
    tracker.flush(samples[-1].t_ns)
    assert not [o for o in tracker.drain_outcomes() if o.actuate_time_ns == own_t]
    assert tracker.counters.get("rejected.samples_late", 0) >= 1  # with the messages chained to it
