"""The tracker's association over a synthetic drive with a tyre scale error: rival windows and the odometry-time
signature (obu.association_queue).

The car drives east at a true 12 m/s in the centre of lane 1 of Main Rd (y = -5.25 m), its wheel speeds reading 3 %
high (a car on its first trip: the scale is unlearned, 2 % prior sigma). Its own crossings: lp_e_link_1 (front
bumper at x = 25 m) and lp_e_drop_1 (x = 341.6 m, 316.6 m later). By then the reckoned position is 9.5 m ahead of
the true one and its along sigma ~6 m: the crossing of a car 28 m (2.3 s) ahead in the same lane is inside the
position gate (18.5 m off), and further from this car's own crossing in time than the gate reaches on one side.
"""

from __future__ import annotations

from obu.association import AssociationConfig, Decision
from obu.fixes import FixConfig
from obu.profile import builtin_profile_path, load_profile
from obu.reckoning.types import ReckonerConfig
from obu.sample import MotionSample
from obu.tracker import CalibrationOutcome, Tracker, TrackerConfig
from protocol.calibration import CalibrationMessage
from protocol.detector import LoopActuation
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration

INDEX = RoadIndex.build(load_road_db(default_db_path()))
PROFILE = load_profile(builtin_profile_path("cvis_sim_car"))
T0 = 1_700_000_000_000_000_000
SPEED = 12.0
WHEEL_FACTOR = 1.03  # the wheel speeds read 3 % high
X0 = -100.0
SAMPLE_NS = 20_000_000
HINT = AssociationConfig(start_section_id="e_link", start_lane_id="e_link_1", acquire_window_s=0.5)
CFG = TrackerConfig(fixes=FixConfig(heading_sigma_rad=0.002), reckoner=ReckonerConfig(curvature_noise_pm=1e-5),
                    association=HINT)
AHEAD_M = 28.0


def cross_ns(x_m: float) -> int:
    return T0 + round(((x_m - X0) / SPEED + 0.005) * 1e9)


def calibration(loop_id: str, on_ns: int, seq: int) -> CalibrationMessage:
    loop = INDEX.loop(loop_id)
    act = LoopActuation(sender_id="det", seq=seq, sent_at_ns=on_ns, rsu_id=loop.rsu_id, loop_id=loop_id,
                        on_time_ns=on_ns)
    return build_calibration(INDEX, act, sender_id=loop.rsu_id, seq=seq, sent_at_ns=on_ns + 5_000_000)


def drive(tracker: Tracker, msgs: list[CalibrationMessage], until_x_m: float) -> list[CalibrationOutcome]:
    msgs = sorted(msgs, key=lambda m: m.sent_at_ns)
    v = SPEED * WHEEL_FACTOR
    n = round((until_x_m - X0) / SPEED * 1e9 / SAMPLE_NS)
    for k in range(n + 1):
        t = T0 + k * SAMPLE_NS
        while msgs and msgs[0].sent_at_ns <= t:
            m = msgs.pop(0)
            tracker.on_calibration(m, m.sent_at_ns)
        tracker.on_sample(MotionSample(t_ns=t, wheel_speed_fl_mps=v, wheel_speed_fr_mps=v, wheel_speed_rl_mps=v,
                                       wheel_speed_rr_mps=v, vehicle_speed_mps=v, steering_wheel_angle_rad=0.0,
                                       yaw_rate_rps=0.0))
        if k % 5 == 0:
            tracker.report(t)
    return tracker.drain_outcomes()


OWN = [calibration("lp_e_link_1", cross_ns(25.0), 0), calibration("lp_e_drop_1", cross_ns(341.6), 1)]
AHEAD = calibration("lp_e_drop_1", cross_ns(341.6 - AHEAD_M), 2)  # the car 28 m ahead, 2.3 s earlier


def _by_time(outcomes: list[CalibrationOutcome]) -> dict[int, CalibrationOutcome]:
    return {o.actuate_time_ns: o for o in outcomes}


def test_the_crossing_of_the_car_ahead_waits_for_this_cars_own_and_is_not_taken() -> None:
    """Without the signature both crossings are inside the position gate: ambiguous, never the car ahead's. (With
    a rival window of the gate's one-sided reach, 1.9 s, the car ahead's crossing was decided before this car's
    own arrived and accepted.)"""
    cfg = CFG.model_copy(update={"association": HINT.model_copy(update={"odometry_check": False})})
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=cfg)
    got = _by_time(drive(tr, [*OWN, AHEAD], until_x_m=420.0))
    assert got[OWN[0].actuate_time_ns].decision is Decision.ACCEPTED
    ahead, own = got[AHEAD.actuate_time_ns], got[OWN[1].actuate_time_ns]
    assert ahead.gate is not None and ahead.gate.in_gate and own.gate is not None and own.gate.in_gate
    assert ahead.decision is Decision.AMBIGUOUS and own.decision is Decision.AMBIGUOUS


def test_the_odometry_signature_takes_the_own_crossing_and_rejects_the_car_aheads() -> None:
    """The odometer says 326 m since lp_e_link_1 at this car's crossing (3 % over 316.6 m: within the 3 % + 1.5 m
    bound), 297 m at the car ahead's (6 %): the position gate cannot tell them apart, the odometer can."""
    tr = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=CFG)
    got = _by_time(drive(tr, [*OWN, AHEAD], until_x_m=420.0))
    ahead, own = got[AHEAD.actuate_time_ns], got[OWN[1].actuate_time_ns]
    assert ahead.decision is Decision.REJECTED and ahead.reason == "odometry_mismatch"
    assert ahead.gate is not None and ahead.gate.chi2 < CFG.association.gate_chi2  # inside the position gate
    assert own.decision is Decision.ACCEPTED
    assert tr.counters["rejected.odometry_mismatch"] == 1 and tr.counters["fixes_applied"] == 2
    # and a later crossing of lp_e_link_1's own row (a car behind, 3 s after this one) is not downstream of it
    tr2 = Tracker(INDEX, PROFILE, vehicle_id="veh1", config=CFG.model_copy(update={"association": HINT.model_copy(
        update={"gate_chi2": 1e6})}))
    behind = calibration("lp_e_link_2", OWN[0].actuate_time_ns + 3_000_000_000, 3)
    got2 = _by_time(drive(tr2, [OWN[0], behind], until_x_m=100.0))
    assert got2[behind.actuate_time_ns].reason == "not_downstream"
