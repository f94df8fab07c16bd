"""SUMO ``.net.xml`` reader: the parts of a SUMO network the importer needs, as plain dataclasses (pure).

Reads normal edges with their lanes (shape, width, length, permissions, ``stopOffset``), internal lanes (for
connection geometry), junctions, connections (with the ``via`` chains of internal lanes) and ``tlLogic``
programs. Coordinates are SUMO's network coordinates, metres. The conversion to database models is in
:mod:`road_db.formats.sumo_roads`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

from road_db.formats import sumo_geom as geom
from road_db.formats.sumo_geom import F64
from road_db.formats.sumo_xml import XmlDoc

DEFAULT_LANE_WIDTH_M = 3.2
"""SUMO's default lane width (``SUMO_const_laneWidth``)."""

MAX_COORD_M = 1e8
"""Largest coordinate magnitude the database accepts (:class:`road_db.models.Section` enforces the same)."""
SKIPPED_FUNCTIONS = frozenset({"internal", "walkingarea", "crossing", "connector"})
"""Edge functions that are not road sections (``internal`` lanes are kept aside for connection paths)."""


@dataclass(frozen=True, slots=True)
class SumoLane:
    sumo_id: str
    id: str
    index: int
    width_m: float
    length_m: float
    """SUMO's ``length`` attribute: positions on the lane (detector ``pos``) are in these metres."""
    speed_mps: float
    shape: F64
    passenger: bool
    elem: ET.Element


@dataclass(frozen=True, slots=True)
class SumoEdge:
    sumo_id: str
    id: str
    from_node: str
    to_node: str
    lanes: tuple[SumoLane, ...]
    stop_offset_m: float
    elem: ET.Element


@dataclass(frozen=True, slots=True)
class SumoConnection:
    from_edge: str
    to_edge: str
    from_lane: int
    to_lane: int
    via: str | None
    dir: str
    tl: str | None
    link_index: int | None
    state: str
    elem: ET.Element


@dataclass(frozen=True, slots=True)
class SumoJunction:
    sumo_id: str
    id: str
    type: str
    x_m: float
    y_m: float
    elem: ET.Element


@dataclass(frozen=True, slots=True)
class SumoTlLogic:
    sumo_id: str
    offset_s: float
    phases: tuple[tuple[float, str], ...]
    """(duration s, state string) per phase."""
    elem: ET.Element


@dataclass(frozen=True)
class SumoNet:
    """What the importer reads from a ``.net.xml``: normal and internal edges, junctions, connections, TLS."""

    doc: XmlDoc
    location: dict[str, str]
    lefthand: bool
    """Left-hand traffic: SUMO's lane 0 is then the leftmost lane."""
    edges: dict[str, SumoEdge]
    """Normal edges by SUMO ID (including those without passenger lanes)."""
    internal_lanes: dict[str, SumoLane]
    junctions: dict[str, SumoJunction]
    connections: list[SumoConnection]
    tl_logics: dict[str, SumoTlLogic]
    next_via: dict[str, str | None]
    """Internal lane ID -> the next internal lane of its via chain (None: the chain ends there)."""


# ---------------------------------------------------------------------------------------------------------------
# Parsing


def _allows_passenger(elem: ET.Element) -> bool:
    allow = elem.get("allow")
    if allow is not None:
        classes = set(allow.split())
        return "passenger" in classes or "all" in classes
    disallow = set((elem.get("disallow") or "").split())
    return not ({"passenger", "all"} & disallow)


def _stop_offset_m(doc: XmlDoc, elem: ET.Element) -> float:
    """The passenger-car ``stopOffset`` of an edge or lane (0 if none)."""
    for so in elem.findall("stopOffset"):
        classes = set((so.get("vClasses") or "all").split())
        exceptions = set((so.get("exceptions") or "").split())
        if ("all" in classes or "passenger" in classes) and "passenger" not in exceptions:
            return doc.float_attr(so, "value", 0.0)
    return 0.0


def _parse_lane(doc: XmlDoc, elem: ET.Element, internal: bool = False) -> SumoLane:
    """One ``<lane>``. A normal lane must have a shape of positive length; an ``internal`` (junction) lane may be
    degenerate (netconvert writes zero-length internal lanes, e.g. ``shape="100,-1.6 100,-1.6"``, where two
    straight edges meet): it only contributes its points to connection paths."""
    sid = doc.req(elem, "id")
    width = doc.float_attr(elem, "width", DEFAULT_LANE_WIDTH_M)
    if width <= 0.0:  # SUMO writes -1 for "default" in some versions
        width = DEFAULT_LANE_WIDTH_M
    raw = doc.shape_attr(elem)
    for x, y in raw:
        if not (abs(x) < MAX_COORD_M and abs(y) < MAX_COORD_M):  # also rejects nan/inf
            raise doc.error(elem, f"lane shape point ({x}, {y}) is not finite or is beyond {MAX_COORD_M:g} m")
    shape = geom.as_line(raw)
    if len(shape) < 2 and not internal:
        raise doc.error(elem, "lane shape has zero length")
    return SumoLane(
        sumo_id=sid,
        id=doc.db_id(elem, sid),
        index=doc.int_attr(elem, "index"),
        width_m=width,
        length_m=doc.float_attr(elem, "length"),
        speed_mps=doc.float_attr(elem, "speed"),
        shape=shape,
        passenger=_allows_passenger(elem),
        elem=elem,
    )


def parse_net(doc: XmlDoc) -> SumoNet:
    """Read the parts of a SUMO network the importer uses; a file that is not a SUMO net raises."""
    root = doc.root
    if root.tag != "net":
        raise doc.error(root, "not a SUMO network: the root element must be <net> (is this a .net.xml file?)")
    loc = root.find("location")
    edges: dict[str, SumoEdge] = {}
    internal: dict[str, SumoLane] = {}
    for e in root.iter("edge"):
        sid = doc.req(e, "id")
        function = e.get("function", "normal")
        is_internal = function == "internal"
        lanes = tuple(sorted((_parse_lane(doc, le, is_internal) for le in e.findall("lane")),
                             key=lambda ln: ln.index))
        if not lanes:
            raise doc.error(e, "edge has no <lane>")
        if [ln.index for ln in lanes] != list(range(len(lanes))):
            raise doc.error(e, f"lane indices {[ln.index for ln in lanes]} are not 0..{len(lanes) - 1}")
        if is_internal:
            internal.update((ln.sumo_id, ln) for ln in lanes)
            continue
        if function in SKIPPED_FUNCTIONS:
            continue
        if sid in edges:
            raise doc.error(e, f"duplicate edge ID {sid!r}")
        edges[sid] = SumoEdge(
            sumo_id=sid,
            id=doc.db_id(e, sid),
            from_node=doc.req(e, "from"),
            to_node=doc.req(e, "to"),
            lanes=lanes,
            stop_offset_m=_stop_offset_m(doc, e),
            elem=e,
        )
    if not edges:
        raise doc.error(root, "the network has no normal edges")
    junctions: dict[str, SumoJunction] = {}
    for j in root.iter("junction"):
        jid = doc.req(j, "id")
        junctions[jid] = SumoJunction(
            sumo_id=jid,
            id=doc.db_id(j, jid),
            type=j.get("type", "priority"),
            x_m=doc.float_attr(j, "x"),
            y_m=doc.float_attr(j, "y"),
            elem=j,
        )
    connections = [_parse_connection(doc, c) for c in root.iter("connection")]
    tls: dict[str, SumoTlLogic] = {}
    for t in root.iter("tlLogic"):
        tid = doc.req(t, "id")
        if tid in tls:
            continue  # several programs: the first one in the file is used
        phases = tuple((doc.float_attr(p, "duration"), doc.req(p, "state")) for p in t.findall("phase"))
        if not phases:
            raise doc.error(t, "traffic light program has no <phase>")
        if any(d < 0.0 for d, _ in phases) or sum(d for d, _ in phases) <= 0.0:
            raise doc.error(t, "traffic light program has a negative phase duration or a zero cycle")
        tls[tid] = SumoTlLogic(sumo_id=tid, offset_s=doc.float_attr(t, "offset", 0.0), phases=phases, elem=t)
    next_via: dict[str, str | None] = {}
    for c in connections:
        if c.from_edge.startswith(":"):
            next_via.setdefault(f"{c.from_edge}_{c.from_lane}", c.via)
    return SumoNet(
        doc=doc,
        location=dict(loc.attrib) if loc is not None else {},
        lefthand=root.get("lefthand", "false").lower() in ("true", "1", "yes", "on", "x"),
        edges=edges,
        internal_lanes=internal,
        junctions=junctions,
        connections=connections,
        tl_logics=tls,
        next_via=next_via,
    )


def _parse_connection(doc: XmlDoc, c: ET.Element) -> SumoConnection:
    tl = c.get("tl")
    return SumoConnection(
        from_edge=doc.req(c, "from"),
        to_edge=doc.req(c, "to"),
        from_lane=doc.int_attr(c, "fromLane"),
        to_lane=doc.int_attr(c, "toLane"),
        via=c.get("via"),
        dir=c.get("dir", "s"),
        tl=tl,
        link_index=doc.int_attr(c, "linkIndex") if tl is not None and c.get("linkIndex") is not None else None,
        state=c.get("state", "M"),
        elem=c,
    )
