"""Driving distances from a loop to the loops after it (obu.association_paths): the corridor and a curved road."""

from __future__ import annotations

import math

import numpy as np
import pytest

from obu.association_paths import loop_paths
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from road_db.models import Connection, Intersection, Lane, Loop, RoadDatabase, Rsu, Section

CORRIDOR = RoadIndex.build(load_road_db(default_db_path()))
R_M = 100.0  # the curve's radius (reference line), a quarter circle turning left


def _curved_db() -> RoadIndex:
    """``a``: 100 m straight east; ``b``: a quarter circle to the left (R = 100 m) then 50 m north; two lanes right
    of the reference line (offsets -1.75, -5.25). Rows: ``a`` at 10 m, ``b`` at 5 m and at the end of the curve
    plus 20 m; ``a`` -> ``b`` through a 10 m straight connection per lane."""
    quarter = [(110.0 + R_M * math.sin(t), R_M - R_M * math.cos(t))
               for t in (k * (math.pi / 2) / 64 for k in range(65))]
    b_line = [*quarter, (110.0 + R_M, R_M + 50.0)]

    def lanes(sec: str) -> list[Lane]:
        return [Lane(id=f"{sec}_0", index=0, width_m=3.5, centre_offset_m=-5.25),
                Lane(id=f"{sec}_1", index=1, width_m=3.5, centre_offset_m=-1.75)]

    sections = [Section(id="a", centreline=[(0.0, 0.0), (100.0, 0.0)], lanes=lanes("a")),
                Section(id="b", centreline=b_line, lanes=lanes("b"))]
    conns = [Connection(from_section="a", from_lane=f"a_{k}", to_section="b", to_lane=f"b_{k}",
                        path=[(100.0, -5.25 + 3.5 * k), (110.0, -5.25 + 3.5 * k)]) for k in range(2)]
    curve_end = R_M * math.pi / 2
    loops = [Loop(id=f"lp_{sec}{tag}_{k}", section_id=sec, lane_id=f"{sec}_{k}", s_m=s, rsu_id="r")
             for sec, tag, s in (("a", "", 10.0), ("b", "", 5.0), ("b", "x", curve_end + 20.0)) for k in range(2)]
    db = RoadDatabase(sections=sections, intersections=[Intersection(id="j", connections=conns)], loops=loops,
                      rsus=[Rsu(id="r", position=(0.0, 0.0), loop_ids=[lp.id for lp in loops])])
    return RoadIndex.build(db)


def test_the_corridor_distances_are_the_database_downstream_distances() -> None:
    for src in ("lp_e_link_1", "lp_w_link_0"):
        paths = loop_paths(CORRIDOR, src, 2000.0)
        assert paths.complete
        expect = {d.loop_id: d.distance_m for d in CORRIDOR.downstream_loops(src)}
        assert set(paths.paths) == set(expect)
        for loop_id, dist in expect.items():
            (p,) = paths.to(loop_id)
            assert p.lo_m == pytest.approx(dist, abs=0.05) and p.hi_m == pytest.approx(dist, abs=0.05)
    assert loop_paths(CORRIDOR, "lp_e_drop_0", 2000.0).paths == {}  # nothing after the last row
    assert loop_paths(CORRIDOR, "lp_e_link_1", 200.0).paths == {}  # the next row is 298 m away


def test_on_a_curve_the_lanes_have_different_lengths_and_rows_after_the_next_are_reachable() -> None:
    idx = _curved_db()
    paths = loop_paths(idx, "lp_a_0", 1000.0)
    # a: 90 m to its end, the connection 10 m, b: 5 m of the curve (the lanes differ by 3.5 m * its heading change)
    (p,) = paths.to("lp_b_1")
    h0, h5 = idx.polyline("b").headings_at(np.array([0.0, 5.0]), wrap=False)
    assert p.lo_m == pytest.approx(105.0 + 1.75 * (h5 - h0), abs=1e-6)
    assert p.hi_m == pytest.approx(105.0 + 5.25 * (h5 - h0), abs=1e-6)
    # the row after the next (a crossing of lp_b_* may have been missed): 90 + 10 + the quarter circle + 20 m; the
    # lanes' centres run 1.75 and 5.25 m right of the line, outside the left turn: longer by offset * pi / 2
    (far,) = paths.to("lp_bx_0")
    ref = 90.0 + 10.0 + R_M * math.pi / 2 + 20.0
    assert far.lo_m == pytest.approx(ref + 1.75 * math.pi / 2, abs=0.3)
    assert far.hi_m == pytest.approx(ref + 5.25 * math.pi / 2, abs=0.3)
    assert far.turn_rad == pytest.approx(math.pi / 2, abs=0.05)
    assert paths.to("lp_a_1") == ()  # A's own row
    # a bounded search says so: then nothing can be concluded about a loop it did not reach
    cut = loop_paths(idx, "lp_a_0", 1000.0, max_expansions=1)
    assert not cut.complete and cut.to("lp_bx_0") == ()
