"""The OBU core end to end on a synthetic drive (a plumbing test: the samples follow the estimator's own model).

The car drives east at a constant 12 m/s in the centre of lane 1 of Main Rd (y = -5.25 m): e_west, I1, e_link
(276.6 m), I2, e_drop. Loops lp_e_link_1 (front bumper at x = 25 m) and lp_e_drop_1 (x = 341.6 m) are its own
crossings; other vehicles' crossings are mixed in: one beside it (lane 2) 0.1 s later, one behind it in the same
lane 1 s later.
"""

from __future__ import annotations

import pytest

from obu.association import AcquireMode, AssociationConfig, Decision
from obu.fixes import FixConfig
from obu.profile import builtin_profile_path, load_profile
from obu.reckoning.types import LearnedParams, ReckonerConfig
from obu.sample import MotionSample
from obu.tracker import Tracker, TrackerConfig
from protocol import keys
from protocol.calibration import CalibrationMessage
from protocol.codec import decode_position_report, encode
from protocol.detector import LoopActuation
from protocol.position import PositionReport, PositionStatus
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration

INDEX = RoadIndex.build(load_road_db(default_db_path()))
PROFILE = load_profile(builtin_profile_path("cvis_sim_car"))
T0 = 1_700_000_000_000_000_000
SPEED = 12.0
X0 = -100.0  # front bumper at t = T0
SAMPLE_NS = 20_000_000  # 50 Hz
# learned on an earlier trip: tight calibration parameters, so that the covariance stays lane-level between loops
LEARNED = LearnedParams(sigma_speed_scale=1e-4, sigma_steering_offset_rad=1e-6, sigma_understeer_gradient_s2pm=1e-5)
# the synthetic car drives exactly parallel to the lane: a tight heading at the loop (default 0.01 rad)
FIXES = FixConfig(heading_sigma_rad=0.002)
PRECISE = ReckonerConfig(curvature_noise_pm=1e-5)  # a precise steering sensor
FIRST = AssociationConfig(acquire=AcquireMode.FIRST)


def cross_ns(x_m: float) -> int:
    """When the front bumper crosses x, plus the detector's mean scan delay (5 ms)."""
    return T0 + round(((x_m - X0) / SPEED + 0.005) * 1e9)


def calibration(loop_id: str, on_ns: int, seq: int = 0) -> CalibrationMessage:
    loop = INDEX.loop(loop_id)
    act = LoopActuation(sender_id="det", seq=seq, sent_at_ns=on_ns, rsu_id=loop.rsu_id, loop_id=loop_id,
                        on_time_ns=on_ns)
    return build_calibration(INDEX, act, sender_id=loop.rsu_id, seq=seq, sent_at_ns=on_ns + 5_000_000)


def sample(t_ns: int) -> MotionSample:
    v = SPEED
    return MotionSample(t_ns=t_ns, wheel_speed_fl_mps=v, wheel_speed_fr_mps=v, wheel_speed_rl_mps=v,
                        wheel_speed_rr_mps=v, vehicle_speed_mps=v, steering_wheel_angle_rad=0.0, yaw_rate_rps=0.0)


def drive(tracker: Tracker, msgs: list[CalibrationMessage], until_x_m: float) -> list[PositionReport]:
    msgs = sorted(msgs, key=lambda m: m.sent_at_ns)
    reports = []
    n = round((until_x_m - X0) / SPEED * 1e9 / SAMPLE_NS)
    for k in range(n + 1):
        t = T0 + k * SAMPLE_NS
        while msgs and msgs[0].sent_at_ns <= t:
            m = msgs.pop(0)
            tracker.on_calibration(m, m.sent_at_ns)
        tracker.on_sample(sample(t))
        if k % 5 == 0:
            reports.append(tracker.report(t))
    return reports


def true_x(t_ns: int) -> float:
    return X0 + SPEED * (t_ns - T0) * 1e-9


OWN = [calibration("lp_e_link_1", cross_ns(25.0)), calibration("lp_e_drop_1", cross_ns(341.6), seq=1)]
OTHERS = [calibration("lp_e_link_2", cross_ns(25.0) + 100_000_000, seq=2),  # beside, 0.1 s later
          calibration("lp_e_link_1", cross_ns(25.0) + 1_000_000_000, seq=3),  # behind, 1 s headway
          calibration("lp_e_drop_0", cross_ns(341.6) - 150_000_000, seq=4)]  # beside at the next row


def test_own_crossings_calibrate_and_others_do_not() -> None:
    # acquiring window 0.5 s: the follower 1 s behind does not compete for the first crossing (see the next test)
    hint = AssociationConfig(start_section_id="e_link", start_lane_id="e_link_1", acquire_window_s=0.5)
    cfg = TrackerConfig(fixes=FIXES, reckoner=PRECISE, association=hint)
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=cfg, params=LEARNED)
    reports = drive(tr, OWN + OTHERS, until_x_m=420.0)
    outcomes = {(o.loop_id, o.actuate_time_ns): o for o in tr.drain_outcomes()}
    assert len(outcomes) == 5
    for own in OWN:
        assert outcomes[(own.loop_id, own.actuate_time_ns)].decision is Decision.ACCEPTED
    for other in OTHERS:
        assert outcomes[(other.loop_id, other.actuate_time_ns)].decision is Decision.REJECTED
    assert tr.counters["calibrations_accepted"] == 2 and tr.counters["calibrations_rejected"] == 3
    assert tr.counters["fixes_applied"] == 2

    assert [r.seq for r in reports] == list(range(len(reports)))
    assert all(r.sender_id == "veh1" and r.sent_at_ns == r.t_ns for r in reports)
    before = [r for r in reports if r.t_ns < OWN[0].actuate_time_ns]
    assert before and all(r.status is PositionStatus.ACQUIRING and r.x_m is None for r in before)
    on_link = [r for r in reports if OWN[0].actuate_time_ns + 5e8 < r.t_ns and true_x(r.t_ns) < 290.0]
    assert len(on_link) > 40
    for r in on_link:
        assert r.sigma_across_m is not None
        lane_level = r.sigma_across_m < 0.5  # grows with the distance since the loop: degraded beyond
        assert r.status is (PositionStatus.TRACKING if lane_level else PositionStatus.DEGRADED)
        if true_x(r.t_ns) < 120.0:
            assert lane_level
        assert (r.section_id, r.lane_id) == ("e_link", "e_link_1")
        assert r.x_m == pytest.approx(true_x(r.t_ns), abs=0.3)
        assert r.y_m == pytest.approx(-5.25, abs=0.2)
        assert r.s_m == pytest.approx(true_x(r.t_ns) - 20.0, abs=0.3)
        assert r.distance_to_stop_line_m == pytest.approx(296.6 - true_x(r.t_ns), abs=0.3)
        assert r.lane_confidence is not None and r.lane_confidence > 0.9
        assert r.provenance is not None and r.provenance.loop_id == "lp_e_link_1"
        assert r.provenance.distance_since_m == pytest.approx(true_x(r.t_ns) - 25.0, abs=0.3)
        assert r.lat_deg is not None and 31.28 < r.lat_deg < 31.29
        assert decode_position_report(encode(r)) == r
    in_box = [r for r in reports if 300.0 < true_x(r.t_ns) < 333.0]
    assert in_box and all("in_intersection" in r.flags and r.section_id == "e_link" for r in in_box)
    last = reports[-1]
    assert (last.section_id, last.lane_id) == ("e_drop", "e_drop_1")
    assert last.provenance is not None and last.provenance.loop_id == "lp_e_drop_1"
    assert last.x_m == pytest.approx(true_x(last.t_ns), abs=0.3)


def test_a_follower_at_1_s_headway_makes_acquiring_ambiguous_by_default() -> None:
    hint = AssociationConfig(start_section_id="e_link", start_lane_id="e_link_1")  # acquiring window 2 s
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=TrackerConfig(fixes=FIXES, association=hint),
                 params=LEARNED)
    reports = drive(tr, [OWN[0], OTHERS[1]], until_x_m=80.0)
    assert [o.decision for o in tr.drain_outcomes()] == [Decision.AMBIGUOUS, Decision.AMBIGUOUS]
    assert reports[-1].status is PositionStatus.ACQUIRING


def test_acquiring_in_first_mode_waits_for_a_lone_crossing() -> None:
    cfg = TrackerConfig(fixes=FIXES, reckoner=PRECISE, association=FIRST)
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=cfg, params=LEARNED)
    drive(tr, OWN + OTHERS[:1], until_x_m=400.0)
    outcomes = tr.drain_outcomes()
    first_row = [o for o in outcomes if o.loop_id.startswith("lp_e_link")]
    assert {o.decision for o in first_row} == {Decision.AMBIGUOUS}  # two crossings at once: not the only one
    assert [o.decision for o in outcomes if o.loop_id == "lp_e_drop_1"] == [Decision.ACCEPTED]
    assert tr.counters["calibrations_ambiguous"] == 2


def test_paper_method_applies_at_arrival() -> None:
    cfg = TrackerConfig(fixes=FIXES, reckoner=PRECISE, association=FIRST)
    tr = Tracker(INDEX, PROFILE, method="paper", vehicle_id="veh1", config=cfg)
    first = tr.on_calibration(OWN[0], OWN[0].sent_at_ns)
    assert first.decision is Decision.REJECTED and first.reason == "no_state"  # decided at once, no samples yet
    tr2 = Tracker(INDEX, PROFILE, method="paper", vehicle_id="veh1", config=cfg)
    reports = drive(tr2, OWN, until_x_m=200.0)
    assert tr2.counters["calibrations_accepted"] == 1
    after = [r for r in reports if r.t_ns > OWN[0].sent_at_ns + 5e8]
    assert after and after[0].lane_id == "e_link_1"
    # the paper resets at arrival to x = v * 10 ms past the loop: ~5 ms of transmission + 10 ms of latency ahead
    assert after[0].x_m == pytest.approx(true_x(after[0].t_ns), abs=0.5)


def test_bad_duplicate_and_stale_inputs() -> None:
    cfg = TrackerConfig(fixes=FIXES, reckoner=PRECISE, association=FIRST)
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=cfg, params=LEARNED)
    reports = drive(tr, OWN[:1], until_x_m=60.0)
    assert reports[-1].status is PositionStatus.TRACKING
    dup = tr.on_calibration(OWN[0], OWN[0].sent_at_ns + 10**9)
    assert dup.decision is Decision.REJECTED and dup.reason == "duplicate"
    bad = tr.on_calibration(OWN[0].model_copy(update={"lane_id": "e_link_2", "actuate_time_ns": T0 + 9}), T0 + 10)
    assert bad.reason == "lane_mismatch"
    assert tr.counters["duplicates"] == 1 and tr.counters["bad_messages"] == 1
    t_last = reports[-1].t_ns
    assert reports[-1].speed_mps is not None and reports[-1].provenance is not None
    stale = tr.report(t_last + 1_000_000_000)
    assert stale.status is PositionStatus.DEGRADED and "can_timeout" in stale.flags
    assert stale.section_id == reports[-1].section_id and stale.lane_id is not None  # degraded: still on its section
    assert stale.speed_mps is None and stale.yaw_rate_rps is None  # the motion is not known without CAN
    lost = tr.report(t_last + 5_000_000_000)
    assert lost.status is PositionStatus.LOST
    assert lost.x_m == pytest.approx(stale.x_m, abs=1e-6)  # no extrapolation beyond stale_after_s
    # lost claims no map position: the off-map key, as protocol.keys documents; the reckoned x/y stay
    assert (lost.section_id, lost.lane_id, lost.s_m, lost.distance_to_stop_line_m, lost.lateral_offset_m,
            lost.lane_confidence) == (None,) * 6
    assert keys.position_key_for(lost) == keys.position_key(keys.OFF_MAP_SECTION, "veh1")
    assert lost.sigma_across_m is not None and lost.x_m is not None
    # the time since the calibration counts on while CAN is silent (it froze at the last sample)
    assert stale.provenance is not None and lost.provenance is not None
    assert lost.provenance.time_since_s == pytest.approx(stale.provenance.time_since_s + 4.0)
    assert lost.provenance.distance_since_m == stale.provenance.distance_since_m
    assert tr.counters["reports"] == len(reports) + 2


def test_report_with_the_callers_seq_is_the_same_report_renumbered() -> None:
    """The daemon numbers every message it sends: ``report(t, seq=s)`` equals ``report(t)`` with seq s, on the wire
    too, and the tracker's own numbering still advances."""
    cfg = TrackerConfig(fixes=FIXES, reckoner=PRECISE, association=FIRST)
    own, given = (Tracker(INDEX, PROFILE, vehicle_id="veh1", config=cfg, params=LEARNED) for _ in range(2))
    drive(own, OWN[:1], until_x_m=60.0)
    drive(given, OWN[:1], until_x_m=60.0)
    t = T0 + 13 * 10**9
    for k in range(3):  # tracking, then stale (can_timeout), then lost
        a = own.report(t + k * 2 * 10**9)
        b = given.report(t + k * 2 * 10**9, seq=10**15 + k)
        assert b.seq == 10**15 + k and a.seq != b.seq
        assert b == a.model_copy(update={"seq": b.seq})
        assert encode(b) == encode(a.model_copy(update={"seq": b.seq}))
    assert {a.status, b.status} == {PositionStatus.LOST} and a.x_m is not None
    assert given.report(t + 10**10).seq == own.report(t + 10**10).seq  # own count advanced with a given seq
