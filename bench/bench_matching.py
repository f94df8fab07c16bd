"""Map-matching cost on the bundled corridor: ``RoadIndex.project`` from nowhere (the grid search over every
section, as when a vehicle has no hint), and ``MapMatcher.match_point`` along a lane with its hint (what an OBU does
per report and per map-aid check). Best of 5 runs per figure, one core; microseconds per call.

These replace assertions on wall time in the tests (a shared machine makes those flaky, and a figure is more use
than a pass): ``python -m bench matching``.
"""

from __future__ import annotations

import time

import numpy as np

from obu.matching import MapMatcher
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex

RUNS = 5
COV = (0.01, 0.0, 0.01)  # 0.1 m 1-sigma, m^2
DT_NS = 100_000_000  # reports at 10 Hz


def _project_us(index: RoadIndex, n: int = 1000) -> float:
    rng = np.random.default_rng(7)
    pts = []
    for _ in range(n):
        sid = index.section_ids[int(rng.integers(len(index.section_ids)))]
        lane = index.section(sid).lanes[-1]
        p = index.pose_at(sid, float(rng.uniform(1.0, 99.0)), lane.centre_offset_m)
        pts.append((p.x_m, p.y_m, p.heading_rad))
    best = float("inf")
    for _ in range(RUNS):
        t0 = time.perf_counter()
        for x, y, h in pts:
            index.project(x, y, h)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def _match_us(index: RoadIndex, n: int = 400) -> float:
    poses = [index.pose_at("e_curve", 1.0 + 0.3 * i, -5.25) for i in range(n)]
    best = float("inf")
    for _ in range(RUNS):
        m = MapMatcher(index)
        t0 = time.perf_counter()
        for i, p in enumerate(poses):
            m.match_point(i * DT_NS, p.x_m, p.y_m, p.heading_rad, COV)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def main() -> None:
    index = RoadIndex.build(load_road_db(default_db_path()))
    print(f"RoadIndex.project, no hint (grid, {len(index.section_ids)} sections): {_project_us(index):.1f} us per call")
    print(f"MapMatcher.match_point along e_curve with its hint: {_match_us(index):.1f} us per call")


if __name__ == "__main__":
    main()
