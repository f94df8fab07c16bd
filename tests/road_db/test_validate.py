"""validate(): the bundled database is clean; each kind of broken database yields its specific problem code."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import pytest

from road_db.models import RoadDatabase
from road_db.validate import CODES, STRUCTURAL_CODES, Problem, validate

Data = dict[str, Any]


def test_bundled_database_has_no_problems(corridor_db: RoadDatabase) -> None:
    assert validate(corridor_db) == []


def _section(data: Data, sid: str) -> Data:
    return next(s for s in data["sections"] if s["id"] == sid)


def _loop(data: Data, loop_id: str) -> Data:
    return next(lp for lp in data["loops"] if lp["id"] == loop_id)


def _conn(data: Data, inter: str, from_lane: str, to_lane: str) -> Data:
    i = next(x for x in data["intersections"] if x["id"] == inter)
    return next(c for c in i["connections"] if c["from_lane"] == from_lane and c["to_lane"] == to_lane)


def _add_loop(data: Data, loop: Data) -> None:
    data["loops"].append(loop)
    next(r for r in data["rsus"] if r["id"] == loop["rsu_id"])["loop_ids"].append(loop["id"])


def _dup_loop(d: Data) -> None:
    d["loops"].append(copy.deepcopy(d["loops"][0]))


def _dup_lane(d: Data) -> None:
    _section(d, "w_link")["lanes"][0]["id"] = "e_link_0"


def _reserved_section_id(d: Data) -> None:
    _section(d, "s1_in")["id"] = "~"  # the off-map key chunk (its loops and connections dangle too)


def _dangling_rsu(d: Data) -> None:
    _loop(d, "lp_e_link_1")["rsu_id"] = "rsu_nowhere"


def _dangling_conn(d: Data) -> None:
    _conn(d, "I1", "e_west_1", "e_link_1")["to_lane"] = "e_link_9"


def _dangling_rsu_loop(d: Data) -> None:
    d["rsus"][0]["loop_ids"].append("lp_ghost")


def _degenerate(d: Data) -> None:
    _section(d, "s1_in")["centreline"] = [[5.0, 5.0], [5.0, 5.0]]


def _zero_segment(d: Data) -> None:
    sec = _section(d, "e_curve")
    sec["centreline"].insert(10, list(sec["centreline"][10]))


def _self_intersecting(d: Data) -> None:
    _section(d, "e_link")["centreline"] = [[20.0, 0.0], [296.6, 0.0], [150.0, 20.0], [150.0, -20.0]]


def _narrow(d: Data) -> None:
    _section(d, "e_link")["lanes"][1]["width_m"] = 1.8


def _dup_index(d: Data) -> None:
    _section(d, "e_link")["lanes"][1]["index"] = 0


def _index_order(d: Data) -> None:
    lanes = _section(d, "w_west")["lanes"]
    lanes[0]["index"], lanes[2]["index"] = 2, 0


def _lane_range(d: Data) -> None:
    _section(d, "e_drop")["lanes"][0]["end_s_m"] = 190.0


def _lanes_overlap(d: Data) -> None:
    _section(d, "e_link")["lanes"][1]["centre_offset_m"] = -6.5


def _stop_line(d: Data) -> None:
    _section(d, "e_link")["stop_line_s_m"] = 290.0


def _loop_lane_elsewhere(d: Data) -> None:
    _loop(d, "lp_e_link_0")["lane_id"] = "w_link_0"


def _loop_beyond(d: Data) -> None:
    _loop(d, "lp_e_link_0")["s_m"] = 275.5


def _loop_outside_lane(d: Data) -> None:
    _loop(d, "lp_e_drop_0")["s_m"] = 160.0


def _loops_overlap(d: Data) -> None:
    _add_loop(d, {"id": "lp_extra", "section_id": "e_link", "lane_id": "e_link_0", "s_m": 6.0, "rsu_id": "rsu_I1"})


def _rsu_mismatch(d: Data) -> None:
    d["rsus"][0]["loop_ids"].remove("lp_e_link_2")


def _conn_lane_elsewhere(d: Data) -> None:
    _conn(d, "I1", "e_west_1", "e_link_1")["from_lane"] = "w_link_1"


def _conn_from_dropped_lane(d: Data) -> None:
    _conn(d, "C_east", "e_drop_1", "e_curve_0")["from_lane"] = "e_drop_0"


def _conn_geometry(d: Data) -> None:
    conn = _conn(d, "I2", "e_link_0", "e_drop_0")
    conn["path"] = [[x, y + 5.0] for x, y in conn["path"]]


def _dup_conn(d: Data) -> None:
    i1 = d["intersections"][0]
    i1["connections"].append(copy.deepcopy(i1["connections"][0]))


def _signal_group(d: Data) -> None:
    _conn(d, "I1", "e_west_2", "n1_out_1")["signal_group"] = "protected_left"


def _signal_window(d: Data) -> None:
    d["intersections"][1]["signal_plan"]["green_windows_s"]["cross"] = [70.0, 95.0]


CASES: dict[str, tuple[Callable[[Data], None], str]] = {
    # code: (breakage, expected start of `where`)
    "duplicate-id": (_dup_loop, "loops[20] (lp_e_link_0)"),
    "reserved-id": (_reserved_section_id, "sections[10] (~)"),
    "dangling-id": (_dangling_rsu, "loops[1] (lp_e_link_1)"),
    "degenerate-centreline": (_degenerate, "sections[10] (s1_in)"),
    "zero-length-segment": (_zero_segment, "sections[3] (e_curve).centreline[10]"),
    "self-intersecting-centreline": (_self_intersecting, "sections[1] (e_link).centreline"),
    "lane-too-narrow": (_narrow, "sections[1].lanes[1] (e_link_1)"),
    "lane-index-duplicate": (_dup_index, "sections[1] (e_link)"),
    "lane-index-order": (_index_order, "sections[7] (w_west)"),
    "lane-range": (_lane_range, "sections[2].lanes[0] (e_drop_0)"),
    "lanes-overlap": (_lanes_overlap, "sections[1] (e_link)"),
    "stop-line-beyond-section": (_stop_line, "sections[1] (e_link)"),
    "loop-lane-not-on-section": (_loop_lane_elsewhere, "loops[0] (lp_e_link_0)"),
    "loop-beyond-section": (_loop_beyond, "loops[0] (lp_e_link_0)"),
    "loop-outside-lane": (_loop_outside_lane, "loops[10] (lp_e_drop_0)"),
    "loops-overlap": (_loops_overlap, "loops[20] (lp_extra)"),
    "rsu-loop-mismatch": (_rsu_mismatch, "loops[2] (lp_e_link_2)"),
    "connection-lane-not-on-section": (_conn_lane_elsewhere, "intersections[0].connections[1] (w_link_1->e_link_1)"),
    "connection-lane-range": (_conn_from_dropped_lane, "intersections[2].connections[0] (e_drop_0->e_curve_0)"),
    "connection-geometry": (_conn_geometry, "intersections[1].connections[0] (e_link_0->e_drop_0)"),
    "duplicate-connection": (_dup_conn, "intersections[0].connections[18]"),
    "signal-group-unknown": (_signal_group, "intersections[0].connections[3] (e_west_2->n1_out_1)"),
    "signal-window-invalid": (_signal_window, "intersections[1] (I2).signal_plan"),
}


def test_every_code_has_a_case() -> None:
    assert set(CASES) == set(CODES)
    assert set(CODES) >= STRUCTURAL_CODES


@pytest.mark.parametrize("code", sorted(CASES))
def test_each_breakage_yields_its_code(code: str, corridor_data: Data) -> None:
    breakage, where = CASES[code]
    breakage(corridor_data)
    problems = validate(RoadDatabase.model_validate(corridor_data))
    hits = [p for p in problems if p.code == code]
    assert hits, f"expected {code}, got {problems}"
    assert any(p.where.startswith(where) for p in hits), [p.where for p in hits]
    assert all(p.message for p in problems)


@pytest.mark.parametrize(
    ("breakage", "extra"),
    [
        (_dup_lane, {"duplicate-id", "dangling-id"}),  # w_link_0 is gone: its loop and connections dangle
        (_dangling_conn, {"dangling-id"}),
        (_dangling_rsu_loop, {"dangling-id"}),
        (_loop_lane_elsewhere, {"loop-lane-not-on-section"}),
    ],
)
def test_more_breakages(breakage: Callable[[Data], None], extra: set[str], corridor_data: Data) -> None:
    breakage(corridor_data)
    assert {p.code for p in validate(RoadDatabase.model_validate(corridor_data))} == extra


def test_every_problem_is_listed_not_just_the_first(corridor_data: Data) -> None:
    for breakage in (_narrow, _loop_beyond, _dangling_rsu, _signal_group, _zero_segment, _dup_conn):
        breakage(corridor_data)
    problems = validate(RoadDatabase.model_validate(corridor_data))
    # the dangling rsu_id also makes rsu_I1's list disagree; a loop beyond its section is also beyond its lane
    assert {p.code for p in problems} == {"lane-too-narrow", "loop-beyond-section", "loop-outside-lane",
                                          "dangling-id", "rsu-loop-mismatch",
                                          "signal-group-unknown", "zero-length-segment", "duplicate-connection"}
    assert str(problems[0]).startswith(f"{problems[0].code} {problems[0].where}: ")


def test_problem_text() -> None:
    p = Problem("lane-too-narrow", "sections[0].lanes[0] (a_0)", "width 1.80 m < 2.0 m")
    assert str(p) == "lane-too-narrow sections[0].lanes[0] (a_0): width 1.80 m < 2.0 m"
