"""Could a calibration stream be one vehicle's alone? The physical bounds of :mod:`obu.acquisition_check`."""

from __future__ import annotations

import math

from obu.acquisition_check import OneVehicleBounds, other_vehicles_evidence
from protocol.calibration import CalibrationMessage
from protocol.detector import LoopActuation
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration

INDEX = RoadIndex.build(load_road_db(default_db_path()))
T_NS = 1_700_000_000_000_000_000
S = 1_000_000_000


def _msg(loop_id: str, t_ns: int) -> CalibrationMessage:
    loop = INDEX.loop(loop_id)
    act = LoopActuation(sender_id="d", seq=0, sent_at_ns=t_ns, rsu_id=loop.rsu_id, loop_id=loop_id, on_time_ns=t_ns)
    return build_calibration(INDEX, act, sender_id=loop.rsu_id, seq=0, sent_at_ns=t_ns)


def _distance_m(a: str, b: str) -> float:
    pa, pb = (INDEX.pose_at(INDEX.loop(x).section_id, INDEX.loop(x).s_m) for x in (a, b))
    return math.hypot(pb.x_m - pa.x_m, pb.y_m - pa.y_m)


def test_one_cars_crossings_at_driving_speed_are_not_evidence() -> None:
    d_m = _distance_m("lp_e_link_0", "lp_e_drop_0")
    dt_ns = round(d_m / 14.0 * S)  # 50 km/h between the two rows
    msgs = [_msg("lp_e_link_0", T_NS), _msg("lp_e_drop_0", T_NS + dt_ns)]
    assert other_vehicles_evidence(msgs, INDEX) is None
    assert other_vehicles_evidence(msgs + msgs, INDEX) is None  # a re-sent message is the same crossing


def test_adjacent_lanes_at_once_are_one_car_straddling_the_line() -> None:
    assert other_vehicles_evidence([_msg("lp_e_link_0", T_NS), _msg("lp_e_link_1", T_NS + S // 10)], INDEX) is None


def test_two_rows_too_far_apart_for_the_time_between_them() -> None:
    d_m = _distance_m("lp_e_link_0", "lp_e_drop_0")
    dt_ns = round(d_m / 100.0 * S)  # 360 km/h
    text = other_vehicles_evidence([_msg("lp_e_drop_0", T_NS + dt_ns), _msg("lp_e_link_0", T_NS)], INDEX)
    assert text is not None and "lp_e_link_0 and lp_e_drop_0" in text and f"{d_m:.0f} m apart" in text


def test_one_loop_twice_within_the_recross_time_is_a_platoon() -> None:
    msgs = [_msg("lp_e_link_0", T_NS), _msg("lp_e_link_0", T_NS + 2 * S)]
    text = other_vehicles_evidence(msgs, INDEX)
    assert text is not None and "lp_e_link_0 was actuated twice 2.00 s apart" in text
    assert other_vehicles_evidence(msgs, INDEX, OneVehicleBounds(min_recross_s=1.5)) is None


def test_a_loop_actuated_again_just_after_it_was_left_may_be_one_vehicle() -> None:
    """A detector's bounce (20 ms) or a trailer (0.4 s after the tractor left the loop) is not a second car; the
    same re-actuation seconds after the first car left is."""
    off = T_NS + S // 2  # the first occupancy: 0.5 s
    for gap_ns in (20_000_000, 400_000_000, 1_900_000_000):
        msgs = [_msg("lp_e_link_0", T_NS).model_copy(update={"off_time_ns": off}), _msg("lp_e_link_0", off + gap_ns)]
        assert other_vehicles_evidence(msgs, INDEX) is None, gap_ns
    msgs = [_msg("lp_e_link_0", T_NS).model_copy(update={"off_time_ns": off}), _msg("lp_e_link_0", off + 2 * S)]
    text = other_vehicles_evidence(msgs, INDEX)
    assert text is not None and "actuated twice 2.50 s apart" in text
    # without an off time the gap counts from the actuation: 1.9 s is not proof, 2 s is (the test above)
    assert other_vehicles_evidence([_msg("lp_e_link_0", T_NS), _msg("lp_e_link_0", T_NS + 19 * S // 10)], INDEX) is None


def test_a_far_pair_that_is_not_consecutive_is_found_through_its_neighbours() -> None:
    """A car straddling two lanes between the two far crossings does not hide them."""
    d_m = _distance_m("lp_e_link_0", "lp_e_drop_0")
    dt_ns = round(d_m / 100.0 * S)
    msgs = [_msg("lp_e_link_0", T_NS), _msg("lp_e_link_1", T_NS + 1), _msg("lp_e_drop_0", T_NS + dt_ns)]
    assert other_vehicles_evidence(msgs, INDEX) is not None
