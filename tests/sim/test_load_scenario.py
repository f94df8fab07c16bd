"""The ``load`` scenario on any database (:mod:`sim.load_scenario`, :mod:`sim.load_streams`): the corridor's
streams unchanged, the topology's streams on the load-test ring and on the corridor, the lanes option, the errors,
and the start-hint rule checked on simulated runs (no loop on the section and lane of a car's first loop -- what its
OBU's start hint names -- is crossed by another car between that car's departure and its own crossing, nor within
2 s after it)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from road_db import default_db_path
from road_db.formats.json import load_road_db, save_road_db
from road_db.index import RoadIndex
from road_db.models import Lane, RoadDatabase, Section
from sim.demo_scenario import write_run
from sim.load_scenario import capacity, load_scenario, uses_corridor_streams
from sim.scenarios import Scenario
from sim.world import DEFAULT_T0_NS

RING_DB = Path(default_db_path()).with_name("ring.json")
CORRIDOR = RoadIndex.build(load_road_db(default_db_path()))
RING = RoadIndex.build(load_road_db(RING_DB))


def _hint_rule_violations(index: RoadIndex, scenario: Scenario, run: Path) -> tuple[list[str], list[str], int]:
    """(cars whose hint key another car crossed after they departed and before their own first crossing, cars whose
    hint key another car crossed within 2 s after it, cars with a crossing)."""
    depart = {v.vehicle_id: DEFAULT_T0_NS + round(v.depart_s * 1e9) for v in scenario.vehicles}
    crossings = [json.loads(line) for line in (run / "crossings.jsonl").read_text(encoding="utf-8").splitlines()]

    def key(c: dict[str, object]) -> tuple[str, str]:
        loop = index.loop(str(c["loop_id"]))
        return loop.section_id, loop.lane_id

    first: dict[str, dict[str, object]] = {}
    for c in crossings:
        first.setdefault(c["vehicle_id"], c)
    before, after = [], []
    for vid, mine in first.items():
        others = [c for c in crossings if key(c) == key(mine) and c["vehicle_id"] != vid]
        t = int(str(mine["entry_t_ns"]))
        if any(depart[vid] <= c["entry_t_ns"] <= t for c in others):
            before.append(vid)
        if any(t < c["entry_t_ns"] <= t + 2_000_000_000 for c in others):
            after.append(vid)
    return before, after, len(first)


def test_the_corridor_streams_are_unchanged() -> None:
    """The corridor's traffic for a given seed is what it was before the topology streams existed."""
    sc = load_scenario(CORRIDOR, 3, vehicles=40, duration_s=120.0, headway_s=1.2)
    assert sc.options["streams"] == "corridor" and uses_corridor_streams(CORRIDOR)
    assert sc.options["groups"] == {"single": 28, "pair": 2, "turn": 4, "platoon": 2}
    assert [v.depart_s for v in sc.vehicles[:6]] == [1.574, 1.574, 1.722, 8.455, 8.455, 8.728]
    assert [v.route.legs[0].entry_lane_id for v in sc.vehicles[:4]] == ["e_west_0", "e_west_1", "e_west_2", "e_west_2"]


def test_the_ring_carries_hundreds_of_cars_placed_in_the_first_wave() -> None:
    sc = load_scenario(RING, 1, vehicles=300, duration_s=180.0)
    assert sc.options["streams"] == "topology" and len(sc.vehicles) == 300
    assert {"single", "pair", "platoon", "turn"} <= set(sc.options["groups"])
    assert max(v.depart_s for v in sc.vehicles) < 40.0  # the wave: every stream closes once traffic could reach it
    long_lived = [v for v in sc.vehicles if v.route.length_m >= 180.0 * 15.0]
    assert len(long_lived) >= 0.75 * len(sc.vehicles)  # routes round the ring for the whole run (turners leave)
    assert capacity(RING, 60.0) >= 350


def test_the_start_hint_rule_holds_on_a_simulated_ring_run(tmp_path: Path) -> None:
    sc = load_scenario(RING, 2, vehicles=60, duration_s=24.0)
    write_run(RING, sc, tmp_path / "run")
    before, after, crossed = _hint_rule_violations(RING, sc, tmp_path / "run")
    assert crossed == 60 and before == [] and after == []


def test_the_topology_streams_work_on_the_corridor_too(tmp_path: Path) -> None:
    sc = load_scenario(CORRIDOR, 4, vehicles=24, duration_s=50.0, streams="topology")
    assert sc.options["streams"] == "topology" and len(sc.vehicles) == 24
    write_run(CORRIDOR, sc, tmp_path / "run")
    before, after, crossed = _hint_rule_violations(CORRIDOR, sc, tmp_path / "run")
    assert crossed == 24 and before == [] and after == []


def test_lanes_limit_where_cars_depart() -> None:
    for index, kw in ((CORRIDOR, {}), (RING, {}), (CORRIDOR, {"streams": "topology"})):
        sc = load_scenario(index, 5, vehicles=12, duration_s=80.0, lanes=[0, 1], **kw)
        lanes = {index.lane(v.route.legs[0].entry_lane_id or "").index for v in sc.vehicles}
        assert lanes <= {0, 1}, (kw, lanes)
        assert sc.options["lanes"] == [0, 1]


def test_bad_options_and_databases_that_cannot_host_the_traffic_are_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="lanes must be a list of lane indices"):
        load_scenario(CORRIDOR, 0, vehicles=5, lanes=3)
    with pytest.raises(ValueError, match="lanes: 'x' is not a lane index"):
        load_scenario(CORRIDOR, 0, vehicles=5, lanes=["x"])
    with pytest.raises(ValueError, match="streams must be one of"):
        load_scenario(CORRIDOR, 0, vehicles=5, streams="sumo")
    with pytest.raises(ValueError, match="corridor streams are written for the bundled corridor"):
        load_scenario(RING, 0, vehicles=5, streams="corridor")
    with pytest.raises(ValueError, match=r"lanes \[7\]: no lane of .* has such an index .*its lanes have 0, 1, 2"):
        load_scenario(CORRIDOR, 0, vehicles=5, lanes=[7])  # was "only 0 of 5 cars fit": blamed the duration
    with pytest.raises(ValueError, match=r"only \d+ of 2000 cars fit in 30 s .*start-hint rule"):
        load_scenario(RING, 0, vehicles=2000, duration_s=30.0)
    bare = RoadDatabase(name="one road", sections=[Section(
        id="a", centreline=[(0.0, 0.0), (300.0, 0.0)],
        lanes=[Lane(id="a_0", index=0, width_m=3.5, centre_offset_m=-1.75)])])
    save_road_db(bare, tmp_path / "bare.json")
    with pytest.raises(ValueError, match=r"has no spawn point .* cannot host the load scenario"):
        load_scenario(RoadIndex.build(load_road_db(tmp_path / "bare.json")), 0, vehicles=5)


def _closest_bodies(run: Path, step_s: float = 0.25) -> tuple[float, str, str, float]:
    """(time s, car, car, metres) of the two cars whose rear-axle centres came closest in the run's truth."""
    import numpy as np

    truth = {p.stem: np.load(p) for p in sorted((run / "truth").glob("*.npz"))}
    summary = json.loads((run / "summary.json").read_text(encoding="utf-8"))
    best = (0.0, "", "", float("inf"))
    for t_s in np.arange(step_s, float(summary["duration_s"]), step_s):
        t_ns = DEFAULT_T0_NS + int(t_s * 1e9)
        ids, pts = [], []
        for vid, tr in truth.items():
            i = int(np.searchsorted(tr["t_ns"], t_ns))
            if 0 < i < len(tr["t_ns"]) and abs(int(tr["t_ns"][i]) - t_ns) < 50_000_000:
                ids.append(vid)
                pts.append((float(tr["x_m"][i]), float(tr["y_m"][i])))
        if len(pts) < 2:
            continue
        xy = np.asarray(pts)
        d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
        np.fill_diagonal(d, np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[i, j] < best[3]:
            best = (float(t_s), ids[i], ids[j], float(d[i, j]))
    return best


def test_a_blocked_mandatory_lane_change_waits_behind_instead_of_cutting_across(tmp_path: Path) -> None:
    """Seed 1 of the ring at 100 cars: a platoon follower (v0066) whose change into its leader's lane was blocked by
    the leader alongside reached junction J2 in the wrong lane and followed its connection from the other lane,
    through the leader (0.6 m apart, centre to centre). Now it slows before the stop line and merges behind."""
    sc = load_scenario(RING, 1, vehicles=100, duration_s=30.0)
    write_run(RING, sc, tmp_path / "run")
    t_s, a, b, d_m = _closest_bodies(tmp_path / "run")
    assert d_m > 2.5, f"{a} and {b} {d_m:.2f} m apart at {t_s:.2f} s"


@pytest.mark.parametrize(("n", "duration_s", "placed"), [(10, 30.0, 8), (10, 20.0, 5), (30, 30.0, 8)])
def test_too_many_cars_names_the_duration_that_takes_them(n: int, duration_s: float, placed: int) -> None:
    """The error says how many fit and the shortest duration that fits ``n`` (the same placement: it fits, one
    second less does not), no estimate contradicting the count."""
    with pytest.raises(ValueError, match=rf"only {placed} of {n} cars fit in {duration_s:g} s ") as err:
        load_scenario(CORRIDOR, 0, vehicles=n, duration_s=duration_s)
    assert "at most about" not in str(err.value)
    match = re.search(r"give a duration of at least (\d+) s", str(err.value))
    assert match, str(err.value)
    enough = int(match.group(1))
    assert len(load_scenario(CORRIDOR, 0, vehicles=n, duration_s=enough).vehicles) == n
    with pytest.raises(ValueError, match=rf"of {n} cars fit in {enough - 1} s"):
        load_scenario(CORRIDOR, 0, vehicles=n, duration_s=enough - 1)


def test_too_many_cars_for_any_duration_says_so() -> None:
    with pytest.raises(ValueError, match=r"no duration takes 600 \(the spawn attempts run out after \d+ cars in lanes "
                                         r"0\): give fewer cars or more lanes"):
        load_scenario(CORRIDOR, 1, vehicles=600, duration_s=30.0, lanes=[0])
