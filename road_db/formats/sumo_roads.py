"""SUMO network (as read by :mod:`road_db.formats.sumo_net`) -> sections, intersections, signal plans (pure).

Frames and units: SUMO's network coordinates (metres, x east, y north after SUMO's ``netOffset``) are used
unchanged as the database's local metric frame, so positions compare directly with SUMO outputs (FCD traces).

Mapping
-------
* **Sections** are SUMO's normal edges (``function`` other than internal/walkingarea/crossing/connector) that
  allow passenger cars on at least one lane; section ID = edge ID, lane ID = SUMO lane ID (``<edge>_<index>``,
  index 0 rightmost), both through :func:`~road_db.formats.sumo_xml.db_id` (identity unless the ID has ``#``,
  ``/``, ...). Lanes that do not allow passenger cars (sidewalks, bike lanes) are left out, keeping the SUMO
  index of the others. In **left-hand** networks (``<net lefthand="true">``) SUMO's lane 0 is the leftmost
  lane; the schema's ``index`` counts from the right, so there ``index`` = (lanes - 1 - SUMO index) while the
  lane IDs stay SUMO's (``e_0`` is then the lane with the highest ``index``).
* **Reference line**: computed from the lane shapes, never from the edge's ``shape`` attribute (that one runs
  into the junctions and its lateral meaning depends on ``spreadType``). It is the centre between the right
  border of the rightmost kept lane and the left border of the leftmost kept lane, taken point by point between
  the two outermost lane shapes (resampled at common length fractions if their vertices differ). Lane
  ``centre_offset_m`` is the mean signed lateral distance of the lane shape from that line; width is the lane's
  ``width`` (default 3.2 m, SUMO's default).
* **Speed limits** (m/s): a lane's is SUMO's lane ``speed``; ``speed="0"`` (which netconvert accepts with a
  warning) means no limit (``speed_limit_mps`` None). A section's is the highest of its kept lanes' limits; when
  none of them has one, the schema's default (:class:`~road_db.models.Section`, 13.89 m/s) is used, since a section
  always has a speed limit (the simulated world plans its speeds from it; the SUMO co-simulation does not use it:
  there SUMO drives).
* **Stop line** (``stop_line_s_m`` = section length minus any passenger ``stopOffset``: SUMO lanes end at the
  stop line) when the edge ends at a signalised junction (``traffic_light*`` except ``_unregulated``), at a
  right-before-left, left-before-right or all-way-stop junction, or at another junction (priority, ...) where
  none of the edge's connections has the right of way (state ``M``; zipper ``Z`` excepted): a minor road.
* **Intersections**: every junction except types internal/dead_end that a section enters or leaves; kind
  signalised for ``traffic_light*``, priority otherwise. Connections between kept lanes become
  :class:`~road_db.models.Connection`: turn from ``dir``, ``signal_group`` ``"<tl>:<linkIndex>"``, path = the
  concatenated shapes of the internal lanes on the ``via`` chain (from the from-lane's end to the to-lane's
  start); without internal lanes, the straight line between the two lane ends.
* **Signal plans** from the ``tlLogic`` that controls the junction's connections (the first program in the file
  if there are several; if one junction's links belong to several TLS, the one with most links, the others'
  connections keep no signal group): cycle = sum of the phase durations (for actuated programs, the nominal
  ``duration``), ``offset_s`` = SUMO's ``offset`` (same convention: green while ``(t - offset) mod cycle`` is in
  the window; a window with start > end wraps). A link's green windows are where its state character is ``G``
  or ``g``; a window that wraps around the cycle end is joined into one; if a link is green in several disjoint
  windows, the **longest** is kept (the schema has one window per group). A tl-controlled link that is never
  green is not a legal movement and gets no connection.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass

import numpy as np

from road_db.formats import sumo_geom as geom
from road_db.formats.sumo_geom import F64
from road_db.formats.sumo_net import SumoConnection, SumoEdge, SumoJunction, SumoLane, SumoNet, SumoTlLogic
from road_db.models import Connection, Intersection, IntersectionKind, Lane, LocalFrame, Point, Section, SignalPlan

NON_INTERSECTION_TYPES = frozenset({"internal", "dead_end"})
ALL_YIELD_TYPES = frozenset({"right_before_left", "left_before_right", "allway_stop"})
"""Junction types where every approach has a stop line."""
TURNS = {
    "s": "straight", "t": "uturn", "T": "uturn", "l": "left", "L": "left", "r": "right", "R": "right",
    "invalid": "straight",
}  # fmt: skip
"""SUMO ``dir`` -> our turn (partial left/right count as left/right; ``invalid`` as straight)."""

_OFFSET_SAMPLE_STEP_M = 1.0
_OFFSET_MAX_SAMPLES = 4096  # per lane: the spacing grows beyond 1 m for lanes longer than this


@dataclass(frozen=True, slots=True)
class LaneRef:
    """A kept SUMO lane: its section and the geometry needed to place detectors on it."""

    section_id: str
    lane: SumoLane
    from_junction: str
    """SUMO ID of the junction the lane's edge leaves."""


@dataclass(frozen=True)
class ConvertedNet:
    frame: LocalFrame
    sections: list[Section]
    intersections: list[Intersection]
    ref_lines: dict[str, F64]
    """Section ID -> reference line."""
    lanes: dict[str, LaneRef]
    """SUMO lane ID -> kept lane."""
    dropped_lanes: dict[str, str]
    """SUMO lane ID -> why it is not in the database (internal lane, no passenger cars, ...)."""
    junction_positions: dict[str, tuple[str, Point]]
    """SUMO junction ID -> (intersection ID, position) for junctions that became intersections."""


# ---------------------------------------------------------------------------------------------------------------
# Geometry


def reference_line(lanes: list[SumoLane], all_lanes: tuple[SumoLane, ...]) -> F64:
    """The centre between the outer borders of ``lanes[0]`` and ``lanes[-1]`` (each on its side away from the other).

    ``lanes`` are the kept lanes in SUMO index order (``lanes[0]`` is the rightmost one, or the leftmost in a
    left-hand network: the construction does not depend on which); ``all_lanes`` all lanes of the edge (widths
    of dropped lanes in between count for the lateral spacing).
    """
    first, last = lanes[0], lanes[-1]
    if first is last:
        return first.shape
    between = [ln for ln in all_lanes if first.index < ln.index < last.index]
    spacing_m = first.width_m / 2.0 + sum(ln.width_m for ln in between) + last.width_m / 2.0
    # fraction of the way from the first lane's centre to the last one's where the centre of the borders lies
    t = 0.5 + (last.width_m - first.width_m) / (4.0 * spacing_m)
    a, b = first.shape, last.shape
    if len(a) != len(b):
        fr = np.unique(np.concatenate([geom.vertex_fractions(a), geom.vertex_fractions(b)]))
        a, b = geom.resample_fractions(a, fr), geom.resample_fractions(b, fr)
    return geom.as_line([(float(x), float(y)) for x, y in a + t * (b - a)])


def mean_offset_m(ref: F64, shape: F64) -> float:
    """Mean signed lateral distance (left +) of a lane shape from the reference line, ignoring end overhangs."""
    n = min(max(int(geom.length_m(shape) / _OFFSET_SAMPLE_STEP_M), 8), _OFFSET_MAX_SAMPLES)
    pts = geom.points_at(shape, np.linspace(0.0, geom.length_m(shape), n + 1))
    s, off = geom.project(ref, pts)
    inner = (s > 1e-6) & (s < geom.length_m(ref) - 1e-6)
    return float(np.mean(off[inner] if np.any(inner) else off))


def _path(net: SumoNet, conn: SumoConnection, from_lane: SumoLane, to_lane: SumoLane) -> list[Point]:
    """Geometry through the junction: the internal lanes of the ``via`` chain, joined."""
    doc = net.doc
    if conn.via is None:
        a, b = from_lane.shape[-1], to_lane.shape[0]
        return [] if float(np.hypot(*(b - a))) < 0.01 else [(float(a[0]), float(a[1])), (float(b[0]), float(b[1]))]
    pts: list[Point] = []
    via: str | None = conn.via
    seen: set[str] = set()
    while via is not None:
        if via in seen:
            raise doc.error(conn.elem, f"the via chain loops at internal lane {via!r}")
        seen.add(via)
        lane = net.internal_lanes.get(via)
        if lane is None:
            raise doc.error(conn.elem, f"via refers to unknown internal lane {via!r}")
        for x, y in lane.shape:
            p = (float(x), float(y))
            if not pts or np.hypot(p[0] - pts[-1][0], p[1] - pts[-1][1]) > 1e-6:
                pts.append(p)
        via = net.next_via.get(via)
    return pts if len(pts) >= 2 else []


# ---------------------------------------------------------------------------------------------------------------
# Signal plans


def green_windows_s(phases: tuple[tuple[float, str], ...], link_index: int) -> list[tuple[float, float]]:
    """Disjoint green windows ``(start, end)`` of one link within the cycle, seconds; a window that wraps
    around the cycle end is returned joined, with ``end > cycle`` (the plan stores it as ``start > end``)."""
    windows: list[list[float]] = []
    t = 0.0
    for duration, state in phases:
        green = state[link_index] in "Gg"
        if green:
            if windows and abs(windows[-1][1] - t) < 1e-9:
                windows[-1][1] = t + duration
            else:
                windows.append([t, t + duration])
        t += duration
    cycle = t
    if len(windows) >= 2 and windows[0][0] < 1e-9 and abs(windows[-1][1] - cycle) < 1e-9:
        first = windows.pop(0)
        windows[-1][1] = cycle + first[1]
    return [(w[0], w[1]) for w in windows]


def _signal_plan(net: SumoNet, tl: SumoTlLogic, link_indices: set[int]) -> SignalPlan:
    doc = net.doc
    cycle = sum(d for d, _ in tl.phases)
    groups: dict[str, tuple[float, float]] = {}
    for idx in sorted(link_indices):
        for _, state in tl.phases:
            if idx >= len(state):
                raise doc.error(tl.elem, f"phase state {state!r} has no character for linkIndex {idx}")
        windows = green_windows_s(tl.phases, idx)
        if not windows:
            continue  # never green: the group has no window
        start, end = max(windows, key=lambda w: w[1] - w[0])
        if end > cycle + 1e-9:
            end -= cycle  # wraps around the cycle end: the schema writes it as start > end
        groups[f"{doc.db_id(tl.elem, tl.sumo_id)}:{idx}"] = (start, end)
    return SignalPlan(cycle_s=cycle, offset_s=tl.offset_s, green_windows_s=groups)


# ---------------------------------------------------------------------------------------------------------------
# Conversion


def _has_stop_line(junction: SumoJunction | None, conns: list[SumoConnection]) -> bool:
    if junction is None:
        return False
    if junction.type.startswith("traffic_light"):
        return junction.type != "traffic_light_unregulated"
    if junction.type in NON_INTERSECTION_TYPES or not conns:
        return False
    if junction.type in ALL_YIELD_TYPES:
        return True
    return not any(c.state in ("M", "Z") for c in conns)


def _lane(edge: SumoEdge, index: int) -> SumoLane | None:
    return edge.lanes[index] if 0 <= index < len(edge.lanes) else None


def _frame(net: SumoNet) -> LocalFrame:
    loc = net.location
    src = net.doc.source.rsplit("/", 1)[-1]
    desc = f"SUMO network coordinates of {src}, metres (x east, y north)"
    if loc.get("projParameter", "!") != "!":
        desc += f"; SUMO netOffset {loc.get('netOffset', '0,0')}, projection {loc['projParameter']!r}"
    return LocalFrame(description=desc)


def _sections(net: SumoNet) -> tuple[list[Section], dict[str, F64], dict[str, LaneRef], dict[str, str]]:
    doc = net.doc
    conns_by_edge: dict[str, list[SumoConnection]] = defaultdict(list)
    for c in net.connections:
        conns_by_edge[c.from_edge].append(c)
    sections: list[Section] = []
    ref_lines: dict[str, F64] = {}
    lanes: dict[str, LaneRef] = {}
    dropped: dict[str, str] = {lid: "it is an internal (junction) lane" for lid in net.internal_lanes}
    for edge in net.edges.values():
        kept = [ln for ln in edge.lanes if ln.passenger]
        for ln in edge.lanes:
            if not ln.passenger:
                dropped[ln.sumo_id] = (
                    "it does not allow passenger cars" if kept else "its edge allows no passenger cars"
                )
        if not kept:
            continue
        ref = geom.as_line([geom.rounded_point(p) for p in reference_line(kept, edge.lanes)])
        if len(ref) < 2:
            raise doc.error(edge.elem, "edge has a zero-length reference line")
        length = geom.length_m(ref)
        db_lanes = [
            doc.model(
                ln.elem,
                Lane,
                id=ln.id,
                index=len(edge.lanes) - 1 - ln.index if net.lefthand else ln.index,
                width_m=ln.width_m,
                centre_offset_m=round(mean_offset_m(ref, ln.shape), 3),
                speed_limit_mps=ln.speed_mps if ln.speed_mps > 0.0 else None,
            )
            for ln in kept
        ]
        db_lanes.sort(key=lambda lane: lane.index)
        limits_mps = [ln.speed_mps for ln in kept if ln.speed_mps > 0.0]
        section_limit = {"speed_limit_mps": max(limits_mps)} if limits_mps else {}  # none: the schema's default
        stop = None
        if _has_stop_line(net.junctions.get(edge.to_node), conns_by_edge.get(edge.sumo_id, [])):
            stop = round(max(0.0, length - edge.stop_offset_m), 3)
        sections.append(
            doc.model(
                edge.elem,
                Section,
                id=edge.id,
                name=edge.elem.get("name", ""),
                centreline=[geom.rounded_point(p) for p in ref],
                lanes=db_lanes,
                stop_line_s_m=stop,
                **section_limit,
            )
        )
        ref_lines[edge.id] = ref
        for ln in kept:
            lanes[ln.sumo_id] = LaneRef(section_id=edge.id, lane=ln, from_junction=edge.from_node)
    return sections, ref_lines, lanes, dropped


def _intersection(
    net: SumoNet, junction: SumoJunction, conns: list[tuple[SumoConnection, SumoEdge, SumoLane, SumoEdge, SumoLane]]
) -> Intersection:
    doc = net.doc
    tl_counts = Counter(c.tl for c, *_ in conns if c.tl is not None and c.link_index is not None)
    tl_logic: SumoTlLogic | None = None
    for tl_id, _ in tl_counts.most_common():
        if tl_id in net.tl_logics:
            tl_logic = net.tl_logics[tl_id]
            break
    plan = None
    if tl_logic is not None:
        indices = {c.link_index for c, *_ in conns if c.tl == tl_logic.sumo_id and c.link_index is not None}
        plan = _signal_plan(net, tl_logic, indices)
    out: list[Connection] = []
    for c, fe, fl, te, tl in conns:
        group = None
        if plan is not None and tl_logic is not None and c.tl == tl_logic.sumo_id and c.link_index is not None:
            group = f"{doc.db_id(tl_logic.elem, tl_logic.sumo_id)}:{c.link_index}"
            if group not in plan.green_windows_s:
                continue  # never green: not a legal movement
        turn = TURNS.get(c.dir)
        if turn is None:
            raise doc.error(c.elem, f"unknown connection dir={c.dir!r} (expected one of {sorted(TURNS)})")
        out.append(
            doc.model(
                c.elem,
                Connection,
                from_section=fe.id,
                from_lane=fl.id,
                to_section=te.id,
                to_lane=tl.id,
                path=[geom.rounded_point(p) for p in _path(net, c, fl, tl)],
                signal_group=group,
                turn=turn,
            )
        )
    kind = IntersectionKind.SIGNALISED if junction.type.startswith("traffic_light") else IntersectionKind.PRIORITY
    return doc.model(
        junction.elem,
        Intersection,
        id=junction.id,
        kind=kind,
        position=geom.rounded_point((junction.x_m, junction.y_m)),
        connections=out,
        signal_plan=plan,
    )


def convert_net(net: SumoNet) -> ConvertedNet:
    """Sections, intersections (with connections and signal plans) and the lookups detectors need."""
    sections, ref_lines, lanes, dropped = _sections(net)
    kept_edges = {e.sumo_id: e for e in net.edges.values() if e.id in ref_lines}
    touched = {e.from_node for e in kept_edges.values()} | {e.to_node for e in kept_edges.values()}
    by_junction: dict[str, list[tuple[SumoConnection, SumoEdge, SumoLane, SumoEdge, SumoLane]]] = defaultdict(list)
    for c in net.connections:
        fe, te = kept_edges.get(c.from_edge), kept_edges.get(c.to_edge)
        if fe is None or te is None:
            continue
        fl, tl = _lane(fe, c.from_lane), _lane(te, c.to_lane)
        if fl is None or tl is None:
            raise net.doc.error(c.elem, f"fromLane {c.from_lane} / toLane {c.to_lane}: no such lane")
        if fl.passenger and tl.passenger:
            by_junction[fe.to_node].append((c, fe, fl, te, tl))
    intersections: list[Intersection] = []
    positions: dict[str, tuple[str, Point]] = {}
    for j in net.junctions.values():
        if j.type in NON_INTERSECTION_TYPES or j.sumo_id not in touched:
            continue
        inter = _intersection(net, j, by_junction.get(j.sumo_id, []))
        intersections.append(inter)
        positions[j.sumo_id] = (inter.id, geom.rounded_point((j.x_m, j.y_m)))
    return ConvertedNet(
        frame=_frame(net),
        sections=sections,
        intersections=intersections,
        ref_lines=ref_lines,
        lanes=lanes,
        dropped_lanes=dropped,
        junction_positions=positions,
    )
