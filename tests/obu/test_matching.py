"""Map matching on the bundled corridor: every lane, lane boundaries (hysteresis), turns, the lane drop."""

from __future__ import annotations

import itertools
import math

import pytest

from obu.matching import MapMatcher, MatchConfig, MatchResult, front_bumper_cov, lane_band_mass
from obu.profile import builtin_profile_path, load_profile
from obu.reckoning.types import ReckonedState
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex

INDEX = RoadIndex.build(load_road_db(default_db_path()))
COV = (0.01, 0.0, 0.01)  # 0.1 m 1-sigma
DT_NS = 100_000_000


def _at(m: MapMatcher, t_ns: int, section: str, s_m: float, offset_m: float, cov=COV) -> MatchResult:
    p = INDEX.pose_at(section, s_m, offset_m)
    return m.match_point(t_ns, p.x_m, p.y_m, p.heading_rad, cov)


def test_every_lane_of_every_section_matches_without_history() -> None:
    m = MapMatcher(INDEX)
    checked = 0
    for sec in INDEX.db.sections:
        length = INDEX.section_length_m(sec.id)
        for lane in sec.lanes:
            end = length if lane.end_s_m is None else lane.end_s_m
            for f in (0.05, 0.5, 0.95):
                s = lane.start_s_m + f * (end - lane.start_s_m)
                m.reset()
                r = _at(m, 0, sec.id, s, lane.centre_offset_m)
                assert (r.section_id, r.lane_id) == (sec.id, lane.id), (sec.id, lane.id, s)
                assert r.s_m == pytest.approx(s, abs=1e-3)
                assert r.lateral_offset_m == pytest.approx(0.0, abs=1e-3)
                assert r.lane_confidence is not None and r.lane_confidence > 0.99
                assert not r.in_intersection and not r.off_map
                checked += 1
    assert checked == 3 * 38


def test_stop_line_distance_and_lateral_offset() -> None:
    m = MapMatcher(INDEX)
    r = _at(m, 0, "e_link", 250.0, -5.25 + 0.6)
    assert r.lane_id == "e_link_1"
    assert r.lateral_offset_m == pytest.approx(0.6, abs=1e-6)
    assert r.distance_to_stop_line_m == pytest.approx(276.6 - 250.0, abs=1e-6)
    assert _at(m, DT_NS, "e_drop", 20.0, -5.25).distance_to_stop_line_m is None  # no stop line there


def _lanes_along_boundary(config: MatchConfig, memory: bool = True) -> list[str]:
    """A vehicle driving on the line between e_link_0 and e_link_1 (offset -7.0) with +-3 cm wobble."""
    m = MapMatcher(INDEX, config)
    out = []
    for i in range(100):
        if not memory:
            m.reset()
        wobble = 0.03 if i % 2 else -0.03
        r = _at(m, i * DT_NS, "e_link", 20.0 + i, -7.0 + wobble, (0.09, 0.0, 0.09))
        assert r.lane_id is not None
        out.append(r.lane_id)
    return out


def test_the_lane_does_not_flicker_on_a_lane_line() -> None:
    lanes = _lanes_along_boundary(MatchConfig())
    changes = sum(a != b for a, b in itertools.pairwise(lanes))
    assert changes == 0
    # the same drive without hysteresis and without memory (every sample decides alone) flickers
    lanes = _lanes_along_boundary(MatchConfig(hysteresis=0.0), memory=False)
    assert sum(a != b for a, b in itertools.pairwise(lanes)) > 50


def test_a_lane_change_is_followed_within_a_second() -> None:
    m = MapMatcher(INDEX)
    reported = []
    for i in range(100):  # 10 s at 10 Hz, 12 m/s; lane change 1 -> 2 from t = 3 s to 7 s (crosses -3.5 at 5 s)
        t_s = i * 0.1
        f = min(max((t_s - 3.0) / 4.0, 0.0), 1.0)
        offset = -5.25 + 3.5 * (1 - math.cos(math.pi * f)) / 2
        r = _at(m, i * DT_NS, "e_link", 20.0 + 12.0 * t_s, offset)
        reported.append((t_s, r.lane_id, offset))
    switches = [t for (t, a, _), (_, b, _) in itertools.pairwise(reported) if a != b]
    assert len(switches) == 1
    assert 5.0 <= switches[0] <= 6.0
    assert reported[-1][1] == "e_link_2"


@pytest.mark.parametrize(
    ("from_lane", "turn", "to_section", "to_lane"),
    [("e_west_2", "left", "n1_out", "n1_out_1"), ("e_west_0", "right", "s1_out", "s1_out_0"),
     ("e_west_1", "straight", "e_link", "e_link_1")],
)
def test_through_an_intersection_on_the_connection_path(from_lane: str, turn: str, to_section: str,
                                                        to_lane: str) -> None:
    m = MapMatcher(INDEX)
    offset = INDEX.lane(from_lane).centre_offset_m
    t = 0
    for s in range(150, 201, 2):
        r = _at(m, t, "e_west", float(s), offset)
        t += DT_NS
        assert r.lane_id == from_lane and not r.in_intersection
    conn = next(c for c in INDEX.connections_from_lane(from_lane) if c.turn == turn)
    line = INDEX.connection_polyline(conn)
    assert line is not None
    n = 12
    for k in range(1, n):
        x, y, h = line.pose_at(line.length_m * k / n)
        r = m.match_point(t, x, y, h, COV)
        t += DT_NS
        assert r.in_intersection and r.connection is not None
        assert r.section_id == "e_west" and r.lane_id == from_lane  # reported on the approach section
        assert r.s_m == pytest.approx(200.0 + line.length_m * k / n, abs=0.05)
        assert r.distance_to_stop_line_m is not None and r.distance_to_stop_line_m < 0.0  # past the stop line
        if k >= n // 2:  # the movements have diverged by the middle of the box
            assert r.connection.turn == turn
    for s in (0.5, 3.0, 10.0):
        r = _at(m, t, to_section, s, INDEX.lane(to_lane).centre_offset_m)
        t += DT_NS
        assert (r.section_id, r.lane_id, r.in_intersection) == (to_section, to_lane, False)
        assert r.s_m == pytest.approx(s, abs=1e-3)


def test_the_lane_drop_and_the_continuation() -> None:
    m = MapMatcher(INDEX)
    t = 0
    # e_drop lane 0 ends at 150 m (taper from 100 m); the vehicle merges into lane 1 between 110 and 140 m
    for s in range(5, 181, 5):
        f = min(max((s - 110) / 30.0, 0.0), 1.0)
        offset = -8.75 + 3.5 * f
        r = _at(m, t, "e_drop", float(s), offset)
        t += DT_NS
        if s < 120:
            assert r.lane_id == "e_drop_0"
        if s >= 140:
            assert r.lane_id == "e_drop_1"
    # past the drop, a position where lane 0 was is never matched to the dropped lane
    m2 = MapMatcher(INDEX)
    r = _at(m2, 0, "e_drop", 160.0, -8.0)
    assert r.section_id == "e_drop" and r.lane_id == "e_drop_1"
    assert r.in_lane_probability < 0.5
    # e_drop continues into e_curve (a continuation: no intersection box)
    for s in (178.0, 180.0):
        r = _at(m, t, "e_drop", s, -5.25)
        t += DT_NS
    for s in (1.0, 20.0, 80.0):
        r = _at(m, t, "e_curve", s, -5.25)
        t += DT_NS
        assert (r.section_id, r.lane_id) == ("e_curve", "e_curve_0")
        assert r.lane_confidence is not None and r.lane_confidence > 0.9


def test_off_the_map_and_back() -> None:
    m = MapMatcher(INDEX)
    r = m.match_point(0, 150.0, 80.0, 0.0, COV)  # between Main Rd and nowhere
    assert r.off_map and r.section_id is None and r.lane_id is None
    r = _at(m, DT_NS, "w_link", 100.0, -1.75)
    assert (r.section_id, r.lane_id) == ("w_link", "w_link_2")


def test_wrong_direction_is_not_matched_to_the_opposite_carriageway() -> None:
    m = MapMatcher(INDEX)
    p = INDEX.pose_at("e_link", 100.0, -5.25)
    r = m.match_point(0, p.x_m, p.y_m, p.heading_rad, COV)
    assert r.section_id == "e_link"
    m.reset()
    r = m.match_point(0, p.x_m, p.y_m, p.heading_rad + math.pi, COV)  # on the eastbound lanes, facing west
    assert r.section_id != "e_link"


def test_lane_confidence_follows_the_across_sigma() -> None:
    assert lane_band_mass(0.0, 0.5, -1.75, 1.75) == pytest.approx(math.erf(3.5 / math.sqrt(2)), abs=1e-12)
    m = MapMatcher(INDEX)
    sharp = _at(m, 0, "e_link", 100.0, -5.25 + 1.0, (0.01, 0.0, 0.01))
    m.reset()
    wide = _at(m, 0, "e_link", 100.0, -5.25 + 1.0, (1.0, 0.0, 1.0))
    assert sharp.lane_confidence is not None and wide.lane_confidence is not None
    assert sharp.lane_confidence > 0.99 > wide.lane_confidence
    assert wide.sigma_across_m == pytest.approx(1.0)


def test_front_bumper_covariance_includes_the_heading_lever() -> None:
    geometry = load_profile(builtin_profile_path("cvis_sim_car")).geometry
    lever = geometry.wheelbase_m + geometry.front_overhang_m
    st = ReckonedState(0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, (0.04, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 1e-4))
    xx, xy, yy = front_bumper_cov(st, geometry)
    assert (xx, xy) == pytest.approx((0.04, 0.0))
    assert yy == pytest.approx(0.01 + lever**2 * 1e-4)


def _varied_drive() -> list[tuple[int, float, float, float, tuple[float, float, float]]]:
    """Points of a drive over the lane drop (merging), the lane gain, a lane change, through an intersection (a
    left turn), off the map and back, with the covariance widening and narrowing (evidence sigma capped or not)."""
    pts: list[tuple[int, float, float, float, tuple[float, float, float]]] = []
    t = 0

    def add(x: float, y: float, h: float, cov: tuple[float, float, float] = COV) -> None:
        nonlocal t
        pts.append((t, x, y, h, cov))
        t += DT_NS

    for s in range(5, 181, 5):  # e_drop: lane 0 merges into lane 1 before it ends at 150 m
        f = min(max((s - 110) / 30.0, 0.0), 1.0)
        p = INDEX.pose_at("e_drop", float(s), -8.75 + 3.5 * f)
        add(p.x_m, p.y_m, p.heading_rad, (0.3, 0.05, 0.2) if s % 20 == 0 else COV)
    for s in range(2, 180, 6):  # w_add: from lane 1 into the lane that opens at 30 m
        p = INDEX.pose_at("w_add", float(s), INDEX.lane("w_add_1").centre_offset_m - (2.0 if s > 40 else 0.0))
        add(p.x_m, p.y_m, p.heading_rad)
    for s in range(150, 201, 5):
        p = INDEX.pose_at("e_west", float(s), INDEX.lane("e_west_2").centre_offset_m)
        add(p.x_m, p.y_m, p.heading_rad)
    conn = next(c for c in INDEX.connections_from_lane("e_west_2") if c.turn == "left")
    line = INDEX.connection_polyline(conn)
    assert line is not None
    for k in range(1, 12):
        add(*line.pose_at(line.length_m * k / 12))
    for s_out in (0.5, 3.0, 10.0, 20.0):
        p = INDEX.pose_at("n1_out", s_out, INDEX.lane("n1_out_1").centre_offset_m)
        add(p.x_m, p.y_m, p.heading_rad)
    add(p.x_m + 500.0, p.y_m + 500.0, 0.0)  # off the map, twice at the same point, then back
    add(p.x_m + 500.0, p.y_m + 500.0, 0.0)
    add(p.x_m, p.y_m, p.heading_rad)
    return pts


def test_the_matchers_caches_never_serve_a_stale_value() -> None:
    """A matcher keeps what it derives from a section's lanes (bands, edges, neighbours) per set of lanes, and the
    index interns the sets: the same drive matched with those caches emptied before every point (on a separate
    index) gives the same results, and the lanes weighed are always those that exist at ``s``."""
    warm = MapMatcher(INDEX)
    index_cold = RoadIndex.build(INDEX.db)
    cold = MapMatcher(index_cold)
    lanes_seen = set()
    for t, x, y, h, cov in _varied_drive():
        cold._lane_sets.clear()
        cold._all_lanes.clear()
        index_cold._lane_sets.clear()
        r = warm.match_point(t, x, y, h, cov)
        assert r == cold.match_point(t, x, y, h, cov)
        if r.section_id is not None and not r.in_intersection and r.s_m is not None:
            s_c = min(max(r.s_m, 0.0), INDEX.section_length_m(r.section_id))
            ids = [k for k, _ in r.lane_probabilities]
            assert ids == [la.id for la in (INDEX.lanes_at(r.section_id, s_c) or INDEX.section(r.section_id).lanes)]
            lanes_seen.add((r.section_id, len(ids)))
    assert {("e_drop", 3), ("e_drop", 2), ("w_add", 2), ("w_add", 3)} <= lanes_seen


def test_box_grid_finds_the_boxes_containing_a_point() -> None:
    import numpy as np

    from obu.matching_search import BoxGrid

    rng = np.random.default_rng(4)
    lo = rng.uniform(-300.0, 300.0, size=(200, 2))
    boxes = np.column_stack((lo, lo + rng.uniform(0.0, 120.0, size=(200, 2))))  # xmin, ymin, xmax, ymax
    grid = BoxGrid(boxes, cell_m=50.0)
    pts = [tuple(p) for p in rng.uniform(-350.0, 450.0, size=(3000, 2)).tolist()]
    pts += [(b[0], b[1]) for b in boxes.tolist()] + [(b[2], b[3]) for b in boxes.tolist()]  # on the edges
    pts += [(math.nan, 0.0), (math.inf, 0.0)]
    for x, y in pts:
        want = [k for k, (x0, y0, x1, y1) in enumerate(boxes.tolist()) if x0 <= x <= x1 and y0 <= y <= y1]
        assert grid.containing(x, y) == want
