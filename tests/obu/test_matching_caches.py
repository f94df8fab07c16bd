"""The map matcher's per-section caches give what the road index gives: the lanes of a section whose lanes all span
it (the same at every ``s``), its reference line and its stop line."""

from __future__ import annotations

from pathlib import Path

import pytest

from obu.matching import MapMatcher
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex


@pytest.mark.parametrize("name", ["corridor.json", "ring.json"])
def test_uniform_sections_have_the_same_lanes_everywhere(name: str) -> None:
    index = RoadIndex.build(load_road_db(Path(default_db_path()).with_name(name)))
    matcher = MapMatcher(index)
    assert matcher._uniform
    for sid in index.section_ids:
        length = index.section_length_m(sid)
        sets = {matcher._lanes(sid, length * k / 20).lanes for k in range(21)}
        if sid in matcher._uniform:
            assert sets == {tuple(index.section(sid).lanes)}
            assert len(sets) == 1
    corridor_drops = [sid for sid in index.section_ids if sid not in matcher._uniform]
    if name == "corridor.json":
        assert corridor_drops  # a lane drop: lanes differ along it, not cached
        for sid in corridor_drops:
            length = index.section_length_m(sid)
            assert len({matcher._lanes(sid, length * k / 20).lanes for k in range(21)}) > 1
