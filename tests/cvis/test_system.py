"""End to end, real processes on loopback (:mod:`cvis.system`): a router, the two RSU daemons of the bundled
database replaying a sim run's actuations, and one OBU daemon per simulated car (its CAN log replayed in real time
onto its own python-can virtual bus), all on one common epoch; an in-process collector records every position
report and calibration. One run of the demo scenario (:mod:`sim.demo_scenario`, 45 s) is shared by every test:

* ``s0``/``s1`` side by side in adjacent lanes cross the ``e_link`` row within 0.2 s (both acquiring); ``s1`` and
  ``s2`` cross the ``e_drop`` row within 0.2 s in adjacent lanes (``s1`` tracking, ``s2`` acquiring), ``s0`` in the
  third lane within about a second;
* ``p0``/``p1`` drive in the same lane at 1 s headway from the middle of ``e_link`` on (``p0`` changed lanes);
* in the longest quiet gap between actuations, RSU ``rsu_I1`` is stopped and restarted, then the router.

Bounds (justified in each test): an OBU may never accept another car's crossing; a report the OBU flags
``tracking`` (its 1-sigma across the road below 0.5 m) must be in the true lane, within 1.5 m (3 sigma) across.
"""

from __future__ import annotations

import itertools
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from cvis.scoring import Actuation, RunScore
from cvis.system import ExitInfo, ReceivedReport, System, SystemConfig, load_actuations
from protocol.position import PositionStatus
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from sim.demo_scenario import write_demo_run

INDEX = RoadIndex.build(load_road_db(default_db_path()))
QUIET_GAP_S = 8.0
"""The restarts need this long without any actuation: RSU restart ~1.5 s, router restart ~1.5 s, reconnect ~1 s,
the RSU's settle time 1 s after the link returns."""


@dataclass
class Outcome:
    system: System
    score: RunScore
    actuations: list[Actuation]
    exits: dict[str, ExitInfo]
    rsu_exit: ExitInfo
    router_exit: ExitInfo
    rsu_restarted_s: float
    router_down_s: tuple[float, float]
    gap_s: tuple[float, float]


def _quiet_gap(actuations: list[Actuation], t0_ns: int) -> tuple[float, float]:
    times = sorted((a.on_time_ns - t0_ns) / 1e9 for a in actuations)
    return max(itertools.pairwise(times), key=lambda ab: ab[1] - ab[0])


@pytest.fixture(scope="module")
def outcome(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Outcome]:
    run_dir = tmp_path_factory.mktemp("system") / "run"
    write_demo_run(INDEX, run_dir)
    actuations = load_actuations(run_dir)
    system = System(SystemConfig(run_dir=run_dir, verbose=True))
    t0 = system.run.t0_ns
    gap = _quiet_gap(actuations, t0)
    assert gap[1] - gap[0] >= QUIET_GAP_S, f"no quiet gap of {QUIET_GAP_S} s between actuations: {gap}"
    try:
        system.start()
        assert system.late_start_s == 0.0, f"daemons ready {system.late_start_s:.1f} s after the first CAN frame"
        system.wait_sim(gap[0] + 1.0)
        rsu_exit = system.stop_rsu("rsu_I1", signal.SIGINT)
        system.start_rsu("rsu_I1")
        rsu_restarted_s = system.sim_s()
        system.wait_sim(rsu_restarted_s + 0.5)
        down_s = system.sim_s()
        router_exit = system.stop_router(signal.SIGTERM)
        time.sleep(0.5)
        system.start_router()
        router_down = (down_s, system.sim_s())
        assert router_down[1] + 3.0 < gap[1], f"restarts took too long: router back at {router_down[1]:.1f} s"
        system.wait_sim(system.run.duration_s + 0.3)
        final = system.query_all_status()
        names = [p.name for p in system.daemons]
        exits = system.shutdown({n: signal.SIGINT if i % 2 else signal.SIGTERM for i, n in enumerate(names)})
        score = system.score(final)
    finally:
        system.close()
    yield Outcome(system, score, actuations, exits, rsu_exit, router_exit, rsu_restarted_s, router_down, gap)


def _reports(o: Outcome, vid: str) -> list[ReceivedReport]:
    col = o.system.collector
    assert col is not None
    return [r for r in col.reports if r.report.vehicle_id == vid]


def _s(o: Outcome, a: Actuation) -> float:
    return (a.on_time_ns - o.system.run.t0_ns) / 1e9


def test_the_scenario_has_cars_side_by_side_and_at_one_second_headway(outcome: Outcome) -> None:
    rows: dict[str, list[Actuation]] = {}
    for a in outcome.actuations:
        rows.setdefault(a.loop_id.rsplit("_", 1)[0], []).append(a)
    e_link = {a.vehicle_ids[0]: a for a in rows["lp_e_link"]}
    e_drop = [a for a in rows["lp_e_drop"]]
    assert abs(_s(outcome, e_link["s0"]) - _s(outcome, e_link["s1"])) < 0.2
    assert e_link["s0"].loop_id == "lp_e_link_0" and e_link["s1"].loop_id == "lp_e_link_1"
    side = {a.vehicle_ids[0]: a for a in e_drop if a.vehicle_ids[0].startswith("s")}
    assert {side[v].loop_id for v in ("s0", "s1", "s2")} == {"lp_e_drop_0", "lp_e_drop_1", "lp_e_drop_2"}
    assert abs(_s(outcome, side["s1"]) - _s(outcome, side["s2"])) < 0.2  # aligned by construction; s0 drifts
    assert abs(_s(outcome, side["s0"]) - _s(outcome, side["s1"])) < 1.5
    platoon = {a.vehicle_ids[0]: a for a in e_drop if a.vehicle_ids[0].startswith("p")}
    assert platoon["p0"].loop_id == platoon["p1"].loop_id == "lp_e_drop_2"
    assert 0.7 < _s(outcome, platoon["p1"]) - _s(outcome, platoon["p0"]) < 1.3
    assert all(len(a.vehicle_ids) == 1 for a in outcome.actuations)  # each actuation is one car's


def test_no_obu_accepts_another_cars_crossing(outcome: Outcome) -> None:
    assoc = outcome.score.association
    assert set(assoc) == {"s0", "s1", "s2", "p0", "p1", "w0"}
    for vid, a in assoc.items():
        assert a.wrong == () and a.unknown == (), (vid, a)
        assert len(a.correct) + len(a.missed) == a.own, (vid, a)
        counters = outcome.score.counts.obu[vid]
        assert counters["calibrations_accepted"] == len(a.correct), (vid, counters, a)
    # every car acquires on its first row, hints and all: side by side within 0.2 s (s0/s1 on e_link, s2 on e_drop)
    firsts = {"s0": "lp_e_link_0", "s1": "lp_e_link_1", "s2": "lp_e_drop_2", "p0": "lp_e_link_1",
              "p1": "lp_e_link_2", "w0": "lp_w_link_1"}
    for vid, loop in firsts.items():
        assert assoc[vid].correct and assoc[vid].correct[0][0] == loop, (vid, assoc[vid])
    # tracking, beside two others crossing the same row within 0.2 s: s0 and s1 take their own crossing only
    assert [c[0] for c in assoc["s0"].correct] == ["lp_e_link_0", "lp_e_drop_0"]
    assert [c[0] for c in assoc["s1"].correct] == ["lp_e_link_1", "lp_e_drop_1"]
    assert [c[0] for c in assoc["w0"].correct] == ["lp_w_link_1", "lp_w_west_1"]


def test_the_platoon_at_one_second_headway_takes_its_second_crossings(outcome: Outcome) -> None:
    for vid in ("p0", "p1"):
        assert [c[0] for c in outcome.score.association[vid].correct] == [
            "lp_e_link_1" if vid == "p0" else "lp_e_link_2", "lp_e_drop_2"]


def test_tracking_reports_are_lane_level(outcome: Outcome) -> None:
    """A report flagged tracking claims a 1-sigma across the road under 0.5 m (TrackerConfig): it must name the
    true lane and be within 3 sigma = 1.5 m across (a lane is 3.5 m wide: 1.75 m from its centre is the next lane).
    Along: 300 m between loop rows and a speed error of up to 1 % unlearned before the second fix: 3 m."""
    rows = {(r.label, r.status): r for r in outcome.score.accuracy}
    tracking = rows[("all", PositionStatus.TRACKING.value)]
    assert tracking.n > 300
    assert tracking.lane_correct_pct >= 99.0, tracking
    assert tracking.across.max_m < 1.5 and tracking.across.p95_m < 0.75, tracking
    assert tracking.along.max_m < 3.0, tracking
    for vid, errors in outcome.score.errors.items():
        tr = [e for e in errors if e.status == PositionStatus.TRACKING.value]
        assert len(tr) >= 10, (vid, len(tr))  # every car is tracked for a while (p0 briefly: see below)
        assert sum(bool(e.lane_ok) for e in tr if e.lane_ok is not None) >= 0.98 * sum(
            e.lane_ok is not None for e in tr), vid


def test_cars_without_an_early_lane_change_stay_lane_level_throughout(outcome: Outcome) -> None:
    """Every positioned report, whatever its status, of the cars that do not change lanes: lane correct >= 98 %,
    across <= 1 m (the lane keeping wander is 0.2 m SD; the reckoning adds the rest)."""
    for row in outcome.score.accuracy:
        if row.status == "all" and row.label in ("s0", "s1", "s2", "p1", "w0"):
            assert row.lane_correct_pct >= 98.0 and row.across.max_m < 1.0, row


def test_a_lane_change_right_after_the_first_fix_stays_lane_level(outcome: Outcome) -> None:
    """p0 changes lanes ~1.3 s after its first fix: it must not drift off (it once ended 24 m off, lost). The
    lane-line crossing itself costs a few reports at 10 Hz (the reported and the true lane switch a few tenths of a
    second apart), hence 97 % over its ~240 positioned reports rather than the 98 % of the cars that keep their lane."""
    row = next(r for r in outcome.score.accuracy if r.label == "p0" and r.status == "all")
    assert row.lane_correct_pct >= 97.0 and row.across.max_m < 1.5, row


def test_every_calibration_is_sent_and_received_despite_the_restarts(outcome: Outcome) -> None:
    score = outcome.score
    per_rsu: dict[str, int] = {}
    for a in outcome.actuations:
        rsu = INDEX.loop(a.loop_id).rsu_id
        per_rsu[rsu] = per_rsu.get(rsu, 0) + 1
    for rsu, n in per_rsu.items():
        # the restarted RSU replays its file from the start: what it missed is judged by its hygiene (too old:
        # rejected), so it may send a recent one twice (the OBUs drop the duplicate), never fewer
        assert score.counts.rsu[rsu]["messages_sent"] >= n, (rsu, score.counts.rsu[rsu])
        assert score.counts.rsu[rsu]["calibrations_expired"] == 0
    assert len(outcome.system.retired_status.get("rsu_I1", [])) == 1
    col = outcome.system.collector
    assert col is not None
    got = {(c.message.loop_id, c.message.actuate_time_ns - outcome.system.offset_ns) for c in col.calibrations}
    assert got == {(a.loop_id, a.on_time_ns) for a in outcome.actuations}
    assert col.bad == 0 and col.dropped == 0
    first: dict[tuple[str, int], int] = {}
    for c in col.calibrations:
        key = (c.message.loop_id, c.message.actuate_time_ns)
        first[key] = min(first.get(key, c.received_ns), c.received_ns)
    latency_ms = [(t - k[1]) / 1e6 for k, t in first.items()]
    assert max(latency_ms) < 100.0, latency_ms  # the RSUs publish at once (they hold only when nobody listens)


def test_crossings_after_the_restarts_are_accepted_and_reports_resume(outcome: Outcome) -> None:
    after = outcome.router_down_s[1]
    assoc = outcome.score.association
    for vid in ("s0", "s1", "s2", "w0"):  # their crossings after both restarts (e_drop, w_west) are all taken
        later = [t for _, t in assoc[vid].correct if t > after]
        assert later, (vid, assoc[vid], after)
        assert not [t for _, t in assoc[vid].missed if t > after], (vid, assoc[vid])
    for vid in outcome.system.vehicle_ids:  # every OBU publishes again within 3 s of the router's return
        times = [outcome.system.sim_s(r.received_ns) for r in _reports(outcome, vid)]
        assert any(after < t < after + 3.0 for t in times), (vid, after)
        assert not any(outcome.router_down_s[0] + 0.3 < t < after - 0.3 for t in times), vid
    assert outcome.rsu_exit.returncode == 0 and not outcome.rsu_exit.killed, outcome.rsu_exit
    assert outcome.router_exit.returncode == 0 and not outcome.router_exit.killed, outcome.router_exit


def test_daemons_exit_cleanly_on_sigint_and_sigterm(outcome: Outcome) -> None:
    exits = outcome.exits
    assert {e.signal_name for e in exits.values()} == {"SIGINT", "SIGTERM"}
    for name, e in exits.items():
        assert e.returncode == 0 and not e.killed and e.took_s < 3.0, (name, e)
    for proc in [outcome.system.router, *outcome.system.daemons]:
        log = proc.log_text(since_start=False)
        assert "Traceback" not in log, (proc.name, log[-2000:])


def test_the_obus_wrote_their_learned_parameters(outcome: Outcome) -> None:
    state_dir: Path = outcome.system.state_dir
    assert sorted(p.stem for p in state_dir.glob("*.json")) == sorted(outcome.system.vehicle_ids)
