"""The ``load`` scenario of ``cvis loadtest``: N cars in dense traffic (pure: no I/O, no clock).

Two sets of streams (option ``streams``; ``"auto"``, the default, takes the corridor's on the bundled corridor and
the topology's on any other database):

* ``"corridor"`` -- hand-written for the bundled corridor (``road_db/data/corridor.json``) and its signal plans
  (cycle 80 s; I1 ``main`` green 0-36 s and ``main_left`` 39-49 s; I2 offset 22 s), described below;
* ``"topology"`` -- derived from any database's sections, connections, signal plans and loops
  (:mod:`sim.load_streams`): spawn points before every signalised stop line and every mid-block loop, routes
  straight on, the start-hint rule kept by speed bounds. On the load-test ring (``road_db/data/ring.json``) the
  cars placed in the first wave drive round for the whole run: a few hundred at once.

Both with the world starting at :data:`sim.world.DEFAULT_T0_NS` (every plan at phase 0) and the same groups
(singles with lane changes, side-by-side pairs, platoons at ``headway_s``, turning cars); ``lanes`` limits the lanes
cars depart in (lane indices, 0 = rightmost). Times are seconds after the world start, speeds m/s, distances m.

The corridor's streams:

Cars enter at two **spawn points**, 30 m before a stop line, and only while their signal group is green:

* eastbound on ``e_west`` (``s = 170``) before I1: lane 0 straight then right at I2 into ``s2_out``, or right at
  I1 into ``s1_out``; lane 1 and 2 straight along ``e_link`` / ``e_drop`` / ``e_curve`` (stops at the red of I2);
  lane 2 also turns left at I1 into ``n1_out`` (departing in the ``main_left`` phase only);
* westbound on ``w_add`` (``s = 150``) before I2: straight along ``w_link`` to ``w_west`` (stops at the red of I1),
  lane 0 right at I1 into ``n1_out``.

Groups (drawn per spawn attempt, seeded): a single car; a **side-by-side pair** in adjacent lanes departing within
``spread_s`` (0.15 s); a **platoon of two at ``headway_s``**: the follower departs ``headway_s`` after the leader in
the lane beside it and changes into the leader's lane 55 m after their first loop row, so the two cross the next
row in one lane ``headway_s`` apart (a platoon of one lane cannot acquire: two crossings of one loop within the
OBU's 2 s acquisition window are ambiguous); a turning car; lane changes on ``e_link`` / ``w_link`` after the
first row (``lane_change_rate``).

The one rule that makes the start hints of :func:`cvis.sim_run.start_hints` safe in traffic: no car's first loop
is crossed by another car between that car's departure and its own crossing. Every spawn lane has a next free time
and cars in one spawn lane depart at least ``lane_gap_s`` apart (the travel time from the spawn point to the first
loop row, ~5 s, plus a margin; 8 s more after a turning car); no lane change happens before the first row; and the
first loops of the two spawn points are crossed by no other stream. Spawn attempts are bounded
(``40 * vehicles + 4000``): when the green windows within ``duration_s`` cannot take every car, ``ValueError`` says
how many fit and the shortest duration that takes them all (the same placement run without a horizon).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Any

from road_db.index import RoadIndex
from sim.driver import DriverParams, LaneChangeSpec
from sim.driver_style import REALISTIC_STYLE
from sim.ecu import REALISTIC, SENSOR_PRESETS, SensorConfig
from sim.load_streams import V_MAX_MPS, Reservations, Stream, as_follower, derive_streams
from sim.route import Route, plan_route
from sim.scenarios import ABREAST_STYLE, Scenario
from sim.world import VehicleSpec

__all__ = ["LOAD_DEFAULTS", "STREAM_SETS", "capacity", "load_scenario", "uses_corridor_streams"]

CYCLE_S = 80.0
_SPEED_MPS = 12.5
_POSTED_MPS = 16.67
_LENGTH_M = 4.586
_MIN_GAP_M = 2.0
_NEEDED_SECTIONS = ("e_west", "e_link", "e_drop", "e_curve", "s1_out", "n1_out", "s2_out", "w_add", "w_link",
                    "w_west")

LOAD_DEFAULTS: dict[str, float] = {"headway_s": 1.0, "lane_gap_s": 6.5, "spread_s": 0.15, "lane_change_rate": 0.3,
                                   "tail_s": 8.0}
"""Default options: ``tail_s`` is how long before ``duration_s`` the last car departs; ``lane_gap_s`` is the
corridor streams' spacing in a spawn lane (the topology's come from the start-hint rule, at least
``_TOPOLOGY_GAP_S`` apart)."""
STREAM_SETS = ("auto", "corridor", "topology")
_TOPOLOGY_GAP_S = 3.0


@dataclass(frozen=True, slots=True)
class _Stream:
    """Cars entering at a spawn lane on one route; ``windows``: departure windows within the cycle, s."""

    name: str
    spawn_lane: str
    sections: tuple[str, ...]
    to_lanes: tuple[str | None, ...]
    start_s_m: float
    end_s_m: float | None
    windows: tuple[tuple[float, float], ...]
    lane_change_section: str | None = None
    extra_gap_s: float = 0.0
    """Added to ``lane_gap_s`` after a car of this stream (a turning car is slower to its first row)."""


_EAST_GREEN = ((1.0, 27.0),)
_EAST_LEFT = ((37.0, 43.0),)
_WEST_GREEN = ((23.0, 49.0),)

_STREAMS: dict[str, _Stream] = {s.name: s for s in (
    _Stream("e0", "e_west_0", ("e_west", "e_link", "s2_out"), ("e_link_0", "s2_out_0"), 170.0, 60.0, _EAST_GREEN,
            "e_link"),
    _Stream("e1", "e_west_1", ("e_west", "e_link", "e_drop", "e_curve"), ("e_link_1", "e_drop_1", "e_curve_0"),
            170.0, 80.0, _EAST_GREEN, "e_link"),
    _Stream("e2", "e_west_2", ("e_west", "e_link", "e_drop", "e_curve"), ("e_link_2", "e_drop_2", "e_curve_1"),
            170.0, 80.0, _EAST_GREEN, "e_link"),
    _Stream("e0_right", "e_west_0", ("e_west", "s1_out"), ("s1_out_0",), 170.0, 60.0, _EAST_GREEN, None, 8.0),
    _Stream("e2_left", "e_west_2", ("e_west", "n1_out"), ("n1_out_1",), 170.0, 60.0, _EAST_LEFT, None, 8.0),
    _Stream("w0", "w_add_0", ("w_add", "w_link", "w_west"), ("w_link_0", "w_west_0"), 150.0, 120.0, _WEST_GREEN,
            "w_link"),
    _Stream("w1", "w_add_1", ("w_add", "w_link", "w_west"), ("w_link_1", "w_west_1"), 150.0, 120.0, _WEST_GREEN,
            "w_link"),
    _Stream("w2", "w_add_2", ("w_add", "w_link", "w_west"), ("w_link_2", "w_west_2"), 150.0, 120.0, _WEST_GREEN,
            "w_link"),
    _Stream("w0_right", "w_add_0", ("w_add", "w_link", "n1_out"), ("w_link_0", "n1_out_0"), 150.0, 60.0,
            _WEST_GREEN, None, 8.0),
)}
_STRAIGHT = {"e": ("e0", "e1", "e2"), "w": ("w0", "w1", "w2")}


def _lane_number(lane_id: str) -> int:
    return int(lane_id.rsplit("_", 1)[1])


def _in_window(stream: _Stream, t_s: float) -> bool:
    phase = t_s % CYCLE_S
    return any(lo <= phase <= hi for lo, hi in stream.windows)


def _sensors(value: object) -> SensorConfig:
    if isinstance(value, SensorConfig):
        return value
    if isinstance(value, str) and value in SENSOR_PRESETS:
        return SENSOR_PRESETS[value]
    raise ValueError(f"scenario 'load': sensors: unknown preset {value!r}; known: {', '.join(SENSOR_PRESETS)}")


class _Planner:
    """Spawn bookkeeping shared by both stream sets: the vehicle specs, the groups, the random stream."""

    def __init__(self, index: RoadIndex, seed: int, options: dict[str, Any], lanes: frozenset[int] | None) -> None:
        self.index = index
        self.seed = seed
        self.rng = random.Random(seed)
        self.headway_s = float(options["headway_s"])
        self.lane_gap_s = float(options["lane_gap_s"])
        self.spread_s = float(options["spread_s"])
        self.lc_rate = float(options["lane_change_rate"])
        self.sensors = _sensors(options.get("sensors", REALISTIC))
        self.profile = str(options.get("profile", "cvis_sim_car"))
        self.lanes = lanes
        self.free_s: dict[str, float] = {}
        self.specs: list[VehicleSpec] = []
        self.groups: dict[str, int] = {}
        self._routes: dict[str, Route] = {}
        self.last_s = 0.0
        """The spawn time of the last group placed (the horizon that group needs)."""

    def allowed(self, lane_index: int) -> bool:
        return self.lanes is None or lane_index in self.lanes

    def count(self, group: str) -> None:
        self.groups[group] = self.groups.get(group, 0) + 1

    def spec(self, route: Route, t_s: float, *, changes: tuple[LaneChangeSpec, ...] = (), follow: bool = False,
             abreast: bool = False) -> None:
        k = len(self.specs)
        if follow:  # IDM gap s* = s0 + v T for a front-to-front headway of headway_s
            gap_s = max(0.3, (_SPEED_MPS * self.headway_s - _LENGTH_M - _MIN_GAP_M) / _SPEED_MPS)
            factor = 1.15 * _SPEED_MPS / _POSTED_MPS
        else:
            gap_s, factor = 1.2, self.rng.uniform(0.7, 0.8)
        style = ABREAST_STYLE if abreast else REALISTIC_STYLE
        driver = DriverParams(style=style, seed=(self.seed * 1000 + k) * 7919 + 3, desired_speed_factor=factor,
                              time_headway_s=gap_s)
        self.specs.append(VehicleSpec(f"v{k:04d}", route, depart_s=round(t_s, 3), initial_speed_mps=_SPEED_MPS,
                                      profile=self.profile, sensors=self.sensors, driver=driver, lane_changes=changes,
                                      seed=self.seed * 1000 + k))

    # --- the corridor's streams ---------------------------------------------------------------------------------

    def route(self, stream: _Stream) -> Route:
        if stream.name not in self._routes:
            self._routes[stream.name] = plan_route(self.index, list(stream.sections), start_lane_id=stream.spawn_lane,
                                                   start_s_m=stream.start_s_m, to_lanes=list(stream.to_lanes),
                                                   end_s_m=stream.end_s_m)
        return self._routes[stream.name]

    def free(self, stream: _Stream, t_s: float) -> bool:
        return t_s >= self.free_s.get(stream.spawn_lane, 0.0) and _in_window(stream, t_s)

    def add(self, stream: _Stream, t_s: float, *, changes: tuple[LaneChangeSpec, ...] = (),
            follow: bool = False, abreast: bool = False) -> None:
        self.spec(self.route(stream), t_s, changes=changes, follow=follow, abreast=abreast)
        self.free_s[stream.spawn_lane] = t_s + self.lane_gap_s + stream.extra_gap_s

    def lane_change(self, stream: _Stream) -> tuple[LaneChangeSpec, ...]:
        """Maybe one lane change on the stream's link section, after the first row (straight streams only)."""
        if stream.lane_change_section is None or self.rng.random() > self.lc_rate:
            return ()
        lane = _lane_number(stream.spawn_lane)
        dirs = [d for d in (-1, 1) if 1 <= lane + d <= 2 and self.allowed(lane + d)]  # lane 0 turns right next
        if not dirs or lane == 0:
            return ()
        return (LaneChangeSpec(stream.lane_change_section, self.rng.uniform(60.0, 150.0), self.rng.choice(dirs),
                               self.rng.uniform(4.0, 6.0)),)


def uses_corridor_streams(index: RoadIndex, streams: str = "auto") -> bool:
    """Whether :func:`load_scenario` takes the corridor's streams (``streams`` ``"auto"``: when the database has
    every section they use). Raises ``ValueError`` for ``"corridor"`` on another database or an unknown value."""
    if streams not in STREAM_SETS:
        raise ValueError(f"scenario 'load': streams must be one of {', '.join(STREAM_SETS)}, got {streams!r}")
    missing = [s for s in _NEEDED_SECTIONS if s not in set(index.section_ids)]
    if streams == "corridor" and missing:
        raise ValueError(f"scenario 'load': the road database has no section(s) {', '.join(missing)}: the corridor "
                         f"streams are written for the bundled corridor")
    return streams == "corridor" or (streams == "auto" and not missing)


def _lanes_option(value: object) -> frozenset[int] | None:
    if value is None:
        return None
    if isinstance(value, str | bytes) or not hasattr(value, "__iter__"):
        raise ValueError(f"scenario 'load': lanes must be a list of lane indices (0 = rightmost), got {value!r}")
    out = set()
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 15:
            raise ValueError(f"scenario 'load': lanes: {v!r} is not a lane index in [0, 15]")
        out.add(v)
    if not out:
        raise ValueError("scenario 'load': lanes: give at least one lane index")
    return frozenset(out)


def _check(opts: dict[str, Any], n: int, duration_s: float, corridor: bool) -> None:
    if not 1 <= n <= 5000:
        raise ValueError(f"scenario 'load': vehicles must be in [1, 5000], got {n}")
    if not 0.8 <= float(opts["headway_s"]) <= 4.0:
        raise ValueError(f"scenario 'load': headway_s must be in [0.8, 4] s, got {opts['headway_s']}")
    if corridor and float(opts["lane_gap_s"]) < 6.0:
        raise ValueError(f"scenario 'load': lane_gap_s must be >= 6 s (travel to the first row plus the "
                         f"acquisition window), got {opts['lane_gap_s']}")
    if not 0.0 <= float(opts["spread_s"]) <= 0.2:
        raise ValueError(f"scenario 'load': spread_s must be in [0, 0.2] s, got {opts['spread_s']}")
    if duration_s - float(opts["tail_s"]) <= 1.0:
        raise ValueError(f"scenario 'load': duration_s {duration_s:g} s leaves no time to depart "
                         f"(the last car departs tail_s = {opts['tail_s']:g} s before the end)")


def _options(options: dict[str, Any]) -> dict[str, Any]:
    allowed = {"vehicles", "duration_s", *LOAD_DEFAULTS, "sensors", "profile", "lanes", "streams"}
    unknown = set(options) - allowed
    if unknown:
        raise ValueError(f"scenario 'load': unknown option(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    return {**LOAD_DEFAULTS, **options}


def load_scenario(index: RoadIndex, seed: int = 0, **options: Any) -> Scenario:
    """``vehicles`` cars within ``duration_s`` (module docstring). Options: ``vehicles`` (default 20),
    ``duration_s`` (60), ``headway_s`` (1.0, in [0.8, 4]), ``lane_gap_s`` (6.5, >= 6; corridor streams),
    ``spread_s`` (0.15, in [0, 0.2]), ``lane_change_rate`` (0.3), ``tail_s`` (8), ``lanes`` (lane indices cars
    depart in; default all), ``streams`` (``auto`` / ``corridor`` / ``topology``), ``sensors``, ``profile``.
    Raises ``ValueError`` naming a bad option, a database that cannot host the traffic, or too many cars."""
    opts = _options(options)
    n = int(opts.get("vehicles", 20))
    duration_s = float(opts.get("duration_s", 60.0))
    corridor = uses_corridor_streams(index, str(opts.get("streams", "auto")))
    lanes = _lanes_option(opts.get("lanes"))
    if lanes is not None:
        have = {la.index for sec in index.db.sections for la in sec.lanes}
        if not lanes & have:
            raise ValueError(f"scenario 'load': lanes {sorted(lanes)}: no lane of {index.db.name or 'this database'} "
                             f"has such an index (0 = rightmost; its lanes have {', '.join(map(str, sorted(have)))})")
    _check(opts, n, duration_s, corridor)
    plan = _Planner(index, seed, opts, lanes)
    placed = _corridor_traffic(plan, n, duration_s - float(opts["tail_s"])) if corridor else \
        _topology_traffic(plan, n, duration_s, float(opts["tail_s"]))
    if placed < n:
        if corridor:
            why = (f"the spawn lanes take one car per {opts['lane_gap_s']:g} s during their green): "
                   + _corridor_advice(index, seed, opts, lanes, n))
        else:
            why = ("the start-hint rule closes a spawn point once any car could reach its first loop; "
                   f"{index.db.name or 'this database'}): give a longer duration, more lanes, or a bigger network "
                   "(e.g. road_db/data/ring.json)")
        raise ValueError(f"scenario 'load': only {placed} of {n} cars fit in {duration_s:g} s ({why}")
    return Scenario("load", seed, plan.specs, duration_s,
                    f"{n} cars in traffic: platoons at {opts['headway_s']:g} s, side-by-side pairs, turns, stops",
                    {"vehicles": n, "duration_s": duration_s, "headway_s": float(opts["headway_s"]),
                     "streams": "corridor" if corridor else "topology",
                     "lanes": sorted(lanes) if lanes is not None else None, "groups": dict(plan.groups)})


def _corridor_advice(index: RoadIndex, seed: int, opts: dict[str, Any], lanes: frozenset[int] | None,
                     n: int) -> str:
    """What to change when the corridor's streams cannot take ``n`` cars: the shortest duration that takes them
    with this seed and these options. Exact, not an estimate: the placement does not depend on the horizon but to
    stop at it, so one run without a horizon places the same cars in the same order (up to the attempt bound)."""
    plan = _Planner(index, seed, opts, lanes)
    placed = _corridor_traffic(plan, n, float("inf"))
    if placed < n:
        where = "" if lanes is None else f" in lanes {', '.join(map(str, sorted(lanes)))}"
        return (f"no duration takes {n} (the spawn attempts run out after {placed} cars{where}): give fewer cars"
                + ("" if lanes is None else " or more lanes"))
    return f"give a duration of at least {math.ceil(plan.last_s + float(opts['tail_s'])):d} s, or fewer cars"


def capacity(index: RoadIndex, duration_s: float, seed: int = 0, **options: Any) -> int:
    """How many cars :func:`load_scenario` places on ``index`` within ``duration_s`` (at most 5000)."""
    opts = {**_options(options), "vehicles": 5000, "duration_s": duration_s}
    corridor = uses_corridor_streams(index, str(opts.get("streams", "auto")))
    plan = _Planner(index, seed, opts, _lanes_option(opts.get("lanes")))
    if corridor:
        return _corridor_traffic(plan, 5000, duration_s - float(opts["tail_s"]))
    return _topology_traffic(plan, 5000, duration_s, float(opts["tail_s"]))


def _corridor_traffic(plan: _Planner, n: int, horizon_s: float) -> int:
    rng = plan.rng
    t_s, attempts, misses = 0.5, 0, 0
    while len(plan.specs) < n and attempts < 40 * n + 4000 and t_s <= horizon_s:
        attempts += 1
        group = rng.choice(("single", "single", "pair", "platoon", "turn"))
        side = rng.choice(("e", "w"))
        if _place(plan, group, side, t_s, n - len(plan.specs)):
            plan.last_s = t_s
            misses = 0
            continue
        misses += 1
        if misses >= 4:  # nothing fits at this time: move on
            misses = 0
            t_s += rng.uniform(0.2, 0.5)
    return len(plan.specs)


def _place(plan: _Planner, group: str, side: str, t_s: float, left: int) -> bool:
    """Try to add one group departing at ``t_s``; False when its spawn lanes are busy or out of green."""
    rng = plan.rng
    straight = [_STREAMS[s] for s in _STRAIGHT[side]]
    if group == "pair" and left >= 2:
        k = rng.choice((0, 1))
        a, b = straight[k], straight[k + 1]
        dt = rng.uniform(0.0, plan.spread_s)
        if plan.allowed(k) and plan.allowed(k + 1) and plan.free(a, t_s) and plan.free(b, t_s + dt):
            plan.add(a, t_s, abreast=True)
            plan.add(b, t_s + dt, abreast=True)
            plan.count("pair")
            return True
        return False
    if group == "platoon" and left >= 2:
        k = rng.choice((1, 2))  # the leader's lane (lane 0 turns at the next junction)
        lead, follow = straight[k], straight[3 - k]
        t_f = t_s + plan.headway_s
        if plan.allowed(k) and plan.allowed(3 - k) and plan.free(lead, t_s) and plan.free(follow, t_f) \
                and lead.lane_change_section is not None:
            direction = 1 if k == 2 else -1
            change = LaneChangeSpec(lead.lane_change_section, 60.0, direction, 4.0)
            plan.add(lead, t_s)
            plan.add(follow, t_f, changes=(change,), follow=True)
            plan.count("platoon")
            return True
        return False
    if group == "turn":
        choices = ["e0_right", "e2_left"] if side == "e" else ["w0_right"]
        stream = _STREAMS[rng.choice(choices)]
        if plan.allowed(_lane_number(stream.spawn_lane)) and plan.free(stream, t_s):
            plan.add(stream, t_s)
            plan.count("turn")
            return True
        return False
    free = [s for s in straight if plan.allowed(_lane_number(s.spawn_lane)) and plan.free(s, t_s)]
    if not free:
        return False
    stream = rng.choice(free)
    plan.add(stream, t_s, changes=plan.lane_change(stream))
    plan.count("single")
    return True


# --- the topology's streams -------------------------------------------------------------------------------------


class _Topology:
    """:func:`sim.load_streams.derive_streams` of a database with the start-hint bookkeeping; straight streams
    grouped by spawn position for pairs and platoons."""

    def __init__(self, plan: _Planner, duration_s: float) -> None:
        self.plan = plan
        self.index = plan.index
        lanes = sorted(plan.lanes) if plan.lanes is not None else None
        self.streams = derive_streams(plan.index, duration_s * V_MAX_MPS + 100.0, lanes)
        self.res = Reservations(self.streams, _TOPOLOGY_GAP_S)
        self.straight = [s for s in self.streams if s.turn == "straight"]
        self.turns = [s for s in self.streams if s.turn != "straight"]
        self.at: dict[tuple[str, float], dict[int, Stream]] = {}
        for s in self.straight:
            self.at.setdefault((s.spawn_section, s.start_s_m), {})[s.lane_index] = s
        self.multi = [lanes_ for lanes_ in self.at.values() if any(k + 1 in lanes_ for k in lanes_)]

    def _pick(self, cands: list[Stream], t_s: float) -> Stream | None:
        """The first of ``cands`` (in random order) that may depart at ``t_s``."""
        res, index = self.res, self.index
        for s in self.plan.rng.sample(cands, len(cands)):
            if res.ok(s, t_s, index):
                return s
        return None

    def place(self, group: str, t_s: float, left: int) -> bool:
        plan, rng, res = self.plan, self.plan.rng, self.res
        if group in ("pair", "platoon") and left >= 2 and self.multi:
            for lanes_ in rng.sample(self.multi, len(self.multi)):
                if self._place_two(group, lanes_, t_s):
                    plan.count(group)
                    return True
            return False
        if group == "turn" and self.turns:
            stream = self._pick(self.turns, t_s)
            if stream is None:
                return False
            res.add(stream, t_s, 5.0)
            plan.spec(stream.route, t_s)
            plan.count("turn")
            return True
        stream = self._pick(self.straight, t_s)
        if stream is None:
            return False
        res.add(stream, t_s)
        plan.spec(stream.route, t_s, changes=self._lane_change(stream))
        plan.count("single")
        return True

    def _place_two(self, group: str, lanes_: dict[int, Stream], t_s: float) -> bool:
        """A pair (side by side within ``spread_s``) or a platoon (``b`` follows ``a`` at ``headway_s`` and changes
        into its lane 60 m after the first loop) in two adjacent lanes of one spawn position."""
        plan, rng, res, index = self.plan, self.plan.rng, self.res, self.index
        k = rng.choice([k for k in lanes_ if k + 1 in lanes_])
        a, b = (lanes_[k], lanes_[k + 1]) if rng.random() < 0.5 else (lanes_[k + 1], lanes_[k])
        if group == "pair":
            dt = rng.uniform(0.0, plan.spread_s)
            if not (res.ok(a, t_s, index) and res.ok(b, t_s + dt, index)):
                return False
            res.add(a, t_s)
            res.add(b, t_s + dt)
            plan.spec(a.route, t_s, abreast=True)
            plan.spec(b.route, t_s + dt, abreast=True)
            return True
        first = index.loop(a.first_loop)
        follower = as_follower(index, b, a, first.s_m + 60.0) if b.lane_change is not None else None
        t_f = t_s + plan.headway_s
        if follower is None or not (res.ok(a, t_s, index) and res.ok(follower, t_f, index)):
            return False
        res.add(a, t_s)
        res.add(follower, t_f)
        change = LaneChangeSpec(index.loop(b.first_loop).section_id, first.s_m + 60.0,
                                1 if a.lane_index > b.lane_index else -1, 4.0)
        plan.spec(a.route, t_s)
        plan.spec(follower.route, t_f, changes=(change,), follow=True)
        return True

    def _lane_change(self, stream: Stream) -> tuple[LaneChangeSpec, ...]:
        rng = self.plan.rng
        if stream.lane_change is None or rng.random() > self.plan.lc_rate:
            return ()
        section, lo, hi = stream.lane_change
        n = len(self.index.section(section).lanes)
        dirs = [d for d in (-1, 1) if 0 <= stream.lane_index + d < n and self.plan.allowed(stream.lane_index + d)]
        if not dirs:
            return ()
        return (LaneChangeSpec(section, rng.uniform(lo, hi), rng.choice(dirs), rng.uniform(4.0, 6.0)),)


def _topology_traffic(plan: _Planner, n: int, duration_s: float, tail_s: float) -> int:
    topo = _Topology(plan, duration_s)
    if not topo.streams:
        raise ValueError(f"scenario 'load': the road database {plan.index.db.name!r} has no spawn point (a lane "
                         f"30 m before a signalised stop line or a loop) in the lanes asked for: it cannot host the "
                         f"load scenario")
    rng = plan.rng
    t_s, attempts, misses = 0.5, 0, 0
    while len(plan.specs) < n and attempts < 40 * n + 4000 and t_s <= duration_s - tail_s:
        attempts += 1
        group = rng.choice(("single", "single", "pair", "platoon", "turn"))
        if topo.place(group, t_s, n - len(plan.specs)):
            misses = 0
            continue
        misses += 1
        if misses >= 4:
            misses = 0
            t_s += rng.uniform(0.2, 0.5)
            if not topo.res.open_streams(t_s):
                break
    return len(plan.specs)
