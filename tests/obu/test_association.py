"""Association gate: accept the own crossing, reject the neighbour's and the follower's, ambiguity, acquiring."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from obu.association import (
    AcquireMode,
    AssociationConfig,
    Candidate,
    Decision,
    OdometryCheck,
    decide,
    gate,
    group_window_ns,
    odometry_reason,
    odometry_scale_error,
    odometry_tolerance_m,
    odometry_width_m,
    rival_window_s,
)
from obu.association_paths import loop_paths
from obu.fixes import build_fix
from obu.profile import builtin_profile_path, load_profile
from obu.reckoning.types import ReckonedState
from protocol.calibration import CalibrationMessage
from protocol.detector import LoopActuation
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration

INDEX = RoadIndex.build(load_road_db(default_db_path()))
GEOMETRY = load_profile(builtin_profile_path("cvis_sim_car")).geometry
LEVER = GEOMETRY.wheelbase_m + GEOMETRY.front_overhang_m
T_NS = 1_700_000_000_000_000_000
CFG = AssociationConfig()


def _msg(loop_id: str, t_ns: int = T_NS, speed_mps: float | None = None) -> CalibrationMessage:
    loop = INDEX.loop(loop_id)
    act = LoopActuation(sender_id="d", seq=0, sent_at_ns=t_ns, rsu_id=loop.rsu_id, loop_id=loop_id, on_time_ns=t_ns,
                        speed_mps=speed_mps)
    return build_calibration(INDEX, act, sender_id=loop.rsu_id, seq=0, sent_at_ns=t_ns)


def _state(bumper_x: float, bumper_y: float, sigma_m: float, speed: float = 12.0) -> ReckonedState:
    """Heading east, front bumper at the given point, isotropic position sigma."""
    v = sigma_m**2
    return ReckonedState(T_NS, bumper_x - LEVER, bumper_y, 0.0, speed, 0.0, 100.0,
                         (v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, 1e-6))


def _cand(loop_id: str, st: ReckonedState | None, speed_mps: float | None = None) -> Candidate:
    msg = _msg(loop_id, speed_mps=speed_mps)
    lane = INDEX.lane(msg.lane_id)
    others = tuple((la.centre_offset_m - la.width_m / 2 - lane.centre_offset_m,
                    la.centre_offset_m + la.width_m / 2 - lane.centre_offset_m)
                   for la in INDEX.lanes_at(msg.section_id, msg.zone.start_s_m) if la.id != lane.id)
    fix = build_fix(INDEX, msg, GEOMETRY, speed_mps=12.0)
    return Candidate(msg, fix, st, lane.width_m, others)


# lp_e_link_k: entry edge at x = 25 (+0.06 m scan-delay compensation), lanes at y = -8.75, -5.25, -1.75
def test_own_crossing_is_accepted_neighbour_and_follower_rejected() -> None:
    st = _state(25.1, -5.25 + 0.2, 0.3)
    own = gate(_cand("lp_e_link_1", st), GEOMETRY, CFG, acquiring=False)
    assert own.plausible and own.strong and own.reason == "in_gate"
    assert own.innovation_along_m == pytest.approx(25.06 - 25.1, abs=0.01)
    assert own.innovation_across_m == pytest.approx(-0.2, abs=1e-9)
    assert own.lane_probability > 0.99
    beside = gate(_cand("lp_e_link_2", st), GEOMETRY, CFG, acquiring=False)
    assert not beside.plausible and beside.reason == "outside_gate"
    behind = gate(_cand("lp_e_link_1", _state(25.1 - 14.0, -5.25, 0.3)), GEOMETRY, CFG, acquiring=False)
    assert not behind.plausible and behind.reason == "outside_gate" and behind.chi2 > 100
    assert decide([own, beside]) == [(Decision.ACCEPTED, "in_gate"), (Decision.REJECTED, "outside_gate")]


def test_two_candidates_in_the_gate_are_ambiguous() -> None:
    st = _state(25.0, -3.5, 2.0)  # on the line between lanes 1 and 2, 2 m sigma: cannot tell
    a = gate(_cand("lp_e_link_1", st), GEOMETRY, CFG, acquiring=False)
    b = gate(_cand("lp_e_link_2", st), GEOMETRY, CFG, acquiring=False)
    assert a.in_gate and b.in_gate
    decisions = decide([a, b])
    assert [d for d, _ in decisions] == [Decision.AMBIGUOUS, Decision.AMBIGUOUS]
    # alone, the weakly plausible one (its lane is the likelier one) is accepted
    c = gate(_cand("lp_e_link_1", _state(25.0, -4.5, 4.0)), GEOMETRY, CFG, acquiring=False)
    assert c.plausible and not c.strong and c.reason == "in_gate_weak_lane"
    assert decide([c]) == [(Decision.ACCEPTED, "in_gate_weak_lane")]
    # two strong ones (a loop row crossed straddling two lanes with a tight gate) are ambiguous as well
    wide = AssociationConfig(min_lane_probability=0.3)
    st = _state(25.0, -3.5, 0.5)
    s1 = gate(_cand("lp_e_link_1", st), GEOMETRY, wide, acquiring=False)
    s2 = gate(_cand("lp_e_link_2", st), GEOMETRY, wide, acquiring=False)
    assert s1.strong and s2.strong
    assert decide([s1, s2]) == [(Decision.AMBIGUOUS, "several_candidates")] * 2


def test_wrong_lane_with_a_loose_gate() -> None:
    st = _state(25.0, -5.25 + 1.5, 1.0)  # near lane 1's left edge, loop in lane 0
    loose = AssociationConfig(gate_chi2=1e6)
    r = gate(_cand("lp_e_link_0", st), GEOMETRY, loose, acquiring=False)
    assert not r.plausible and r.reason == "wrong_lane"


def test_speed_checks() -> None:
    st = _state(25.0, -5.25, 0.3, speed=0.0)
    assert gate(_cand("lp_e_link_1", st), GEOMETRY, CFG, acquiring=False).reason == "not_moving"
    assert gate(_cand("lp_e_link_1", None), GEOMETRY, CFG, acquiring=False).reason == "no_state"
    st = _state(25.0, -5.25, 0.3, speed=12.0)
    assert gate(_cand("lp_e_link_1", st, speed_mps=25.0), GEOMETRY, CFG, acquiring=False).reason == "speed_mismatch"
    assert gate(_cand("lp_e_link_1", st, speed_mps=13.0), GEOMETRY, CFG, acquiring=False).plausible


def test_acquiring_rules() -> None:
    st = _state(-500.0, 40.0, 0.0)  # odometry frame: the position means nothing
    cand = _cand("lp_e_link_1", st)
    assert gate(cand, GEOMETRY, CFG, acquiring=True).reason == "no_start_hint"
    first = AssociationConfig(acquire=AcquireMode.FIRST)
    assert gate(cand, GEOMETRY, first, acquiring=True).plausible
    hint = AssociationConfig(start_section_id="e_link", start_lane_id="e_link_1")
    assert gate(cand, GEOMETRY, hint, acquiring=True).plausible
    assert gate(_cand("lp_e_link_2", st), GEOMETRY, hint, acquiring=True).reason == "not_start_lane"
    assert gate(_cand("lp_w_link_1", st), GEOMETRY, hint, acquiring=True).reason == "not_start_section"
    # two crossings at once in first mode: not the only plausible one -> ambiguous
    both = [gate(_cand(lp, st), GEOMETRY, first, acquiring=True) for lp in ("lp_e_link_1", "lp_e_link_2")]
    assert [d for d, _ in decide(both)] == [Decision.AMBIGUOUS, Decision.AMBIGUOUS]


def test_group_window_widens_with_the_along_uncertainty() -> None:
    assert group_window_ns(CFG, _state(0.0, 0.0, 0.1), GEOMETRY) == round(CFG.group_window_s * 1e9)
    # two crossings both inside the gate can be the gate's whole width apart: 2 sqrt(13.8) * 3 m / 12 m/s = 1.86 s
    wide = group_window_ns(CFG, _state(0.0, 0.0, 3.0), GEOMETRY)
    assert wide == pytest.approx(2.0 * math.sqrt(CFG.gate_chi2) * 3.0 / 12.0 * 1e9, rel=0.01)
    capped = group_window_ns(CFG, _state(0.0, 0.0, 100.0), GEOMETRY)
    assert capped == round(CFG.max_rival_window_s * 1e9)
    assert rival_window_s(CFG, _state(0.0, 0.0, 100.0), GEOMETRY) > CFG.max_rival_window_s
    assert math.isclose(group_window_ns(CFG, None, GEOMETRY), CFG.group_window_s * 1e9)


# --- heading and odometry-time signature ------------------------------------------------------------------------------

PATHS = loop_paths(INDEX, "lp_e_link_1", 2000.0)
E_LINK_TO_E_DROP_M = 316.6  # lp_e_link_k -> lp_e_drop_k entry edges: 271.6 m of e_link, I2, 5 m of e_drop


def _heading_state(bumper_x: float, bumper_y: float, heading_rad: float, sigma_m: float) -> ReckonedState:
    v = sigma_m**2
    return ReckonedState(T_NS, bumper_x - LEVER * math.cos(heading_rad), bumper_y - LEVER * math.sin(heading_rad),
                         heading_rad, 12.0, 0.0, 100.0, (v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, 1e-4))


def _odo(loop_id: str, travelled_m: float, scale_error: float = 0.03) -> OdometryCheck:
    return OdometryCheck("lp_e_link_1", travelled_m, PATHS.to(loop_id), scale_error)


def test_a_loop_of_the_opposite_direction_is_never_taken() -> None:
    # lost across the road (30 m sigma) and heading east: the westbound lp_w_link_1 is inside the position gate
    east = _heading_state(291.6, 5.25, 0.0, 30.0)
    r = gate(_cand("lp_w_link_1", east), GEOMETRY, CFG, acquiring=False)
    assert r.chi2 < CFG.gate_chi2 and not r.plausible and not r.in_gate and r.reason == "wrong_heading"
    west = _heading_state(291.6, 5.25, math.pi - 0.3, 30.0)  # 17 deg off the lane: a lane change, a turn
    assert gate(_cand("lp_w_link_1", west), GEOMETRY, CFG, acquiring=False).in_gate
    # ... unless the heading itself is unknown
    lost = ReckonedState(T_NS, 291.6 - LEVER, 5.25, 0.0, 12.0, 0.0, 100.0, (900.0, 0.0, 0.0, 0.0, 900.0, 0.0, 0.0,
                                                                          0.0, 1.0))
    assert gate(_cand("lp_w_link_1", lost), GEOMETRY, CFG, acquiring=False).reason != "wrong_heading"


def test_loop_paths_give_the_database_distance() -> None:
    for k in range(3):
        (path,) = PATHS.to(f"lp_e_drop_{k}")
        assert path.lo_m == pytest.approx(E_LINK_TO_E_DROP_M, abs=0.05) and path.hi_m == pytest.approx(path.lo_m)
        assert path.turn_rad == pytest.approx(0.0, abs=1e-6)
    assert PATHS.to("lp_e_link_2") == () and PATHS.to("lp_w_west_1") == ()  # the same row; the other direction


def test_the_odometry_signature_rejects_the_car_one_headway_ahead_or_behind() -> None:
    # 1 % scale error on the way: passes; 12.5 m (1 s at 12.5 m/s) more or less than that: a 4 % scale error
    travelled = E_LINK_TO_E_DROP_M * 1.01
    assert odometry_reason(_odo("lp_e_drop_1", travelled), CFG) is None
    assert odometry_reason(_odo("lp_e_drop_1", travelled + 12.5), CFG) == "odometry_mismatch"
    assert odometry_reason(_odo("lp_e_drop_1", E_LINK_TO_E_DROP_M * 0.99 - 12.5), CFG) == "odometry_mismatch"
    assert odometry_reason(_odo("lp_e_drop_2", travelled), CFG) is None  # a lane change on the way
    assert odometry_reason(_odo("lp_e_link_2", 3.0), CFG) == "not_downstream"  # its own row
    # the tolerance: 3 % of the distance + 1.5 m, more after a turn (the right turn into s2_out: ~pi/2)
    (turn,) = PATHS.to("lp_s2_out_0")
    assert turn.turn_rad == pytest.approx(math.pi / 2, abs=0.1)
    assert odometry_tolerance_m(CFG, turn, 0.03) == pytest.approx(0.03 * turn.hi_m + 1.5 + turn.turn_rad, rel=1e-9)


def test_the_signature_leaves_one_of_two_crossings_inside_the_position_gate() -> None:
    """Unlearned scale: ~6 m along sigma after 316 m, so the crossing of the car 1 s behind (12.5 m) is inside the
    position gate too; the odometer says which one is this vehicle's."""
    def along_6m(bumper_x: float) -> ReckonedState:  # heading east: 6 m along, 0.3 m across
        return ReckonedState(T_NS, bumper_x - LEVER, -5.25, 0.0, 12.0, 0.0, 100.0,
                             (36.0, 0.0, 0.0, 0.0, 0.09, 0.0, 0.0, 0.0, 1e-6))

    st = along_6m(341.6 + 0.06 + 1.0)
    own_msg, behind_msg = _msg("lp_e_drop_1"), _msg("lp_e_drop_1", T_NS + 1_000_000_000)
    fix = build_fix(INDEX, own_msg, GEOMETRY, speed_mps=12.0)
    lane = INDEX.lane("e_drop_1")
    behind_st = along_6m(341.6 + 0.06 + 13.5)
    plain = [gate(Candidate(own_msg, fix, st, lane.width_m), GEOMETRY, CFG, acquiring=False),
             gate(Candidate(behind_msg, replace(fix, t_ns=behind_msg.actuate_time_ns), behind_st, lane.width_m),
                  GEOMETRY, CFG, acquiring=False)]
    assert all(g.in_gate for g in plain)
    assert [d for d, _ in decide(plain)] == [Decision.AMBIGUOUS, Decision.AMBIGUOUS]
    travelled = E_LINK_TO_E_DROP_M + 1.0
    signed = [gate(Candidate(own_msg, fix, st, lane.width_m, (), _odo("lp_e_drop_1", travelled)), GEOMETRY, CFG,
                   acquiring=False),
              gate(Candidate(behind_msg, replace(fix, t_ns=behind_msg.actuate_time_ns), behind_st, lane.width_m, (),
                             _odo("lp_e_drop_1", travelled + 12.5)), GEOMETRY, CFG, acquiring=False)]
    assert decide(signed) == [(Decision.ACCEPTED, "in_gate"), (Decision.REJECTED, "odometry_mismatch")]


def test_the_scale_error_bound_follows_the_learned_scale() -> None:
    assert odometry_scale_error(CFG, 0.0) == CFG.odometry_scale_error_max  # unknown
    assert odometry_scale_error(CFG, math.nan) == CFG.odometry_scale_error_max
    assert odometry_scale_error(CFG, 0.02) == CFG.odometry_scale_error_max  # the prior: 4 sigma is 8 %, clipped
    assert odometry_scale_error(CFG, 0.002) == pytest.approx(4 * 0.002)  # learned on an earlier trip
    assert odometry_scale_error(CFG, 1e-5) == CFG.odometry_scale_error_min


def test_the_rival_window_narrows_to_the_signature() -> None:
    st = _state(0.0, 0.0, 6.0)  # 12 m/s
    gauss_s = rival_window_s(CFG, st, GEOMETRY)
    assert gauss_s == pytest.approx(2.0 * math.sqrt(CFG.gate_chi2) * 6.0 / 12.0, rel=0.01)
    check = _odo("lp_e_drop_1", 300.0)
    width = odometry_width_m(check, CFG)
    assert width == pytest.approx(2.0 * (0.03 * E_LINK_TO_E_DROP_M + 1.5), abs=0.01)
    assert rival_window_s(CFG, st, GEOMETRY, check) == pytest.approx(width / 12.0)
    assert rival_window_s(CFG, st, GEOMETRY, _odo("lp_e_link_2", 3.0)) == CFG.group_window_s  # rejected anyway
    learned = _odo("lp_e_drop_1", 300.0, scale_error=0.004)
    assert rival_window_s(CFG, st, GEOMETRY, learned) < rival_window_s(CFG, st, GEOMETRY, check)
