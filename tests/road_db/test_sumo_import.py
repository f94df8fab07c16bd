"""The SUMO importer on networks made by SUMO's own tools (netgenerate, netconvert) and checked against SUMO runs.

Every test here needs the SUMO binaries (the ``eclipse-sumo`` extra) and is skipped cleanly without them.
"""

from __future__ import annotations

import gzip
import math
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from road_db.formats.sumo import POINT_LOOP_LENGTH_M, db_id, import_sumo
from road_db.index import RoadIndex
from road_db.models import IntersectionKind, RoadDatabase
from road_db.validate import validate


def _sumo_home() -> str | None:
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        return os.environ.get("SUMO_HOME")
    return str(sumo.SUMO_HOME)


def _sumo_bin() -> Path | None:
    """The directory holding netgenerate/netconvert/sumo: next to the interpreter, the sumo package, or PATH."""
    candidates = [Path(sys.executable).parent]
    home = _sumo_home()
    if home:
        candidates.append(Path(home) / "bin")
    found = shutil.which("netgenerate")
    if found:
        candidates.append(Path(found).parent)
    for c in candidates:
        if all((c / tool).exists() for tool in ("netgenerate", "netconvert", "sumo")):
            return c
    return None


SUMO_BIN = _sumo_bin()
pytestmark = [
    pytest.mark.sumo,
    pytest.mark.skipif(SUMO_BIN is None, reason="SUMO binaries (eclipse-sumo extra) not installed"),
]


def _run(tool: str, *args: str, cwd: Path) -> None:
    assert SUMO_BIN is not None
    home = _sumo_home()
    env = {**os.environ, "SUMO_HOME": home} if home else dict(os.environ)
    proc = subprocess.run([str(SUMO_BIN / tool), *args], cwd=cwd, capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, f"{tool} failed: {proc.stderr}"


# -- networks ------------------------------------------------------------------------------------------------------

GRID_ARGS = ["--grid", "--grid.number=3", "--grid.length=200", "--default.lanenumber", "2", "--tls.guess", "true"]
SPIDER_ARGS = [
    "--spider", "--spider.arm-number=4", "--spider.circle-number=2", "--spider.space-radius=100",
    "--default.lanenumber", "2", "--default.lanewidth", "3.5",
    "--sidewalks.guess", "true", "--crossings.guess", "true", "--tls.guess", "true",
]  # fmt: skip
RANDOM_ARGS = ["--rand", "--rand.iterations=40", "--seed", "7", "--default.lanenumber", "1"]
LEFTHAND_ARGS = ["--grid", "--grid.number=3", "--default.lanenumber", "3", "--lefthand", "--tls.guess", "true"]
RBL_ARGS = ["--grid", "--grid.number=3", "--default-junction-type", "right_before_left", "--no-internal-links"]

NODES = """<nodes>
  <node id="n1" x="0" y="0" type="dead_end"/>
  <node id="n2" x="150" y="0" type="traffic_light"/>
  <node id="n3" x="300" y="20" type="priority"/>
  <node id="n4" x="150" y="150" type="priority"/>
</nodes>"""
EDGES = """<edges>
  <edge id="main#0" from="n1" to="n2" numLanes="3" speed="13.89"/>
  <edge id="main#1" from="n2" to="n3" numLanes="2" speed="13.89" shape="150,0 220,0 260,5 300,20"/>
  <edge id="side" from="n4" to="n2" numLanes="1" speed="13.89" width="3.0"/>
  <edge id="-side" from="n2" to="n4" numLanes="2" speed="13.89" spreadType="center">
    <lane index="0" width="3.5"/>
    <lane index="1" width="2.8"/>
  </edge>
</edges>"""
"""A hand-drawn plain network for netconvert: OSM-style '#' IDs, a curve, a 3 -> 2 lane change, custom widths."""
TLS = """<tlLogics>
  <tlLogic id="n2" type="static" programID="0" offset="7">
    <phase duration="20" state="GGrrrr"/>
    <phase duration="3" state="yyrrrr"/>
    <phase duration="25" state="rrGGGG"/>
    <phase duration="3" state="rryyyy"/>
    <phase duration="10" state="GrrGrr"/>
  </tlLogic>
</tlLogics>"""
"""Its signal program: link 0 is green across the cycle end, link 3 in two disjoint windows."""


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sumo")


@pytest.fixture(scope="module")
def nets(work: Path) -> dict[str, Path]:
    _run("netgenerate", *GRID_ARGS, "-o", "grid.net.xml", cwd=work)
    _run("netgenerate", *SPIDER_ARGS, "-o", "spider.net.xml", cwd=work)
    _run("netgenerate", *RANDOM_ARGS, "-o", "random.net.xml", cwd=work)
    _run("netgenerate", *LEFTHAND_ARGS, "-o", "lefthand.net.xml", cwd=work)
    _run("netgenerate", *RBL_ARGS, "-o", "rbl.net.xml", cwd=work)
    (work / "plain.nod.xml").write_text(NODES)
    (work / "plain.edg.xml").write_text(EDGES)
    (work / "plain.tll.xml").write_text(TLS)
    _run(
        "netconvert",
        "-n",
        "plain.nod.xml",
        "-e",
        "plain.edg.xml",
        "-i",
        "plain.tll.xml",
        "-o",
        "plain.net.xml",
        cwd=work,
    )
    return {name: work / f"{name}.net.xml" for name in NET_NAMES}


NET_NAMES = ["grid", "spider", "random", "plain", "lefthand", "rbl"]


@dataclass
class SumoLaneInfo:
    edge: str
    index: int
    width: float
    length: float
    shape: np.ndarray
    passenger: bool


def _sumo_lanes(path: Path) -> dict[str, SumoLaneInfo]:
    """Normal-edge lanes as the test reads them straight from the SUMO file (independently of the importer)."""
    out: dict[str, SumoLaneInfo] = {}
    for e in ET.parse(path).getroot().iter("edge"):
        if e.get("function", "normal") != "normal":
            continue
        for ln in e.iter("lane"):
            shape = np.array([[float(v) for v in p.split(",")[:2]] for p in ln.attrib["shape"].split()])
            allow = ln.get("allow")
            passenger = ("passenger" in allow.split()) if allow else "passenger" not in (ln.get("disallow") or "")
            out[ln.attrib["id"]] = SumoLaneInfo(
                e.attrib["id"], int(ln.attrib["index"]), float(ln.get("width", "3.2")),
                float(ln.attrib["length"]), shape, passenger,
            )  # fmt: skip
    return out


def _midpoint(shape: np.ndarray) -> tuple[np.ndarray, float]:
    """Point at half the arc length of a polyline and the heading there."""
    seg = np.diff(shape, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    half = cum[-1] / 2.0
    k = min(int(np.searchsorted(cum, half, side="right")) - 1, len(seg) - 1)
    t = (half - cum[k]) / (cum[k + 1] - cum[k])
    return shape[k] + t * seg[k], math.atan2(seg[k, 1], seg[k, 0])


@pytest.fixture(scope="module")
def dbs(nets: dict[str, Path]) -> dict[str, RoadDatabase]:
    return {name: import_sumo(path) for name, path in nets.items()}


# -- structure -----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NET_NAMES)
def test_section_and_lane_ids_equal_sumos(name: str, nets: dict[str, Path], dbs: dict[str, RoadDatabase]) -> None:
    lanes = _sumo_lanes(nets[name])
    db = dbs[name]
    car_lanes = {lid: ln for lid, ln in lanes.items() if ln.passenger}
    assert {s.id for s in db.sections} == {db_id(ln.edge) for ln in car_lanes.values()}
    got = {lane.id: (s.id, lane) for s in db.sections for lane in s.lanes}
    assert set(got) == {db_id(lid) for lid in car_lanes}
    lanes_per_edge = Counter(ln.edge for ln in lanes.values())
    for lid, info in car_lanes.items():
        section_id, lane = got[db_id(lid)]
        assert section_id == db_id(info.edge)
        # our index counts from the right; in a left-hand network SUMO's lane 0 is the leftmost
        assert lane.index == (lanes_per_edge[info.edge] - 1 - info.index if name == "lefthand" else info.index)
        assert lane.width_m == pytest.approx(info.width)
    # lane count per section equals SUMO's car lanes per edge
    for s in db.sections:
        assert len(s.lanes) == sum(1 for ln in car_lanes.values() if db_id(ln.edge) == s.id)


def test_widths_and_dropped_sidewalks(dbs: dict[str, RoadDatabase]) -> None:
    spider = dbs["spider"]
    assert {lane.width_m for s in spider.sections for lane in s.lanes} == {3.5}
    assert all(min(lane.index for lane in s.lanes) == 1 for s in spider.sections)  # index 0 is the sidewalk
    plain = {s.id: s for s in dbs["plain"].sections}
    assert set(plain) == {"main%230", "main%231", "side", "-side"}  # '#' percent-encoded
    assert [lane.width_m for lane in plain["side"].lanes] == [3.0]
    # unequal widths: the reference line is centred between the outer borders, 6.3 m apart
    assert [(lane.width_m, lane.centre_offset_m) for lane in plain["-side"].lanes] == [(3.5, -1.4), (2.8, 1.75)]
    assert [lane.id for lane in plain["main%230"].lanes] == ["main%230_0", "main%230_1", "main%230_2"]
    assert len(plain["main%231"].lanes) == 2
    # lane centres 3.2 m apart, rightmost lane on the right (negative offset)
    offsets = [lane.centre_offset_m for lane in plain["main%230"].lanes]
    assert offsets == pytest.approx([-3.2, 0.0, 3.2], abs=1e-3)


@pytest.mark.parametrize("name", NET_NAMES)
def test_validate_reports_no_problems(name: str, dbs: dict[str, RoadDatabase]) -> None:
    assert validate(dbs[name]) == []


@pytest.mark.parametrize("name", NET_NAMES)
def test_index_projects_every_lane_midpoint_to_that_lane(
    name: str, nets: dict[str, Path], dbs: dict[str, RoadDatabase]
) -> None:
    index = RoadIndex.build(dbs[name])
    lanes = {lid: ln for lid, ln in _sumo_lanes(nets[name]).items() if ln.passenger}
    wrong = []
    for lid, info in lanes.items():
        mid, heading = _midpoint(info.shape)
        proj = index.project(float(mid[0]), float(mid[1]), heading)
        on_centre = proj is not None and abs(proj.offset_m - index.lane(db_id(lid)).centre_offset_m) < 0.05
        if proj is None or proj.lane_id != db_id(lid) or not on_centre:
            wrong.append((lid, proj))
    assert wrong == []
    assert len(lanes) > 20 or name == "plain"


def test_gzipped_net_gives_the_same_database(work: Path, nets: dict[str, Path], dbs: dict[str, RoadDatabase]) -> None:
    gz = work / "grid.net.xml.gz"
    gz.write_bytes(gzip.compress(nets["grid"].read_bytes()))
    db = import_sumo(gz)
    assert db.name == "grid" and "grid.net.xml.gz" in db.frame.description
    assert db.model_dump(exclude={"frame"}) == dbs["grid"].model_dump(exclude={"frame"})


# -- junctions -----------------------------------------------------------------------------------------------------


def test_stop_lines_at_right_before_left_junctions(dbs: dict[str, RoadDatabase]) -> None:
    """Every approach yields at a right-before-left junction (netgenerate makes them all so here)."""
    db = dbs["rbl"]
    index = RoadIndex.build(db)
    for s in db.sections:
        assert s.stop_line_s_m == pytest.approx(index.section_length_m(s.id), abs=1e-3)
    assert {i.kind for i in db.intersections} == {IntersectionKind.PRIORITY}
    # without internal links, a connection's path is the straight line between the lane ends
    assert all(len(c.path) == 2 for i in db.intersections for c in i.connections)
    assert sum(len(i.connections) for i in db.intersections) > 40


def test_intersections_kinds_and_stop_lines(nets: dict[str, Path], dbs: dict[str, RoadDatabase]) -> None:
    root = ET.parse(nets["grid"]).getroot()
    jtypes = {j.attrib["id"]: j.attrib["type"] for j in root.iter("junction") if j.get("type") != "internal"}
    db = dbs["grid"]
    assert {i.id: i.kind for i in db.intersections} == {
        jid: IntersectionKind.SIGNALISED if t == "traffic_light" else IntersectionKind.PRIORITY
        for jid, t in jtypes.items()
    }
    index = RoadIndex.build(db)
    to_node = {e.attrib["id"]: e.attrib["to"] for e in root.iter("edge") if e.get("function") is None}
    for s in db.sections:
        if jtypes[to_node[s.id]] == "traffic_light":
            assert s.stop_line_s_m == pytest.approx(index.section_length_m(s.id), abs=1e-3)
            assert index.distance_to_stop_line_m(s.id, 10.0) == pytest.approx(s.stop_line_s_m - 10.0)
        else:  # the grid's corner junctions: both roads are major (state M), no one stops
            assert s.stop_line_s_m is None


@pytest.mark.parametrize("name", ["grid", "spider", "plain"])
def test_connections_follow_sumos_internal_lanes(
    name: str, nets: dict[str, Path], dbs: dict[str, RoadDatabase]
) -> None:
    root = ET.parse(nets[name]).getroot()
    internal = {ln.attrib["id"]: ln for e in root.iter("edge") if e.get("function") == "internal" for ln in e}
    lanes = _sumo_lanes(nets[name])
    got = {(c.from_lane, c.to_lane): c for i in dbs[name].intersections for c in i.connections}
    dirs = {"s": "straight", "l": "left", "r": "right", "t": "uturn", "L": "left", "R": "right"}
    checked = 0
    for c in root.iter("connection"):
        fl, tl = f"{c.attrib['from']}_{c.attrib['fromLane']}", f"{c.attrib['to']}_{c.attrib['toLane']}"
        if fl.startswith(":") or not (lanes[fl].passenger and lanes[tl].passenger):
            continue
        conn = got[(db_id(fl), db_id(tl))]
        assert conn.turn == dirs[c.attrib["dir"]]
        assert conn.signal_group == (f"{c.attrib['tl']}:{c.attrib['linkIndex']}" if "tl" in c.attrib else None)
        # the path runs from the end of the from-lane to the start of the to-lane, over SUMO's internal lanes
        path = np.array(conn.path)
        assert np.allclose(path[0], lanes[fl].shape[-1], atol=1e-3)
        assert np.allclose(path[-1], lanes[tl].shape[0], atol=1e-3)
        first_internal = internal[c.attrib["via"]]
        assert len(path) >= len(first_internal.attrib["shape"].split())
        length = float(np.sum(np.hypot(*np.diff(path, axis=0).T)))
        assert length >= float(first_internal.attrib["length"]) - 0.05
        if conn.turn in ("left", "right"):
            assert len(path) > 2
        checked += 1
    assert checked >= 20 or name == "plain"
    assert checked == len(got)


@pytest.mark.parametrize("name", ["grid", "spider", "plain"])
def test_signal_plans_match_tllogic(name: str, nets: dict[str, Path], dbs: dict[str, RoadDatabase]) -> None:
    root = ET.parse(nets[name]).getroot()
    plans = {i.id: i.signal_plan for i in dbs[name].intersections if i.signal_plan is not None}
    tls = list(root.iter("tlLogic"))
    assert set(plans) == {t.attrib["id"] for t in tls} and len(plans) >= 1
    for t in tls:
        phases = [(float(p.attrib["duration"]), p.attrib["state"]) for p in t.iter("phase")]
        plan = plans[t.attrib["id"]]
        cycle = sum(d for d, _ in phases)
        assert plan.cycle_s == pytest.approx(cycle)
        assert plan.offset_s == pytest.approx(float(t.get("offset", "0")))
        times = np.arange(0.25, cycle, 0.5)
        ends = np.cumsum([d for d, _ in phases])
        for group, (start, end) in plan.green_windows_s.items():
            link = int(group.split(":")[1])
            green = np.array([phases[int(np.searchsorted(ends, ti, side="right"))][1][link] in "Gg" for ti in times])
            inside = (times >= start) & (times < end) if start <= end else (times >= start) | (times < end)
            assert green[inside].all(), group  # green throughout the window ...
            assert inside.sum() == pytest.approx(_longest_cyclic_run(green))  # ... which is the longest green run


def test_signal_plan_wraps_and_keeps_the_longest_window(dbs: dict[str, RoadDatabase]) -> None:
    (plan,) = [i.signal_plan for i in dbs["plain"].intersections if i.signal_plan is not None]
    assert plan.cycle_s == 61.0 and plan.offset_s == 7.0
    assert plan.green_windows_s == {
        "n2:0": (51.0, 20.0),  # 51..61 and 0..20: one window across the cycle end (start > end)
        "n2:1": (0.0, 20.0),
        "n2:2": (23.0, 48.0),
        "n2:3": (23.0, 48.0),  # also green 51..61: the longer window is kept
        "n2:4": (23.0, 48.0),
        "n2:5": (23.0, 48.0),
    }


def _longest_cyclic_run(flags: np.ndarray) -> int:
    if flags.all():
        return len(flags)
    doubled = np.concatenate([flags, flags])
    best = run = 0
    for f in doubled:
        run = run + 1 if f else 0
        best = max(best, run)
    return min(best, len(flags))


# -- detectors and a real SUMO run ---------------------------------------------------------------------------------

DETECTORS = """<additional>
  <inductionLoop id="loopA" lane="A1B1_1" pos="60" period="60" file="det.out.xml"/>
  <e1Detector id="loopB" lane="A0A1_0" pos="30" length="2" period="60" file="det.out.xml"/>
  <instantInductionLoop id="instA" lane="A1B1_0" pos="-20" file="inst.out.xml"/>
  <instantInductionLoop id="instB" lane="B1C1_1" pos="42.5" file="inst.out.xml"/>
  <inductionLoop id="far" lane="B1C1_0" pos="999" friendlyPos="true" period="60" file="det.out.xml"/>
</additional>"""

ROUTES = """<routes>
  <vType id="car" vClass="passenger" sigma="0.5"/>
  <route id="r0" edges="A0A1 A1B1 B1C1"/>
  <route id="r1" edges="C2B2 B2B1 B1B0 B0A0"/>
  <route id="r2" edges="A2A1 A1A0 A0B0 B0C0"/>
  <route id="r3" edges="C0C1 C1B1 B1A1 A1A2"/>
  <flow id="f0" type="car" route="r0" begin="0" end="30" period="4" departLane="random"/>
  <flow id="f1" type="car" route="r1" begin="0" end="30" period="6" departLane="random"/>
  <flow id="f2" type="car" route="r2" begin="0" end="30" period="7" departLane="random"/>
  <flow id="f3" type="car" route="r3" begin="0" end="30" period="8" departLane="random"/>
</routes>"""


@dataclass
class SumoRun:
    db: RoadDatabase
    fcd: list[tuple[float, str, float, float, float, float, str]]  # t, vehicle, x, y, angle_deg, pos, lane
    instant: list[tuple[str, float, str]]  # loop, time, vehicle (state="enter")


@pytest.fixture(scope="module")
def sumo_run(work: Path, nets: dict[str, Path]) -> SumoRun:
    (work / "det.add.xml").write_text(DETECTORS)
    (work / "routes.rou.xml").write_text(ROUTES)
    _run(
        "sumo", "-n", str(nets["grid"]), "-r", "routes.rou.xml", "-a", "det.add.xml", "--end", "60",
        "--step-length", "0.5", "--fcd-output", "fcd.xml", "--no-step-log", "true", cwd=work,
    )  # fmt: skip
    fcd = [
        (float(ts.attrib["time"]), v.attrib["id"], float(v.attrib["x"]), float(v.attrib["y"]),
         float(v.attrib["angle"]), float(v.attrib["pos"]), v.attrib["lane"])
        for ts in ET.parse(work / "fcd.xml").getroot() for v in ts
    ]  # fmt: skip
    instant = [
        (e.attrib["id"], float(e.attrib["time"]), e.attrib["vehID"])
        for e in ET.parse(work / "inst.out.xml").getroot().iter("instantOut")
        if e.attrib["state"] == "enter"
    ]
    return SumoRun(import_sumo(nets["grid"], work / "det.add.xml"), fcd, instant)


def _vehicles_heading(angle_deg: float) -> float:
    """SUMO angle (degrees clockwise from north) -> heading (rad counter-clockwise from +x)."""
    return math.radians(90.0 - angle_deg)


def test_loops_sit_at_sumos_pos(sumo_run: SumoRun, nets: dict[str, Path]) -> None:
    db = sumo_run.db
    assert validate(db) == []
    loops = {loop.id: loop for loop in db.loops}
    lanes = _sumo_lanes(nets["grid"])
    assert loops["loopA"].section_id == "A1B1" and loops["loopA"].lane_id == "A1B1_1"
    assert loops["loopA"].s_m == pytest.approx(60.0, abs=0.01)
    assert loops["loopA"].length_m == POINT_LOOP_LENGTH_M
    assert loops["loopB"].s_m == pytest.approx(30.0, abs=0.01) and loops["loopB"].length_m == pytest.approx(2.0)
    assert loops["instA"].s_m == pytest.approx(lanes["A1B1_0"].length - 20.0, abs=0.01)  # negative pos: from the end
    assert loops["instB"].s_m == pytest.approx(42.5, abs=0.01)
    far = loops["far"]  # friendlyPos clamps to the lane end
    assert far.s_m + far.length_m == pytest.approx(lanes["B1C1_0"].length, abs=0.01)
    # RSUs: one per junction the loop's section leaves, at the junction
    rsus = {r.id: r for r in db.rsus}
    assert sorted(rsus) == ["rsu_A0", "rsu_A1", "rsu_B1"]
    assert sorted(rsus["rsu_A1"].loop_ids) == ["instA", "loopA"]
    assert rsus["rsu_B1"].position == (200.0, 200.0)
    assert {loop.rsu_id for loop in db.loops if loop.section_id == "B1C1"} == {"rsu_B1"}


def test_fcd_positions_project_to_sumos_lane(sumo_run: SumoRun) -> None:
    """SUMO's FCD (front bumper on the lane) projected with the index: same lane for >= 99 % of the samples."""
    index = RoadIndex.build(sumo_run.db)
    on_road = [r for r in sumo_run.fcd if not r[6].startswith(":")]
    assert len(on_road) > 500
    same_lane = close_s = 0
    for _t, _veh, x, y, angle, pos, lane in on_road:
        proj = index.project(x, y, _vehicles_heading(angle))
        if proj is not None and proj.lane_id == lane:
            same_lane += 1
            close_s += abs(proj.s_m - pos) < 0.05  # grid lanes start where the section starts
    assert same_lane / len(on_road) >= 0.99
    assert close_s / len(on_road) >= 0.99


def test_fcd_on_a_left_hand_network(work: Path, nets: dict[str, Path], dbs: dict[str, RoadDatabase]) -> None:
    """Left-hand traffic, 3 lanes: SUMO's lane 0 is the leftmost; projections still find SUMO's lane IDs."""
    (work / "routes.rou.xml").write_text(ROUTES)
    _run(
        "sumo", "-n", str(nets["lefthand"]), "-r", "routes.rou.xml", "--end", "60", "--step-length", "0.5",
        "--fcd-output", "fcd_lh.xml", "--no-step-log", "true", cwd=work,
    )  # fmt: skip
    index = RoadIndex.build(dbs["lefthand"])
    rows = [v for ts in ET.parse(work / "fcd_lh.xml").getroot() for v in ts if not v.attrib["lane"].startswith(":")]
    assert len(rows) > 300
    hits = 0
    for v in rows:
        x, y, angle = float(v.attrib["x"]), float(v.attrib["y"]), float(v.attrib["angle"])
        proj = index.project(x, y, _vehicles_heading(angle))
        hits += proj is not None and proj.lane_id == v.attrib["lane"]
    assert hits / len(rows) >= 0.99
    assert {v.attrib["lane"][-1] for v in rows} == {"0", "1", "2"}


def test_fcd_inside_junctions_lies_on_connection_paths(sumo_run: SumoRun) -> None:
    """Vehicles on SUMO's internal lanes (``:<junction>_<n>_<i>``) drive along our connection paths."""
    paths = {i.id: [np.array(c.path) for c in i.connections if len(c.path) >= 2] for i in sumo_run.db.intersections}
    inside = [r for r in sumo_run.fcd if r[6].startswith(":")]
    assert len(inside) > 20
    far = []
    for t, veh, x, y, _angle, _pos, lane in inside:
        junction = lane[1:].rsplit("_", 2)[0]
        d = min(_distance_to_polyline(np.array([x, y]), p) for p in paths[junction])
        if d > 0.05:
            far.append((t, veh, lane, x, y, d))
    assert far == []


def _distance_to_polyline(p: np.ndarray, line: np.ndarray) -> float:
    a, d = line[:-1], np.diff(line, axis=0)
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0.0, 1.0)
    return float(np.min(np.hypot(*(a + t[:, None] * d - p).T)))


def test_instant_loop_actuations_match_loop_positions(sumo_run: SumoRun) -> None:
    """When SUMO reports a front bumper entering an instant loop, our projected FCD crosses the loop's s_m."""
    index = RoadIndex.build(sumo_run.db)
    loops = {loop.id: loop for loop in sumo_run.db.loops}
    track: dict[str, list[tuple[float, float, float, float]]] = {}
    for t, veh, x, y, angle, _pos, _lane in sumo_run.fcd:
        track.setdefault(veh, []).append((t, x, y, angle))
    events = sumo_run.instant
    assert len(events) >= 3
    for loop_id, t_enter, veh in events:
        loop = loops[loop_id]
        before = [r for r in track[veh] if r[0] <= t_enter][-1]
        after = next(r for r in track[veh] if r[0] >= t_enter)
        s_before = index.project_many(np.array([[before[1], before[2]]]), loop.section_id)[0][0]
        s_after = index.project_many(np.array([[after[1], after[2]]]), loop.section_id)[0][0]
        assert s_before <= loop.s_m + 0.01 <= s_after + 0.02, (loop_id, veh, t_enter, s_before, s_after)


# -- command line --------------------------------------------------------------------------------------------------


def _cvis(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).parent / "cvis"
    cmd = [str(exe), *args] if exe.exists() else [sys.executable, "-m", "cvis.cli", *args]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120)


def test_cli_import_then_validate(work: Path, nets: dict[str, Path], sumo_run: SumoRun) -> None:
    from road_db.formats.json import load_road_db

    out = work / "cli_db.json"
    proc = _cvis("roaddb", "import-sumo", str(nets["grid"]), "--loops", "det.add.xml", "-o", str(out), cwd=work)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"wrote {out}: 24 sections, 48 lanes, 9 intersections")
    assert load_road_db(out) == sumo_run.db  # what the CLI wrote is what the importer returns
    proc = _cvis("roaddb", "validate", str(out), cwd=work)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_cli_rejects_a_detector_on_an_unknown_lane(work: Path, nets: dict[str, Path]) -> None:
    (work / "bad.add.xml").write_text(
        '<additional>\n  <e1Detector id="x" lane="Z9_0" pos="1" file="o"/>\n</additional>'
    )
    out = work / "never.json"
    proc = _cvis("roaddb", "import-sumo", str(nets["grid"]), "--loops", "bad.add.xml", "-o", str(out), cwd=work)
    assert proc.returncode == 2
    assert (
        proc.stderr.strip() == "error: bad.add.xml:2: <e1Detector id=\"x\">: unknown lane 'Z9_0' (not in the network)"
    )
    assert not out.exists()


# -- degenerate lanes netconvert writes ----------------------------------------------------------------------------

SHORT_NODES = """<nodes>
  <node id="A" x="0" y="0"/>
  <node id="B" x="100" y="0"/>
  <node id="C" x="101" y="0"/>
  <node id="D" x="101.3" y="0"/>
  <node id="E" x="200" y="0"/>
</nodes>"""
SHORT_EDGES = """<edges>
  <edge id="AB" from="A" to="B" numLanes="1" speed="{ab_speed}"/>
  <edge id="BC" from="B" to="C" numLanes="1" speed="13.9"/>
  <edge id="CD" from="C" to="D" numLanes="1" speed="13.9"/>
  <edge id="DE" from="D" to="E" numLanes="1" speed="13.9"/>
</edges>"""
"""A straight corridor through priority nodes: netconvert joins the lanes at B with a zero-length internal lane."""


def _short_corridor(work: Path, name: str, ab_speed: str = "13.9") -> Path:
    (work / f"{name}.nod.xml").write_text(SHORT_NODES)
    (work / f"{name}.edg.xml").write_text(SHORT_EDGES.format(ab_speed=ab_speed))
    _run("netconvert", "-n", f"{name}.nod.xml", "-e", f"{name}.edg.xml", "-o", f"{name}.net.xml",
         "--geometry.remove", "false", cwd=work)
    return work / f"{name}.net.xml"


def test_zero_length_internal_lanes_are_accepted(work: Path) -> None:
    net = _short_corridor(work, "short")
    internal = {ln.attrib["id"]: ln.attrib["shape"].split() for e in ET.parse(net).getroot().iter("edge")
                if e.get("function") == "internal" for ln in e}
    assert len(set(internal[":B_0_0"])) == 1  # what netconvert wrote: a lane whose shape is one point, twice
    db = import_sumo(net)
    assert {s.id for s in db.sections} == {"AB", "BC", "CD", "DE"}
    assert validate(db) == []
    conns = {(c.from_lane, c.to_lane): c for i in db.intersections for c in i.connections}
    # every junction here is a point where two lanes meet: no geometry through it
    assert set(conns) == {("AB_0", "BC_0"), ("BC_0", "CD_0"), ("CD_0", "DE_0")}
    assert all(c.path == [] for c in conns.values())


def test_a_lane_with_speed_zero_has_no_speed_limit(work: Path) -> None:
    net = _short_corridor(work, "speed0", ab_speed="0")
    (lane,) = [ln for e in ET.parse(net).getroot().iter("edge") if e.get("id") == "AB" for ln in e]
    assert float(lane.attrib["speed"]) == 0.0  # netconvert accepts it (with a warning)
    db = import_sumo(net)
    sections = {s.id: s for s in db.sections}
    assert sections["AB"].lanes[0].speed_limit_mps is None
    assert sections["AB"].speed_limit_mps == pytest.approx(13.89)  # the schema's default: a section always has one
    assert sections["BC"].lanes[0].speed_limit_mps == pytest.approx(13.9)
    assert sections["BC"].speed_limit_mps == pytest.approx(13.9)
    assert validate(db) == []
