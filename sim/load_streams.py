"""Traffic streams of the ``load`` scenario derived from a road database's topology (pure: no I/O, no clock).

:func:`sim.load_scenario.load_scenario` uses the bundled corridor's hand-written streams for that database and
these for any other one (``cvis loadtest --road-db``), e.g. the load-test ring ``road_db/data/ring.json``.

Spawn points (where cars appear, at ``SPAWN_BACK_M`` = 30 m before something to cross):

* before a **section's end** (its stop line if it has one): every lane of a section with successors, one stream per
  movement of that lane (straight; at a stop line also right from lane 0 and left from the leftmost lane), at a
  signal departing only while the movement's group will be green on arrival at the stop line
  (:meth:`Stream.departure_ok`);
* before a **mid-block loop** (a loop 30 m or more from its section's start with no other loop on its lane in
  between): a straight stream, departing at any time.

From there a route goes straight on (the same lane index where it can) through every junction until it leaves the
network or is long enough for the whole run (``need_m``, so cars on a ring drive round it for the whole test).

**The start-hint rule** (:func:`cvis.sim_run.start_hints`: an OBU's hint is the section and lane of the first loop
its car crosses, and while acquiring it takes the first lone crossing of any loop there): no loop on the section and
lane of a car's first loop (its **hint key**) may be crossed by another car between that car's departure and its
own crossing, nor within ``ACQ_MARGIN_S`` after it (two crossings within the OBU's 2 s acquisition window are
ambiguous). Below, "a loop" means a hint key.
:class:`Reservations` enforces it with speed bounds only, so it holds whatever the signals and queues do: a car
reaches a loop ``d`` metres down its route no earlier than ``d / v_max`` after departing (``v_max``: 15 m/s, or
0.87 x the route's highest speed limit if more: the load scenario's drivers want at most 1.15 x 12.5 m/s on a
60 km/h road), and crosses its own first loop no later than ``d / v_slow + 1 s`` after (``v_slow``: 0.665 x the
lowest speed limit up to it, at most ``V_SLOW_MPS``: the slowest drivers want 0.7 x the limit; it departs in the
green at 12.5 m/s; 3 s more through a turn). Hence

* a new car may not depart before every earlier car with the same first loop has crossed it (the cars ahead of it
  in its lane), nor reach any loop before the reservation of an earlier car's first crossing there has ended;
* once any car could reach a stream's first loop, that stream closes (for good: there is no upper bound on when
  that car actually passes). On a network with entries (sections nobody drives into) their streams never close;
  on a ring every stream closes after the first wave, within about the time a car needs to reach the next spawn
  point upstream, and the cars placed by then drive round for the whole run.

Units: metres, seconds after the world start (the signal plans at phase 0 then, see :mod:`sim.load_scenario`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from road_db.index import RoadIndex, is_green
from road_db.models import Connection
from sim.route import Route, build_route

__all__ = [
    "ACQ_MARGIN_S",
    "SPAWN_BACK_M",
    "V_MAX_MPS",
    "V_SLOW_MPS",
    "Reservations",
    "Stream",
    "as_follower",
    "derive_streams",
    "follower_route",
    "hint_key",
    "route_crossings",
]

SPAWN_BACK_M = 30.0
V_MAX_MPS = 15.0
"""No car of the load scenario drives faster on a road of 60 km/h or less (module docstring)."""
V_SLOW_MPS = 11.0
"""A car departing in the green reaches its first loop at least this fast on average, on a 60 km/h road."""
ACQ_MARGIN_S = 2.5
"""The OBU's acquisition window (2 s) plus a margin."""
_ARRIVAL_EARLY_S = 0.5
_ARRIVAL_LATE_S = 6.0
_SPEED_MPS = 12.5
_MAX_SECTIONS = 400


@dataclass(frozen=True, eq=False)
class Stream:
    """Cars appearing at ``start_s_m`` on ``spawn_lane`` and driving ``route``.

    ``crossings``: ``(hint key, route distance m)`` of every loop the route may cross (:func:`hint_key`), its
    lanes' and, on the section where a car of this stream may change lanes (``lane_change``: section, first and last
    ``s`` of the start), the neighbours'; the first loop's first (``first_key``). ``signal``: ``(intersection, group,
    distance to the stop line m)`` of the first stop line when it is signalised.
    """

    name: str
    spawn_lane: str
    spawn_section: str
    start_s_m: float
    route: Route
    first_loop: str
    first_loop_m: float
    first_key: str
    crossings: tuple[tuple[str, float], ...]
    turn: str
    entry: bool
    signal: tuple[str, str, float] | None = None
    lane_change: tuple[str, float, float] | None = None
    lane_index: int = 0
    v_max_mps: float = V_MAX_MPS
    v_slow_mps: float = V_SLOW_MPS

    @property
    def latest_crossing_s(self) -> float:
        """Upper bound of the time from departure to the first loop's crossing, s (a turn: 3 s more)."""
        return self.first_loop_m / self.v_slow_mps + (1.0 if self.turn == "straight" else 4.0)

    def departure_ok(self, index: RoadIndex, t_s: float) -> bool:
        """Whether a car departing at ``t_s`` reaches the first stop line in its green (early and late margins)."""
        if self.signal is None:
            return True
        inter_id, group, stop_m = self.signal
        plan = index.intersection(inter_id).signal_plan
        if plan is None:
            return True
        arrive = t_s + stop_m / _SPEED_MPS
        return all(is_green(plan, group, arrive + dt) for dt in (-_ARRIVAL_EARLY_S, 0.0, _ARRIVAL_LATE_S))


def hint_key(index: RoadIndex, loop_id: str) -> str:
    """``<section>/<lane>`` of a loop: what an acquiring OBU's start hint names."""
    loop = index.loop(loop_id)
    return f"{loop.section_id}/{loop.lane_id}"


def _keyed(index: RoadIndex, crossings: Sequence[tuple[str, float]], first: tuple[str, float]
           ) -> tuple[tuple[str, float], ...]:
    rest = [(hint_key(index, lp), d) for lp, d in crossings if (lp, d) != first]
    return ((hint_key(index, first[0]), first[1]), *rest)


def _predecessors(index: RoadIndex) -> set[str]:
    """The sections some connection leads into."""
    return {c.to_section for inter in index.db.intersections for c in inter.connections}


def follower_route(index: RoadIndex, base: Stream, leader: Stream) -> Route | None:
    """``base``'s route, but in ``leader``'s lanes after its first loop's section (a platoon follower that changes
    into the leader's lane there); None when the two do not share their sections that far."""
    first_section = index.loop(base.first_loop).section_id
    sec_f, sec_l = base.route.section_ids, leader.route.section_ids
    if first_section not in sec_f:
        return None
    k = sec_f.index(first_section)
    if sec_f[:k + 1] != sec_l[:k + 1]:
        return None
    conns = [*base.route.connections[:k], *leader.route.connections[k:]]
    return build_route(index, sec_l, conns, base.spawn_lane, start_s_m=base.start_s_m,
                       end_s_m=leader.route.legs[-1].s_end_m)


def as_follower(index: RoadIndex, base: Stream, leader: Stream, change_s_m: float) -> Stream | None:
    """``base`` as a platoon follower of ``leader`` (:func:`follower_route`, the change starting at ``change_s_m``
    on the first loop's section), or None."""
    route = follower_route(index, base, leader)
    if route is None:
        return None
    section = index.loop(base.first_loop).section_id
    crossings = route_crossings(index, route, {section: change_s_m - 5.0})
    return replace(base, route=route, crossings=_keyed(index, crossings, (base.first_loop, base.first_loop_m)),
                   lane_change=None)


def _walk(index: RoadIndex, lane_id: str, s0: float, need_m: float, first_turn: str) -> Route | None:
    """The route from ``lane_id`` at ``s0``: ``first_turn`` at the first junction, then straight on (the same lane
    index where possible) until the network ends or the route is ``need_m`` long."""
    sid = index.lane_section_id(lane_id)
    sections: list[str] = [sid]
    conns: list[Connection] = []
    lane, s_from, total = lane_id, s0, 0.0
    for _ in range(_MAX_SECTIONS):
        length = index.section_length_m(sid)
        if total + length - s_from >= need_m:
            end_s = min(max(s_from + need_m - total, s_from + 1.0), length)
            return build_route(index, sections, conns, lane_id, start_s_m=s0, end_s_m=end_s)
        total += length - s_from
        options = index.connections_from_lane(lane)
        if not conns:
            options = [c for c in options if c.turn == first_turn]
        else:
            options = [c for c in options if c.turn == "straight"] or options
        if not options:
            if first_turn != "straight" and not conns:
                return None
            break
        idx = index.lane(lane).index
        conn = min(options, key=lambda c: (abs(index.lane(c.to_lane).index - idx), c.to_lane))
        total += index.connection_length_m(conn)
        conns.append(conn)
        sid, lane, s_from = conn.to_section, conn.to_lane, 0.0
        sections.append(sid)
    end = index.section_length_m(sid) - 1.0
    if len(sections) == 1 and end <= s0 + 1.0:
        return None
    return build_route(index, sections, conns, lane_id, start_s_m=s0, end_s_m=end)


def route_crossings(index: RoadIndex, route: Route, change_from_m: dict[str, float] | None = None
                    ) -> list[tuple[str, float]]:
    """``(loop id, route distance)`` of every loop on the lanes a car on ``route`` uses, in route order: the entry
    and exit lane of each section leg; on a section of ``change_from_m`` (a lane change starting after that ``s``)
    every lane for the loops after it, the entry lane before."""
    out = []
    changes = change_from_m or {}
    for leg in route.legs:
        if leg.kind != "section" or leg.section_id is None:
            continue
        change_s = changes.get(leg.section_id)
        every: set[str | None] = {la.id for la in index.section(leg.section_id).lanes}
        for loop in index.loops_on_section(leg.section_id):
            if not leg.s_start_m <= loop.s_m <= leg.s_end_m:
                continue
            lanes: set[str | None]
            if change_s is None:
                lanes = {leg.entry_lane_id, leg.exit_lane_id}
            else:
                lanes = every if loop.s_m >= change_s else {leg.entry_lane_id}
            if loop.lane_id in lanes:
                out.append((loop.id, leg.route_s(loop.s_m)))
    return sorted(out, key=lambda c: c[1])


def _stream(index: RoadIndex, lane_id: str, s0: float, turn: str, need_m: float, fed: set[str],
            stop_m: float | None) -> Stream | None:
    route = _walk(index, lane_id, s0, need_m, turn)
    if route is None:
        return None
    plain = route_crossings(index, route)
    if not plain:
        return None
    first, first_m = plain[0]
    first_loop = index.loop(first)
    lane_change = None
    if turn == "straight":
        length = index.section_length_m(first_loop.section_id)
        lo, hi = first_loop.s_m + 55.0, min(first_loop.s_m + 150.0, length - 120.0)
        if hi > lo and len(index.section(first_loop.section_id).lanes) > 1:
            lane_change = (first_loop.section_id, lo, hi)
    crossings = route_crossings(index, route, {lane_change[0]: lane_change[1]} if lane_change else None)
    signal = None
    if stop_m is not None and route.connections:
        conn: Connection = route.connections[0]
        if conn.signal_group is not None and index.intersection_of(conn).signal_plan is not None:
            signal = (index.intersection_of(conn).id, conn.signal_group, stop_m)
    sid = index.lane_section_id(lane_id)
    limits = [leg.speed_limit_mps for leg in route.legs]
    up_to_first = [leg.speed_limit_mps for leg in route.legs if leg.route_s0_m <= first_m]
    return Stream(f"{lane_id}@{s0:.0f}:{turn}", lane_id, sid, s0, route, first, first_m, hint_key(index, first),
                  _keyed(index, crossings, (first, first_m)), turn,
                  sid not in fed, signal, lane_change, index.lane(lane_id).index,
                  max(V_MAX_MPS, 0.87 * max(limits)), min(V_SLOW_MPS, 0.665 * min(up_to_first)))


def derive_streams(index: RoadIndex, need_m: float, lanes: Sequence[int] | None = None) -> list[Stream]:
    """Every stream of the database (module docstring), spawn lanes limited to the lane indices ``lanes``."""
    fed = _predecessors(index)  # sections somebody drives into: spawn points there are no entries
    out: list[Stream] = []
    for sid in index.section_ids:
        sec = index.section(sid)
        length = index.section_length_m(sid)
        spawns: list[tuple[str, float, float | None]] = []  # (lane, s0, distance to the stop line)
        if index.successors(sid):
            end = sec.stop_line_s_m if sec.stop_line_s_m is not None else length
            s0 = end - SPAWN_BACK_M
            for lane in index.lanes_at(sid, s0) if s0 >= 0.0 else []:
                if not any(s0 <= lp.s_m for lp in index.loops_on_section(sid) if lp.lane_id == lane.id):
                    spawns.append((lane.id, s0, SPAWN_BACK_M if sec.stop_line_s_m is not None else None))
        for lp in index.loops_on_section(sid):
            s0 = lp.s_m - SPAWN_BACK_M
            if s0 < 1.0 or s0 >= length:
                continue
            same_lane = [o for o in index.loops_on_section(sid) if o.lane_id == lp.lane_id and o is not lp]
            if any(s0 <= o.s_m < lp.s_m for o in same_lane):
                continue
            if any(la.id == lp.lane_id for la in index.lanes_at(sid, s0)):
                spawns.append((lp.lane_id, s0, None))
        for lane_id, s0, stop_m in spawns:
            lane = index.lane(lane_id)
            if lanes is not None and lane.index not in lanes:
                continue
            turns = ["straight"]
            if stop_m is not None:
                n = len(index.lanes_at(sid, s0))
                if lane.index == 0:
                    turns.append("right")
                if lane.index == n - 1:
                    turns.append("left")
            for turn in turns:
                stream = _stream(index, lane_id, s0, turn, need_m, fed, stop_m)
                if stream is not None:
                    out.append(stream)
    return out


@dataclass
class Reservations:
    """The start-hint rule's bookkeeping (module docstring): hint key -> end of its reservation and latest first
    crossing, stream -> latest departure (closed), spawn lane -> next free departure."""

    streams: Sequence[Stream]
    min_gap_s: float
    reserved_until: dict[str, float] = field(default_factory=dict)
    crossed_by: dict[str, float] = field(default_factory=dict)
    closes_at: dict[str, float] = field(default_factory=dict)
    free_at: dict[str, float] = field(default_factory=dict)
    by_first_key: dict[str, list[Stream]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for s in self.streams:
            self.by_first_key.setdefault(s.first_key, []).append(s)

    def ok(self, stream: Stream, t_s: float, index: RoadIndex) -> bool:
        if t_s < self.free_at.get(stream.spawn_lane, 0.0) or t_s > self.closes_at.get(stream.name, float("inf")) \
                or t_s < self.crossed_by.get(stream.first_key, -1.0):
            return False
        if not stream.departure_ok(index, t_s):
            return False
        v_max = stream.v_max_mps
        return all(t_s + d / v_max >= self.reserved_until.get(key, -1.0) for key, d in stream.crossings)

    def add(self, stream: Stream, t_s: float, extra_gap_s: float = 0.0) -> None:
        self.free_at[stream.spawn_lane] = t_s + self.min_gap_s + extra_gap_s
        crossed = t_s + stream.latest_crossing_s
        key = stream.first_key
        self.crossed_by[key] = max(self.crossed_by.get(key, -1.0), crossed)
        self.reserved_until[key] = max(self.reserved_until.get(key, -1.0), crossed + ACQ_MARGIN_S)
        for k, (crossing, d) in enumerate(stream.crossings):
            for other in self.by_first_key.get(crossing, ()):
                if other is stream and k == 0:
                    continue  # its own crossing: the cars behind it in its lane keep to the reservation
                latest = t_s + d / stream.v_max_mps - other.latest_crossing_s - ACQ_MARGIN_S
                if latest < self.closes_at.get(other.name, float("inf")):
                    self.closes_at[other.name] = latest

    def open_streams(self, t_s: float) -> list[Stream]:
        return [s for s in self.streams if self.closes_at.get(s.name, float("inf")) >= t_s]
