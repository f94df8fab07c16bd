"""The bundled load-test ring (``road_db/data/ring.json``): valid, what its builder makes, and closed -- every ring
section leads on to the next, so a car can drive round for as long as a load test lasts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from road_db import default_db_path
from road_db.data.build_ring import PERIMETER_M, RING_LANES, build, junction_u
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from road_db.validate import validate

RING = Path(default_db_path()).with_name("ring.json")
REPO = Path(__file__).resolve().parents[2]


def test_the_ring_is_valid_and_is_what_its_builder_makes() -> None:
    db = load_road_db(RING)
    assert validate(db) == []
    assert db == build()
    proc = subprocess.run([sys.executable, "-m", "cvis", "roaddb", "validate", str(RING)], capture_output=True,
                          text=True, cwd=REPO, timeout=60, check=False)
    assert proc.returncode == 0 and proc.stdout.startswith("ok:"), proc.stdout + proc.stderr


def test_the_ring_is_closed_in_both_directions_and_every_junction_has_its_rsu() -> None:
    index = RoadIndex.build(load_road_db(RING))
    n = len(junction_u())
    for direction in ("ccw", "cw"):
        sid, seen, length = f"{direction}_1_1", [], 0.0
        for _ in range(200):
            seen.append(sid)
            length += index.section_length_m(sid)
            assert len([lp for lp in index.loops_on_section(sid)]) == RING_LANES, sid  # one row per section
            straight = [c for c in index.successors(sid) if c.turn == "straight" and c.to_section.startswith(direction)]
            assert len(straight) == RING_LANES, sid  # every lane goes straight on
            sid = straight[0].to_section
            if sid == seen[0]:
                break
        assert sid == seen[0] and len(set(seen)) == len(seen) > n  # back at the start
        assert abs(length + n * 40.0 - PERIMETER_M) < 1.0  # the sections and the 40 m junction boxes
    rsus = {r.id for r in index.db.rsus}
    assert {f"rsu_J{k}" for k in range(1, n + 1)} | {"rsu_E", "rsu_W"} == rsus
    for k in range(1, n + 1):
        exits = [c.to_section for c in index.intersection(f"J{k}").connections]
        for sid in set(exits):  # a loop on every lane leaving every junction, owned by its RSU
            owners = {lp.rsu_id for lp in index.loops_on_section(sid) if lp.s_m == 5.0}
            assert owners == {f"rsu_J{k}"} and len([lp for lp in index.loops_on_section(sid) if lp.s_m == 5.0]) == \
                len(index.section(sid).lanes)
