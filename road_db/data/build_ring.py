"""Generator of the load-test database ``ring.json`` (run once; the committed JSON is the source of truth).

    .venv/bin/python road_db/data/build_ring.py        # rewrites road_db/data/ring.json

A **ring road** that carries a few hundred cars for as long as a load test lasts (cars drive round it, nobody has
to leave): ``cvis loadtest --road-db road_db/data/ring.json``. Local frame: x east, y north, metres.

* Ring Rd: a rounded rectangle (straight sides :data:`LX_M` east-west and :data:`LY_M` north-south, corner radius
  :data:`CORNER_R_M`; median from (0, 0) heading east), two-way, :data:`RING_LANES` lanes of 3.5 m per direction.
  The counter-clockwise carriageway (``ccw_<k>_<part>``, stretch ``k`` from junction ``J<k>``) has its lanes outside
  the median, the clockwise one (``cw_<k>_<part>``) inside; each directed section's reference line is the median,
  lanes to its right, lane 0 rightmost (SUMO).
* Eight signalised intersections ``J1`` .. ``J8``, four on the south side (x = 640, 1280, 1920, 2560) and four
  on the north side, with 40 m x 40 m boxes; a cross street at each (2 lanes per direction, 100 m arms
  ``j<k>_ext_*`` away from the ring, ``j<k>_int_*`` into the ring's interior). Straight connections from every
  lane, a left turn from the leftmost lane, a right turn from lane 0 (arcs of radius <= 20 m). Signals: cycle
  80 s, ``main`` (ring straight and right) 0-36 s, ``main_left`` 39-49 s, ``cross`` 52-76 s, every intersection
  at offset 0.
* Between two junctions the carriageways are cut into sections (continuations ``M<k>_<p>``, lane i to lane i): half
  way along each link, and every :data:`STATION_M` m round the east and west ends. So every section has one loop
  row, 5 m after its start, on every lane (an OBU's start hint names a section and lane): rows leaving a junction
  are owned by its RSU ``rsu_J<k>``; the mid-block rows by the RSU at the link's western end, or ``rsu_E`` /
  ``rsu_W`` round the ends. (Many rows: every row is a place where cars of the load scenario can start, see
  :mod:`sim.load_streams`.)
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

from road_db.data.build_corridor import Builder, lanes, r6
from road_db.formats.json import save_road_db
from road_db.models import (
    Connection,
    GeodeticOrigin,
    Intersection,
    IntersectionKind,
    LocalFrame,
    Loop,
    Point,
    RoadDatabase,
    Rsu,
    SignalPlan,
)

LX_M = 3200.0
LY_M = 400.0
CORNER_R_M = 80.0
RING_LANES = 4
CROSS_LANES = 2
BOX_HALF_M = 20.0
ARM_M = 100.0
JUNCTION_X_M = (640.0, 1280.0, 1920.0, 2560.0)
STATION_M = 280.0
LOOP_S_M = 5.0
LOOP_LEN_M = 2.0
RING_SPEED_MPS = 16.67
CROSS_SPEED_MPS = 11.11
ARC_STEP_M = 1.5

_Q = math.pi / 2.0
_ARC_M = CORNER_R_M * _Q
PERIMETER_M = 2.0 * (LX_M + LY_M) + 4.0 * _ARC_M
"""Length of the median, m."""


def median(u_m: float) -> tuple[float, float, float]:
    """(x, y, heading) of the median at arc length ``u_m`` counter-clockwise from (0, 0) (heading east)."""
    u = u_m % PERIMETER_M
    r = CORNER_R_M
    pieces = (("line", LX_M, (0.0, 0.0), 0.0), ("arc", _ARC_M, (LX_M, r), -_Q),
              ("line", LY_M, (LX_M + r, r), _Q), ("arc", _ARC_M, (LX_M, r + LY_M), 0.0),
              ("line", LX_M, (LX_M, 2 * r + LY_M), math.pi), ("arc", _ARC_M, (0.0, r + LY_M), _Q),
              ("line", LY_M, (-r, r + LY_M), -_Q), ("arc", _ARC_M, (0.0, r), math.pi))
    for kind, length, (px, py), ang in pieces:
        if u <= length + 1e-9:
            if kind == "line":
                return px + u * math.cos(ang), py + u * math.sin(ang), ang
            a = ang + u / r  # position angle round the corner centre (px, py)
            return px + r * math.cos(a), py + r * math.sin(a), a + _Q
        u -= length
    raise AssertionError("unreachable")


def _breaks() -> list[float]:
    out, u = [0.0], 0.0
    for length in (LX_M, _ARC_M, LY_M, _ARC_M, LX_M, _ARC_M, LY_M, _ARC_M):
        u += length
        out.append(u)
    return out


def median_polyline(u0_m: float, u1_m: float) -> list[Point]:
    """The median from ``u0_m`` to ``u1_m`` (counter-clockwise, ``u1_m > u0_m``, may pass ``PERIMETER_M``): straight
    parts as their end points, corners densified every ~1.5 m."""
    us = [u0_m]
    for lap in (0.0, PERIMETER_M):
        bs = _breaks()
        for a, b, k in zip(bs, bs[1:], range(8), strict=False):
            a, b = a + lap, b + lap
            if b <= u0_m or a >= u1_m:
                continue
            lo, hi = max(a, u0_m), min(b, u1_m)
            if k % 2 == 1:  # a corner
                n = max(1, math.ceil((hi - lo) / ARC_STEP_M))
                us += [lo + (hi - lo) * i / n for i in range(1, n + 1)]
            else:
                us.append(hi)
    pts: list[Point] = []
    for u in sorted(set(us)):
        p = r6(median(u)[:2])
        if not pts or math.dist(p, pts[-1]) > 1e-3:
            pts.append(p)
    return pts


def junction_u() -> list[float]:
    """Median positions of J1..J6, counter-clockwise order (south side east-going, then north side west-going)."""
    north0 = LX_M + _ARC_M + LY_M + _ARC_M
    return [*JUNCTION_X_M, *(north0 + (LX_M - x) for x in reversed(JUNCTION_X_M))]


def _heading(p0: Point, p1: Point) -> float:
    return math.atan2(p1[1] - p0[1], p1[0] - p0[0])


def _stations(k: int, length_m: float) -> list[float]:
    """Where stretch ``k`` (a junction to the next, counter-clockwise) is cut into sections, m from its start: half
    way along a link, every :data:`STATION_M` round an end."""
    n = 2 * len(JUNCTION_X_M)
    if k in (len(JUNCTION_X_M) - 1, n - 1):
        return [m * STATION_M for m in range(1, int((length_m - 100.0) // STATION_M) + 1)]
    return [length_m / 2.0]


def _owner(k: int) -> str:
    """The RSU of the mid-block rows of stretch ``k``: ``rsu_E`` / ``rsu_W`` round the ends, else the junction at
    the stretch's western end."""
    half, n = len(JUNCTION_X_M), 2 * len(JUNCTION_X_M)
    if k == half - 1:
        return "rsu_E"
    if k == n - 1:
        return "rsu_W"
    return f"rsu_J{k + 1}" if k < half else f"rsu_J{(k + 1) % n + 1}"


def build() -> RoadDatabase:
    b = Builder()
    ju = junction_u()
    n = len(ju)
    pieces: dict[str, list[list[str]]] = {"ccw": [], "cw": []}  # stretch -> its sections in travel order
    cuts: list[list[float]] = []
    intersections: list[Intersection] = []
    for k in range(n):
        u0, u1 = ju[k] + BOX_HALF_M, ju[(k + 1) % n] - BOX_HALF_M + (PERIMETER_M if k == n - 1 else 0.0)
        at = [u0, *(u0 + s for s in _stations(k, u1 - u0)), u1]
        cuts.append(at)
        a, c = f"J{k + 1}", f"J{(k + 1) % n + 1}"
        ccw: list[str] = []
        cw: list[str] = []
        for p, (lo, hi) in enumerate(itertools.pairwise(at), start=1):
            pts = median_polyline(lo, hi)
            q = len(at) - p  # the clockwise pieces run the other way
            b.add(f"ccw_{k + 1}_{p}", f"Ring Rd counter-clockwise, {a} -> {c}, part {p}", pts,
                  lanes(f"ccw_{k + 1}_{p}", RING_LANES), stop=hi == at[-1], speed=RING_SPEED_MPS)
            b.add(f"cw_{k + 1}_{q}", f"Ring Rd clockwise, {c} -> {a}, part {q}", pts[::-1],
                  lanes(f"cw_{k + 1}_{q}", RING_LANES), stop=lo == at[0], speed=RING_SPEED_MPS)
            ccw.append(f"ccw_{k + 1}_{p}")
            cw.insert(0, f"cw_{k + 1}_{q}")
        pieces["ccw"].append(ccw)
        pieces["cw"].append(cw)
        for p in range(1, len(at) - 1):  # the cuts: plain continuations, lane i to lane i
            conns = [Connection(from_section=f"ccw_{k + 1}_{p}", from_lane=f"ccw_{k + 1}_{p}_{i}",
                                to_section=f"ccw_{k + 1}_{p + 1}", to_lane=f"ccw_{k + 1}_{p + 1}_{i}")
                     for i in range(RING_LANES)]
            q = len(at) - 1 - p
            conns += [Connection(from_section=f"cw_{k + 1}_{q}", from_lane=f"cw_{k + 1}_{q}_{i}",
                                 to_section=f"cw_{k + 1}_{q + 1}", to_lane=f"cw_{k + 1}_{q + 1}_{i}")
                      for i in range(RING_LANES)]
            intersections.append(Intersection(id=f"M{k + 1}_{p}", kind=IntersectionKind.CONTINUATION,
                                              position=r6(median(at[p])[:2]), connections=conns))
    loops: list[Loop] = []
    rsus: list[Rsu] = []
    for k in range(n):
        jid = f"J{k + 1}"
        x, y, h = median(ju[k])
        out_dir = (math.sin(h), -math.cos(h))  # the right of the CCW carriageway: away from the ring
        arms = {}
        for arm, sign in (("ext", 1.0), ("int", -1.0)):
            near = (x + sign * BOX_HALF_M * out_dir[0], y + sign * BOX_HALF_M * out_dir[1])
            far = (x + sign * (BOX_HALF_M + ARM_M) * out_dir[0], y + sign * (BOX_HALF_M + ARM_M) * out_dir[1])
            where = "away from the ring" if arm == "ext" else "into the ring"
            b.add(f"j{k + 1}_{arm}_in", f"cross street at {jid}, {where} arm, inbound", [r6(far), r6(near)],
                  lanes(f"j{k + 1}_{arm}_in", CROSS_LANES), stop=True, speed=CROSS_SPEED_MPS)
            b.add(f"j{k + 1}_{arm}_out", f"cross street at {jid}, {where} arm, outbound", [r6(near), r6(far)],
                  lanes(f"j{k + 1}_{arm}_out", CROSS_LANES), stop=False, speed=CROSS_SPEED_MPS)
            arms[arm] = (f"j{k + 1}_{arm}_in", f"j{k + 1}_{arm}_out")
        prev = (k - 1) % n
        approaches = [(pieces["ccw"][prev][-1], "main", "main_left"), (pieces["cw"][k][-1], "main", "main_left"),
                      (arms["ext"][0], "cross", "cross"), (arms["int"][0], "cross", "cross")]
        exits = [pieces["ccw"][k][0], pieces["cw"][prev][0], arms["ext"][1], arms["int"][1]]
        conns = []
        for src, group, left_group in approaches:
            sec = b.sections[src]
            h_in = _heading(sec.centreline[-2], sec.centreline[-1])
            for dst in exits:
                dsec = b.sections[dst]
                turn = (_heading(dsec.centreline[0], dsec.centreline[1]) - h_in + math.pi) % (2 * math.pi) - math.pi
                n_src, n_dst = len(sec.lanes), len(dsec.lanes)
                if abs(turn) < 0.3:
                    conns += [b.connect(src, i, dst, i, "straight", group) for i in range(min(n_src, n_dst))]
                elif abs(turn - _Q) < 0.3:
                    conns.append(b.connect(src, n_src - 1, dst, n_dst - 1, "left", left_group))
                elif abs(turn + _Q) < 0.3:
                    conns.append(b.connect(src, 0, dst, 0, "right", group))
        intersections.append(Intersection(
            id=jid, kind=IntersectionKind.SIGNALISED, position=r6((x, y)), connections=conns,
            signal_plan=SignalPlan(cycle_s=80.0, offset_s=0.0, green_windows_s={
                "main": (0.0, 36.0), "main_left": (39.0, 49.0), "cross": (52.0, 76.0)})))
        own = []
        for out_sid in exits:
            for lane in b.sections[out_sid].lanes:
                loops.append(Loop(id=f"lp_{lane.id}", section_id=out_sid, lane_id=lane.id, s_m=LOOP_S_M,
                                  length_m=LOOP_LEN_M, rsu_id=f"rsu_{jid}"))
                own.append(loops[-1].id)
        rsus.append(Rsu(id=f"rsu_{jid}", position=r6((x, y)), loop_ids=own, range_m=300.0))
    for k in range(n):  # mid-block rows: 5 m into every section that starts at a cut
        owner = _owner(k)
        own = []
        for sid in [*pieces["ccw"][k][1:], *pieces["cw"][k][1:]]:
            for lane in b.sections[sid].lanes:
                loops.append(Loop(id=f"lp_{lane.id}", section_id=sid, lane_id=lane.id, s_m=LOOP_S_M,
                                  length_m=LOOP_LEN_M, rsu_id=owner))
                own.append(loops[-1].id)
        if owner in ("rsu_E", "rsu_W"):
            cx, cy, ch = median((cuts[k][0] + cuts[k][-1]) / 2.0)
            inward = (-math.sin(ch), math.cos(ch))
            rsus.append(Rsu(id=owner, position=r6((cx + 60.0 * inward[0], cy + 60.0 * inward[1])), loop_ids=own,
                            range_m=500.0))
        else:
            i = next(i for i, r in enumerate(rsus) if r.id == owner)
            rsus[i] = rsus[i].model_copy(update={"loop_ids": [*rsus[i].loop_ids, *own]})
    return RoadDatabase(
        name=f"cvis load-test ring (Ring Rd {PERIMETER_M:.0f} m, {n} signalised junctions, {RING_LANES}+{RING_LANES} "
             "lanes)",
        frame=LocalFrame(description="local east-north frame, metres; origin on the ring's median, south side",
                         geodetic_origin=GeodeticOrigin(lat_deg=31.2856, lon_deg=121.2147, alt_m=0.0)),
        sections=list(b.sections.values()),
        intersections=intersections,
        loops=loops,
        rsus=rsus,
    )


if __name__ == "__main__":
    out = Path(__file__).with_name("ring.json")
    save_road_db(build(), out)
    print(f"wrote {out}")
