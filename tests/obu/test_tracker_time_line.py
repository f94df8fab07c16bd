"""The OBU core across a receive clock set back by an hour (the synthetic drive of ``test_tracker``): the time line
restarts from the pose, the next own crossing is accepted on the new line, and nothing from the old line leaks."""

from __future__ import annotations

import dataclasses

import pytest

from obu.association import AssociationConfig, Decision
from obu.sample import FLAG_TIME_STEP
from obu.tracker import Tracker, TrackerConfig
from protocol.position import PositionReport, PositionStatus
from tests.obu.test_tracker import (
    FIRST,
    FIXES,
    INDEX,
    LEARNED,
    OWN,
    PRECISE,
    PROFILE,
    SAMPLE_NS,
    SPEED,
    T0,
    X0,
    calibration,
    cross_ns,
    sample,
    true_x,
)

HOUR_NS = 3600 * 10**9
STEP_AT_X = 150.0
"""Where the clock is set back (front bumper x, m): on e_link, after its loop, before e_drop's."""


def drive_with_step(tracker: Tracker, until_x_m: float, *, step: bool = True) -> list[tuple[int, PositionReport]]:
    """Drive as ``test_tracker.drive``; from STEP_AT_X on, every time (samples, the second crossing's actuation and
    arrival) is an hour earlier, and the first sample of the new line makes the tracker restart, as the daemon does
    on FLAG_TIME_STEP. Returns (true time, report)."""
    step_k = round((STEP_AT_X - X0) / SPEED * 1e9 / SAMPLE_NS)
    shift = HOUR_NS if step else 0
    second = calibration("lp_e_drop_1", cross_ns(341.6) - shift, seq=1)  # the RSUs' clock: the new line's
    msgs = [(OWN[0].sent_at_ns, OWN[0]), (second.sent_at_ns + shift, second)]  # (true time sent, message)
    out = []
    n = round((until_x_m - X0) / SPEED * 1e9 / SAMPLE_NS)
    for k in range(n + 1):
        t_true = T0 + k * SAMPLE_NS
        t = t_true - (shift if k >= step_k else 0)
        s = sample(t)
        if k == step_k and step:
            s = dataclasses.replace(s, flags=FLAG_TIME_STEP)
            tracker.restart_time_line(t)
        while msgs and msgs[0][0] <= t_true:
            tracker.on_calibration(msgs.pop(0)[1], t)  # received now, on the OBU's clock
        tracker.on_sample(s)
        if k % 5 == 0:
            out.append((t_true, tracker.report(t)))
    return out


def test_a_clock_set_back_restarts_from_the_pose_and_takes_the_next_crossing_on_the_new_line() -> None:
    hint = AssociationConfig(start_section_id="e_link", start_lane_id="e_link_1", acquire_window_s=0.5)
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=TrackerConfig(fixes=FIXES, reckoner=PRECISE,
                                                                          association=hint), params=LEARNED)
    got = drive_with_step(tr, until_x_m=420.0)
    outcomes = tr.drain_outcomes()
    assert [(o.loop_id, o.decision) for o in outcomes] == [("lp_e_link_1", Decision.ACCEPTED),
                                                           ("lp_e_drop_1", Decision.ACCEPTED)]
    assert tr.counters["time_line_restarts"] == 1 and tr.counters["fixes_applied"] == 2
    new_line = [(tt, r) for tt, r in got if true_x(tt) >= STEP_AT_X]
    assert new_line[0][1].t_ns < got[0][1].t_ns  # an hour back
    assert "time_line_restarted" in new_line[0][1].flags
    assert not any("time_line_restarted" in r.flags for _, r in new_line[1:])
    before_fix = [r for tt, r in new_line if tt < OWN[0].actuate_time_ns + (341.6 - 25.0) / SPEED * 1e9]
    assert before_fix and all(r.status is PositionStatus.ACQUIRING for r in before_fix)
    after_fix = [(tt, r) for tt, r in new_line if true_x(tt) > 360.0]
    assert after_fix and all(r.status is not PositionStatus.ACQUIRING for _, r in after_fix)
    for tt, r in after_fix:
        assert (r.section_id, r.lane_id) == ("e_drop", "e_drop_1")
        assert r.x_m == pytest.approx(true_x(tt), abs=0.3)
        assert r.provenance is not None and r.provenance.loop_id == "lp_e_drop_1"
        assert 0.0 <= r.provenance.time_since_s < 7.0  # timed on the new line, not an hour off


def test_without_the_restart_the_old_line_starves_the_tracker() -> None:
    """The reason for the restart: fed the new line's samples as they are, the reckoner drops them all."""
    cfg = TrackerConfig(fixes=FIXES, reckoner=PRECISE, association=FIRST)
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=cfg, params=LEARNED)
    step_k = round((STEP_AT_X - X0) / SPEED * 1e9 / SAMPLE_NS)
    for k in range(step_k + 100):
        tr.on_sample(sample(T0 + k * SAMPLE_NS - (HOUR_NS if k >= step_k else 0)))
    assert tr._reckoner.counters["out_of_order"] == 100


def test_the_paper_method_restarts_cold() -> None:
    cfg = TrackerConfig(fixes=FIXES, reckoner=PRECISE, association=FIRST)
    tr = Tracker(INDEX, PROFILE, method="paper", vehicle_id="veh1", config=cfg)
    got = drive_with_step(tr, until_x_m=420.0)
    assert tr.counters["time_line_restarts"] == 1
    assert [o.decision for o in tr.drain_outcomes()] == [Decision.ACCEPTED, Decision.ACCEPTED]
    last_t, last = got[-1]
    assert (last.section_id, last.lane_id) == ("e_drop", "e_drop_1")
    assert last.x_m == pytest.approx(true_x(last_t), abs=1.0)


def test_the_flags_of_what_the_restart_decided_reach_the_next_report() -> None:
    hint = AssociationConfig(start_section_id="e_link", start_lane_id="e_link_1", acquire_window_s=0.5)
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=TrackerConfig(fixes=FIXES, reckoner=PRECISE,
                                                                          association=hint), params=LEARNED)
    t = T0
    for k in range(round((60.0 - X0) / SPEED * 1e9 / SAMPLE_NS)):
        t = T0 + k * SAMPLE_NS
        if t >= OWN[0].sent_at_ns and not tr.counters["calibrations_received"]:
            tr.on_calibration(OWN[0], t)
        tr.on_sample(sample(t))
        if k % 5 == 0:
            tr.report(t)
    # a crossing the samples have not reached yet: still waiting when the clock is set back
    tr.on_calibration(calibration("lp_e_drop_1", t + 10_000_000, seq=9), t + 20_000_000)
    assert tr.pending == 1
    tr.restart_time_line(t - HOUR_NS)
    tr.on_sample(sample(t - HOUR_NS + SAMPLE_NS))
    rep = tr.report(t - HOUR_NS + SAMPLE_NS)
    outcomes = tr.drain_outcomes()
    assert [(o.loop_id, o.decision, o.reason) for o in outcomes][-1] == ("lp_e_drop_1", Decision.REJECTED,
                                                                         "undecided_at_end")
    assert {"time_line_restarted", "calibration_rejected"} <= set(rep.flags)
