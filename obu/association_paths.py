"""Where can a vehicle be next? Driving distances from one loop to the loops after it (pure: the road database in,
values out; no I/O, no clock).

The association's odometry-time signature (:mod:`obu.association`) compares the odometer distance a vehicle
travelled between its last own crossing (loop A) and a candidate crossing (loop B) with the database's distance
from A to B. :func:`loop_paths` gives, for every loop reachable from A within a distance, the driving distances of
the paths to it, as intervals over the lanes the vehicle may take:

* a vehicle that passed A's entry edge at ``s_A`` may change to any lane of A's section and leave it by any of its
  connections (the rule of :meth:`road_db.index.RoadIndex.downstream_loops`), and so on through every section;
  the loops of A's own row (entry edge within ``SAME_ROW_M`` of A's) and those behind it are not reachable, except
  around a cycle of the network;
* unlike ``downstream_loops`` the search does not stop at the next loop row: a crossing of that row may have been
  missed or ambiguous, and the row after it is then the next fix;
* on a section the driving distance between two arc lengths is ``(s1 - s0) - o * (h1 - h0)`` for a lane whose
  centre runs at the constant offset ``o`` (left +) from the reference line and the line's heading change
  ``h1 - h0`` (exact for parallel curves): the interval spans the section's lanes. Through an intersection the
  interval spans the connections' path lengths to the next section. ``turn_rad`` adds up the absolute heading
  changes along the path (sampled every ``_HEADING_STEP_M``; at each connection its own change): where a car may
  cut or widen its line (a turn), the association allows more slack.

Distances are metres from A's entry edge to B's entry edge; the search is bounded by ``max_distance_m`` and by
``max_expansions`` section visits (``complete`` is False when that bound cut it short: the caller must then not
conclude that a loop is unreachable).

The result depends on the database and the arguments only, so it is memoised per database (weakly: it goes with
the index): every OBU of a process shares one search per loop. A search takes a few ms on the load-test ring; 50
OBUs of a load-test worker crossing their first loops together each ran it (a burst of CPU at the first wave).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from road_db.index import SAME_ROW_M, RoadIndex
from road_db.models import Connection

__all__ = ["LoopPath", "PathSet", "loop_paths"]

_HEADING_STEP_M = 10.0
_MERGE_M = 0.5  # path intervals closer than this are merged


@dataclass(frozen=True, slots=True)
class LoopPath:
    """One way from loop A to a loop: driving distance between ``lo_m`` and ``hi_m`` (m, over the lanes and
    connections it may take) and the absolute heading change ``turn_rad`` along it (rad)."""

    lo_m: float
    hi_m: float
    turn_rad: float


@dataclass(frozen=True, slots=True)
class PathSet:
    """The loops reachable from ``from_loop_id`` within ``max_distance_m``: ``paths[loop_id]`` (shortest first)."""

    from_loop_id: str
    max_distance_m: float
    paths: dict[str, tuple[LoopPath, ...]]
    complete: bool

    def to(self, loop_id: str) -> tuple[LoopPath, ...]:
        return self.paths.get(loop_id, ())


def _heading_change(index: RoadIndex, section_id: str, s0_m: float, s1_m: float) -> tuple[float, float]:
    """Net (unwrapped) and absolute heading change of a section's reference line between two arc lengths."""
    if s1_m <= s0_m:
        return 0.0, 0.0
    n = max(2, math.ceil((s1_m - s0_m) / _HEADING_STEP_M) + 1)
    h = index.polyline(section_id).headings_at(np.linspace(s0_m, s1_m, n), wrap=False)
    return float(h[-1] - h[0]), float(np.abs(np.diff(h)).sum())


def _segment(index: RoadIndex, section_id: str, s0_m: float, s1_m: float,
             offsets: tuple[float, float]) -> tuple[float, float, float]:
    """Driving distance interval (lo, hi) along a section from s0 to s1 over lane offsets, and the turn."""
    net, turn = _heading_change(index, section_id, s0_m, s1_m)
    a = (s1_m - s0_m) - offsets[0] * net
    b = (s1_m - s0_m) - offsets[1] * net
    return min(a, b), max(a, b), turn


def _offsets(index: RoadIndex, section_id: str) -> tuple[float, float]:
    lanes = index.section(section_id).lanes
    return min(la.centre_offset_m for la in lanes), max(la.centre_offset_m for la in lanes)


def _connection_turn(index: RoadIndex, conn: Connection) -> float:
    line = index.connection_polyline(conn)
    if line is None:
        return 0.0
    h = line.headings_at(np.linspace(0.0, line.length_m, max(2, math.ceil(line.length_m / 2.0) + 1)), wrap=False)
    return float(np.abs(np.diff(h)).sum())


def _merge(paths: list[LoopPath]) -> tuple[LoopPath, ...]:
    out: list[LoopPath] = []
    for p in sorted(paths, key=lambda q: (q.lo_m, q.hi_m)):
        if out and p.lo_m <= out[-1].hi_m + _MERGE_M:
            last = out[-1]
            out[-1] = LoopPath(last.lo_m, max(last.hi_m, p.hi_m), max(last.turn_rad, p.turn_rad))
        else:
            out.append(p)
    return tuple(out)


_MEMO: weakref.WeakKeyDictionary[RoadIndex, dict[tuple[str, float, int], PathSet]] = weakref.WeakKeyDictionary()


def loop_paths(index: RoadIndex, from_loop_id: str, max_distance_m: float, *,
               max_expansions: int = 2000) -> PathSet:
    """The loops reachable from ``from_loop_id`` within ``max_distance_m`` and the driving distances of the paths
    to them (module docstring; memoised per database). Raises ``LookupError`` for an unknown loop."""
    memo = _MEMO.get(index)
    if memo is None:
        memo = _MEMO[index] = {}
    key = (from_loop_id, float(max_distance_m), max_expansions)
    found = memo.get(key)
    if found is None:
        found = memo[key] = _search(index, from_loop_id, max_distance_m, max_expansions)
    return found


def _search(index: RoadIndex, from_loop_id: str, max_distance_m: float, max_expansions: int) -> PathSet:
    src = index.loop(from_loop_id)
    found: dict[str, list[LoopPath]] = {}
    # (section, entered at s, loops strictly after s, distance interval so far, turn so far)
    stack: list[tuple[str, float, float, float, float, float]] = [
        (src.section_id, src.s_m, src.s_m + SAME_ROW_M, 0.0, 0.0, 0.0)]
    expansions = 0
    complete = True
    while stack:
        if expansions >= max_expansions:
            complete = False
            break
        expansions += 1
        section_id, s_in, after_s, lo, hi, turn = stack.pop()
        offsets = _offsets(index, section_id)
        for lp in index.loops_on_section(section_id):
            if lp.s_m <= after_s:
                continue
            a, b, t = _segment(index, section_id, s_in, lp.s_m, offsets)
            if lo + a <= max_distance_m:
                found.setdefault(lp.id, []).append(LoopPath(lo + a, hi + b, turn + t))
        length = index.section_length_m(section_id)
        a, b, t = _segment(index, section_id, s_in, length, offsets)
        lo_end, hi_end, turn_end = lo + a, hi + b, turn + t
        by_target: dict[str, list[Connection]] = {}
        for conn in index.successors(section_id):
            by_target.setdefault(conn.to_section, []).append(conn)
        for to_section, conns in by_target.items():
            lengths = [index.connection_length_m(c) for c in conns]
            nxt_lo = lo_end + min(lengths)
            if nxt_lo > max_distance_m:
                continue
            c_turn = max(_connection_turn(index, c) for c in conns)
            stack.append((to_section, 0.0, -math.inf, nxt_lo, hi_end + max(lengths), turn_end + c_turn))
    return PathSet(from_loop_id, max_distance_m, {k: _merge(v) for k, v in found.items()}, complete)
