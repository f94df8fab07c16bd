"""RoadIndex queries on the bundled corridor (and small variants of it)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from road_db.errors import RoadDbError
from road_db.index import RoadIndex, is_green
from road_db.models import RoadDatabase

LINK_M = 276.6


def test_lookups_and_unknown_ids(corridor: RoadIndex) -> None:
    assert corridor.section("e_link").name.startswith("Main Rd eastbound")
    assert corridor.section_length_m("e_link") == pytest.approx(LINK_M)
    assert corridor.lane("e_drop_0").end_s_m == 150.0
    assert corridor.lane_section_id("n2_out_1") == "n2_out"
    assert corridor.loop("lp_e_link_0").rsu_id == "rsu_I1"
    assert corridor.rsu("rsu_I2").position == (316.6, 0.0)
    with pytest.raises(LookupError, match="unknown section 'nope'"):
        corridor.section("nope")
    for query in (corridor.lane, corridor.loop, corridor.rsu, corridor.lane_section_id):
        with pytest.raises(LookupError, match="unknown"):
            query("nope")


def test_index_is_immutable(corridor: RoadIndex) -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        corridor.db = corridor.db  # type: ignore[misc]
    with pytest.raises(TypeError):
        corridor._sections["x"] = None  # type: ignore[index]


def test_pose_at_known_points(corridor: RoadIndex) -> None:
    p = corridor.pose_at("e_link", 100.0, -5.25)  # lane 1 centre, 100 m after I1's box
    assert (p.x_m, p.y_m, p.heading_rad) == pytest.approx((120.0, -5.25, 0.0))
    p = corridor.pose_at("w_link", 100.0, -5.25)
    assert (p.x_m, p.y_m) == pytest.approx((196.6, 5.25))
    assert abs(p.heading_rad) == pytest.approx(math.pi)
    p = corridor.pose_at("n1_in", 0.0)
    assert (p.x_m, p.y_m, p.heading_rad) == pytest.approx((0.0, 120.0, -math.pi / 2))
    end = corridor.pose_at("e_curve", corridor.section_length_m("e_curve"))
    # the last segment's direction: 35 degrees less half of the 1.5 m chord's turn (0.003 rad)
    assert end.heading_rad == pytest.approx(math.radians(35) - 0.75 / 250, abs=1e-4)


def test_curvature_of_the_curve(corridor: RoadIndex) -> None:
    for s in (10.0, 76.0, 140.0):
        assert corridor.curvature_at("e_curve", s) == pytest.approx(1 / 250, rel=1e-3)
        assert corridor.curvature_at("w_curve", s) == pytest.approx(-1 / 250, rel=1e-3)
    assert corridor.curvature_at("e_link", 100.0) == 0.0


def test_round_trip_on_every_lane(corridor: RoadIndex) -> None:
    rng = np.random.default_rng(20120315)
    n = 0
    for sid in corridor.section_ids:
        length = corridor.section_length_m(sid)
        for lane in corridor.section(sid).lanes:
            end = length if lane.end_s_m is None else lane.end_s_m
            for _ in range(25):
                s = float(rng.uniform(lane.start_s_m + 0.01, end - 0.01))
                off = lane.centre_offset_m + float(rng.uniform(-0.45, 0.45)) * lane.width_m
                pose = corridor.pose_at(sid, s, off)
                proj = corridor.project(pose.x_m, pose.y_m, pose.heading_rad)
                assert proj is not None
                assert (proj.section_id, proj.lane_id) == (sid, lane.id)
                assert proj.s_m == pytest.approx(s, abs=1e-6)
                assert proj.offset_m == pytest.approx(off, abs=1e-6)
                assert proj.distance_m == pytest.approx(abs(off), abs=1e-6)
                n += 1
    assert n == 25 * 38


def test_project_many_matches_pose_at(corridor: RoadIndex) -> None:
    s = np.linspace(-3.0, corridor.section_length_m("e_curve") + 3.0, 500)
    xy = np.array([(p.x_m, p.y_m) for p in (corridor.pose_at("e_curve", float(v), -3.0) for v in s)])
    s_back, off_back = corridor.project_many(xy, "e_curve")
    assert np.max(np.abs(s_back - s)) < 1e-6
    assert np.max(np.abs(off_back + 3.0)) < 1e-6


def test_heading_separates_the_two_directions(corridor: RoadIndex) -> None:
    # on the median both directions' lanes touch: heading decides
    east = corridor.project(150.0, 0.0, heading_rad=0.05)
    west = corridor.project(150.0, 0.0, heading_rad=math.pi - 0.05)
    assert east is not None and west is not None
    assert (east.section_id, east.lane_id) == ("e_link", "e_link_2")
    assert (west.section_id, west.lane_id) == ("w_link", "w_link_2")
    # inside a lane band the lane wins even without a heading
    proj = corridor.project(150.0, 6.0)
    assert proj is not None and (proj.section_id, proj.lane_id) == ("w_link", "w_link_1")


def test_project_special_cases(corridor: RoadIndex) -> None:
    assert corridor.project(150.0, 400.0) is None  # far from every road
    inside_box = corridor.project(0.0, -5.0, heading_rad=0.0)
    assert inside_box is not None and inside_box.lane_id is None  # in the intersection: no lane
    restricted = corridor.project(150.0, -5.0, section_ids=["w_link"])
    assert restricted is not None and restricted.section_id == "w_link" and restricted.lane_id is None
    assert restricted.offset_m == pytest.approx(5.0)
    with pytest.raises(LookupError):
        corridor.project(0.0, 0.0, section_ids=["nope"])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_project_of_a_point_that_is_not_finite_is_nowhere(corridor: RoadIndex, bad: float) -> None:
    assert corridor.project(bad, -5.0) is None
    assert corridor.project(150.0, bad, heading_rad=0.0) is None
    assert corridor.project(bad, bad, section_ids=["w_link"]) is None
    on_road = corridor.project(150.0, -5.0, section_ids=["w_link"])
    assert corridor.project(150.0, -5.0, heading_rad=bad, section_ids=["w_link"]) == on_road  # no heading


def test_lane_at_each_lane_and_off_road(corridor: RoadIndex) -> None:
    for sid in corridor.section_ids:
        length = corridor.section_length_m(sid)
        for lane in corridor.section(sid).lanes:
            end = length if lane.end_s_m is None else lane.end_s_m
            s = (lane.start_s_m + end) / 2
            found = corridor.lane_at(sid, s, lane.centre_offset_m)
            assert found is not None and found.id == lane.id
    assert corridor.lane_at("e_link", 100.0, 0.5) is None  # left of the reference line: the other direction
    assert corridor.lane_at("e_link", 100.0, -10.6) is None  # beyond the right edge
    assert corridor.lane_at("e_link", 280.0, -5.0) is None  # past the section's end
    assert corridor.lane_at("e_link", 100.0, -3.5).id == "e_link_1"  # type: ignore[union-attr]  # shared edge


def test_lane_drop_and_lane_gain(corridor: RoadIndex) -> None:
    assert [la.id for la in corridor.lanes_at("e_drop", 149.0)] == ["e_drop_0", "e_drop_1", "e_drop_2"]
    assert [la.id for la in corridor.lanes_at("e_drop", 151.0)] == ["e_drop_1", "e_drop_2"]
    assert corridor.lane_at("e_drop", 160.0, -8.75) is None
    proj = corridor.project(336.6 + 160.0, -8.75, heading_rad=0.0)
    assert proj is not None and proj.section_id == "e_drop" and proj.lane_id is None
    assert corridor.connections_from_lane("e_drop_0") == []
    assert [c.to_lane for c in corridor.connections_from_lane("e_drop_1")] == ["e_curve_0"]
    assert [la.index for la in corridor.lanes_at("w_add", 10.0)] == [1, 2]
    assert [la.index for la in corridor.lanes_at("w_add", 40.0)] == [0, 1, 2]


def test_distance_to_stop_line(corridor: RoadIndex) -> None:
    assert corridor.distance_to_stop_line_m("e_link", 100.0) == pytest.approx(176.6)
    assert corridor.distance_to_stop_line_m("e_link", 280.0) == pytest.approx(-3.4)
    assert corridor.distance_to_stop_line_m("n2_in", 0.0) == pytest.approx(100.0)
    assert corridor.distance_to_stop_line_m("e_drop", 10.0) is None


def test_connections(corridor: RoadIndex) -> None:
    succ = corridor.successors("e_link")
    assert sorted((c.to_lane, c.turn) for c in succ) == [
        ("e_drop_0", "straight"), ("e_drop_1", "straight"), ("e_drop_2", "straight"), ("n2_out_1", "left"),
        ("s2_out_0", "right")]
    straight, left, right = succ[0], succ[3], succ[4]
    assert corridor.connection_length_m(straight) == pytest.approx(40.0)
    assert corridor.connection_length_m(left) == pytest.approx(3.5 + 20 * math.pi / 2, abs=0.01)
    assert corridor.connection_length_m(right) == pytest.approx(3.5 + 11.25 * math.pi / 2, abs=0.01)
    assert corridor.intersection_of(left).id == "I2"
    plan = corridor.intersection("I2").signal_plan
    assert plan is not None and left.signal_group == "main_left"
    assert is_green(plan, "main", 22.0) and not is_green(plan, "main", 22.0 + 36.0)
    assert is_green(plan, "cross", 22.0 + 60.0 + 80.0 * 3)
    with pytest.raises(LookupError):
        is_green(plan, "nope", 0.0)


def test_downstream_loops_hand_computed(corridor: RoadIndex) -> None:
    down = corridor.downstream_loops("lp_e_link_0")
    rest = LINK_M - 5.0  # from the loop's entry edge to the end of e_link
    expected = {
        "lp_s2_out_0": rest + 3.5 + 11.25 * math.pi / 2 + 5.0,  # right turn into 2nd Ave southbound
        "lp_s2_out_1": rest + 3.5 + 11.25 * math.pi / 2 + 5.0,
        "lp_n2_out_0": rest + 3.5 + 20.0 * math.pi / 2 + 5.0,  # left turn
        "lp_n2_out_1": rest + 3.5 + 20.0 * math.pi / 2 + 5.0,
        "lp_e_drop_0": rest + 40.0 + 5.0,  # straight on: 316.6 m
        "lp_e_drop_1": rest + 40.0 + 5.0,
        "lp_e_drop_2": rest + 40.0 + 5.0,
    }
    assert {d.loop_id for d in down} == set(expected)
    for d in down:
        assert d.distance_m == pytest.approx(expected[d.loop_id], abs=0.01)
        assert d.section_id == corridor.loop(d.loop_id).section_id
        assert d.lane_id == corridor.loop(d.loop_id).lane_id
    assert [d.distance_m for d in down] == sorted(d.distance_m for d in down)
    assert down[-1].distance_m == pytest.approx(316.6)
    # the westbound link leads back to I1's exits; the corridor's outer ends have no further loops
    assert {d.section_id for d in corridor.downstream_loops("lp_w_link_1")} == {"w_west", "n1_out", "s1_out"}
    assert corridor.downstream_loops("lp_w_west_0") == []
    assert corridor.downstream_loops("lp_e_drop_2") == []


def _with_extra_loops(data: dict[str, Any], loops: list[dict[str, Any]]) -> RoadIndex:
    data["loops"].extend(loops)
    rsu = next(r for r in data["rsus"] if r["id"] == "rsu_I1")
    rsu["loop_ids"].extend(lp["id"] for lp in loops)
    return RoadIndex.build(RoadDatabase.model_validate(data))


def test_downstream_loops_on_the_same_section_and_through_a_continuation(corridor_data: dict[str, Any]) -> None:
    index = _with_extra_loops(corridor_data, [
        {"id": "mid_e_link_0", "section_id": "e_link", "lane_id": "e_link_0", "s_m": 150.0, "rsu_id": "rsu_I1"},
        {"id": "mid_e_link_2", "section_id": "e_link", "lane_id": "e_link_2", "s_m": 160.0, "rsu_id": "rsu_I1"},
        {"id": "late_e_link_2", "section_id": "e_link", "lane_id": "e_link_2", "s_m": 200.0, "rsu_id": "rsu_I1"},
        {"id": "curve_1", "section_id": "e_curve", "lane_id": "e_curve_1", "s_m": 20.0, "rsu_id": "rsu_I1"},
    ])
    # the next row on e_link: the first loop of each lane after the source, whatever the source's lane
    down = index.downstream_loops("lp_e_link_1")
    assert [(d.loop_id, round(d.distance_m, 6)) for d in down] == [("mid_e_link_0", 145.0), ("mid_e_link_2", 155.0)]
    # from the lane 2 mid-block loop, lane 0 has no loop further down: lane 2's next one
    assert [d.loop_id for d in index.downstream_loops("mid_e_link_2")] == ["late_e_link_2"]
    # e_drop -> (continuation, empty path) -> e_curve
    down = index.downstream_loops("lp_e_drop_1")
    assert [(d.loop_id, d.distance_m) for d in down] == [("curve_1", pytest.approx(175.0 + 20.0))]
    assert index.downstream_loops("lp_e_drop_1", max_depth=0) == []


def test_build_refuses_structural_problems(corridor_data: dict[str, Any]) -> None:
    corridor_data["loops"][0]["section_id"] = "nope"
    with pytest.raises(RoadDbError, match="dangling-id"):
        RoadIndex.build(RoadDatabase.model_validate(corridor_data))


def test_geodetic(corridor: RoadIndex) -> None:
    lat, lon = corridor.to_geodetic(0.0, 0.0)  # type: ignore[misc]
    assert (lat, lon) == pytest.approx((31.2856, 121.2147))


def test_lane_set_at_is_lanes_at_interned(corridor: RoadIndex) -> None:
    """lane_set_at is lanes_at as a tuple, the same object for the same lanes and another where the set changes
    (the lane drop of e_drop at 150 m, the lane gain of w_add at 30 m), also just inside / outside the tolerances."""
    from road_db.index import S_TOL_M

    for sid in corridor.section_ids:
        length = corridor.section_length_m(sid)
        marks = [-1.0, -2 * S_TOL_M, -S_TOL_M, 0.0, length, length + S_TOL_M, length + 2 * S_TOL_M, length + 1.0]
        for la in corridor.section(sid).lanes:
            for edge in (la.start_s_m, la.end_s_m if la.end_s_m is not None else length):
                marks += [edge - 2 * S_TOL_M, edge - S_TOL_M, edge, edge + S_TOL_M, edge + 2 * S_TOL_M]
        marks += [length * k / 50 for k in range(51)]
        by_ids: dict[tuple[str, ...], tuple[object, ...]] = {}
        for s in marks:
            got = corridor.lane_set_at(sid, s)
            assert list(got) == corridor.lanes_at(sid, s), (sid, s)
            key = tuple(la.id for la in got)
            assert by_ids.setdefault(key, got) is got  # interned: one object per set of lanes
    assert [la.id for la in corridor.lane_set_at("e_drop", 149.0)] == ["e_drop_0", "e_drop_1", "e_drop_2"]
    assert [la.id for la in corridor.lane_set_at("e_drop", 151.0)] == ["e_drop_1", "e_drop_2"]
    assert [la.id for la in corridor.lane_set_at("w_add", 29.0)] == ["w_add_1", "w_add_2"]


@pytest.mark.parametrize("which", ["corridor", "ring"])
def test_pruned_best_section_is_the_exhaustive_one(corridor: RoadIndex, which: str) -> None:
    """Projector.best skips the sections that cannot win by a lower bound of their cost: the same winner (same object,
    same floats) as scoring every section, on the grid cells' candidates and on all segments, with and without
    heading."""
    from pathlib import Path

    from road_db import default_db_path
    from road_db.formats.json import load_road_db

    index = corridor if which == "corridor" else RoadIndex.build(
        load_road_db(Path(default_db_path()).with_name("ring.json")))
    rng = np.random.default_rng(3)
    proj = index._projector
    a = proj.seg_a
    lo, hi = a.min(axis=0) - 50.0, a.max(axis=0) + 50.0
    every = np.arange(len(a))
    compared = 0
    for i in range(3000):
        if i % 2:
            x, y = (a[rng.integers(len(a))] + rng.normal(0.0, 12.0, size=2)).tolist()
        else:
            x, y = rng.uniform(lo, hi).tolist()
        heading = None if i % 3 == 0 else float(rng.uniform(-math.pi, math.pi))
        cell = (math.floor((x - proj.grid_origin[0]) / 20.0), math.floor((y - proj.grid_origin[1]) / 20.0))
        for idx in (every, proj.grid.get(cell)):
            if idx is None:
                continue
            fast, ref = proj.best(x, y, heading, idx), proj.best_exhaustive(x, y, heading, idx)
            assert fast is not None and ref is not None
            assert fast[2] is ref[2] and repr((fast[0], fast[1], fast[3])) == repr((ref[0], ref[1], ref[3]))
            compared += 1
    assert compared > 3000


def _long_section(sid: str, end: float) -> dict[str, Any]:
    lane = {"id": f"{sid}_0", "index": 0, "width_m": 3.5, "centre_offset_m": -1.75}
    return {"id": sid, "name": "", "centreline": [[1000.0, -1000.0], [1000.0 + end, -1000.0 - end]], "lanes": [lane]}


@pytest.mark.parametrize(("end", "gridded"), [(300_000.0, True), (7e7, False)])
def test_a_very_long_diagonal_segment_does_not_explode_the_grid(corridor_data: dict[str, Any], end: float,
                                                                gridded: bool) -> None:
    """A 300 km diagonal segment is gridded along its corridor only (not its 300 x 300 km box: 2e8 cells);
    one of 1e5 km is not gridded at all but checked for every point. Projections near it and near the corridor's
    sections are still right."""
    before = RoadIndex.build(RoadDatabase.model_validate(corridor_data))._projector
    corridor_data["sections"].append(_long_section("long", end))
    proj = RoadIndex.build(RoadDatabase.model_validate(corridor_data))._projector
    (g,) = range(*proj.seg_range["long"])
    entries = sum(len(idx) for idx in proj.grid.values())
    entries_before = sum(len(idx) for idx in before.grid.values())
    assert entries - entries_before < 200_000
    assert (g in proj.grid_always.tolist()) is not gridded and len(proj.grid_always) == (0 if gridded else 1)
    # points near the long section, far from everything else: left of it at s = d * sqrt 2, 1.75 m to the right
    for d in (50.0, 12_345.6, 150_000.0, end - 10.0):
        x, y = 1000.0 + d - 1.2374, -1000.0 - d - 1.2374  # 1.75 m to the right of the heading (1, -1) / sqrt 2
        p = proj.project(x, y, None, 10.0)
        assert p is not None and p.section_id == "long" and p.lane_id == "long_0"
        assert p.s_m == pytest.approx(d * math.sqrt(2.0), abs=1e-3 * max(1.0, d / 1e5))
        assert p.offset_m == pytest.approx(-1.75, abs=1e-3)
    # the corridor's own sections project as before
    rng = np.random.default_rng(5)
    a = before.seg_a
    for _ in range(300):
        x, y = (a[rng.integers(len(a))] + rng.normal(0.0, 8.0, size=2)).tolist()
        assert proj.project(x, y, None, 10.0) == before.project(x, y, None, 10.0)


def test_corridor_cells_cover_the_segments_capsule() -> None:
    """Every point within r of a long segment falls in one of its corridor cells."""
    from road_db.projection import _GRID_CELL_M, _corridor_cells

    rng = np.random.default_rng(11)
    for _ in range(20):
        a, b = rng.uniform(-3000.0, 3000.0, size=2), rng.uniform(-3000.0, 3000.0, size=2)
        r = float(rng.uniform(5.0, 30.0))
        origin = (-4000.0, -4000.0)
        cells = _corridor_cells(a, b, r, origin, 1 << 20)
        assert cells is not None
        have = set(cells)
        t = rng.uniform(0.0, 1.0, size=2000)
        ang = rng.uniform(0.0, 2.0 * math.pi, size=2000)
        rad = r * np.sqrt(rng.uniform(0.0, 1.0, size=2000))
        pts = a + t[:, None] * (b - a) + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        for x, y in pts.tolist():
            assert (math.floor((x - origin[0]) / _GRID_CELL_M), math.floor((y - origin[1]) / _GRID_CELL_M)) in have
        assert len(have) < 4.0 * (float(np.hypot(*(b - a))) / _GRID_CELL_M + 2) * (1 + 2 * r / _GRID_CELL_M)
