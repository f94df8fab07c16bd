"""Could a stream of calibration messages be one vehicle's crossings alone? (pure: no I/O, no clock)

Before its first fix an OBU has no position in the map frame, so nothing tells its own first crossing from another
vehicle's: the ``first`` acquisition rule (:class:`obu.association.AcquireMode`) takes the first crossing that is
alone in time, whoever made it. That is right only for a stream of this vehicle's crossings alone. An offline
replay holds the whole stream up front, so it can check: :func:`other_vehicles_evidence` returns the first proof
that the stream holds crossings of more than one vehicle, or None when one vehicle could have made them all.

Proofs (``max_speed_mps`` and ``min_recross_s`` are the physical bounds, :class:`OneVehicleBounds`):

* two loops actuated ``dt`` apart whose zones are farther apart (straight line, m) than ``max_speed * dt`` plus the
  zones' own lengths and ``slack_m``: no car covers that;
* one loop actuated twice within ``min_recross_s``: a car leaves a loop and comes back to it only by a lap of the
  network or a U-turn, which takes longer (two messages of one actuation are one crossing: duplicates are skipped).
  Not when the second actuation began less than ``min_reactuation_gap_s`` after the first ended (its off time,
  else its actuation time): one vehicle does that too -- a detector's bounce (an RSU replaying a raw log does not
  debounce), a truck and its trailer, a slow car's axles.

Loops of adjacent lanes actuated at once are *not* proof: one car straddling the lane line actuates both.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from protocol.calibration import CalibrationMessage
from road_db.index import RoadIndex

__all__ = ["OneVehicleBounds", "other_vehicles_evidence"]


@dataclass(frozen=True, slots=True)
class OneVehicleBounds:
    """What one vehicle cannot do (SI units)."""

    max_speed_mps: float = 70.0
    """No road vehicle is faster (252 km/h)."""
    min_recross_s: float = 10.0
    """No car crosses one loop twice within this (a lap, a U-turn and back take longer)."""
    min_reactuation_gap_s: float = 2.0
    """A loop actuated again sooner than this after it was left may be one vehicle's (module docstring)."""
    slack_m: float = 10.0
    """Added to the distance one car may cover (detector timing, a loop's extent across lanes)."""


def _xy(index: RoadIndex, msg: CalibrationMessage) -> tuple[float, float] | None:
    try:
        pose = index.pose_at(msg.section_id, msg.zone.start_s_m, index.lane(msg.lane_id).centre_offset_m)
    except (LookupError, ValueError):
        return None  # not in this database: the replay rejects it on its own
    return pose.x_m, pose.y_m


def other_vehicles_evidence(messages: Iterable[CalibrationMessage], index: RoadIndex,
                            bounds: OneVehicleBounds = OneVehicleBounds()) -> str | None:
    """The first proof (text naming the two messages) that ``messages`` hold crossings of more than one vehicle,
    or None (module docstring). Checked: each crossing against the next one and against every other one within
    ``min_recross_s`` (in actuation-time order; further pairs are covered by the chain of consecutive ones, up to
    the slack)."""
    seen: set[tuple[str, int]] = set()
    crossings: list[tuple[int, CalibrationMessage, tuple[float, float]]] = []
    for msg in messages:
        key = (msg.loop_id, msg.actuate_time_ns)
        if key in seen:
            continue
        seen.add(key)
        xy = _xy(index, msg)
        if xy is not None:
            crossings.append((msg.actuate_time_ns, msg, xy))
    crossings.sort(key=lambda c: c[0])
    window_ns = round(bounds.min_recross_s * 1e9)
    for i, (t_a, a, (xa, ya)) in enumerate(crossings):
        for j in range(i + 1, len(crossings)):
            t_b, b, (xb, yb) = crossings[j]
            if t_b - t_a > window_ns and j > i + 1:
                break
            dt_s = (t_b - t_a) * 1e-9
            left_ns = a.off_time_ns if a.off_time_ns is not None else t_a
            if (b.loop_id == a.loop_id and t_b - t_a < window_ns
                    and t_b - left_ns >= round(bounds.min_reactuation_gap_s * 1e9)):
                return (f"loop {a.loop_id} was actuated twice {dt_s:.2f} s apart (at {a.actuate_time_ns} and "
                        f"{b.actuate_time_ns} ns)")
            reach_m = bounds.max_speed_mps * dt_s + bounds.slack_m + a.zone.length_m + b.zone.length_m
            dist_m = math.hypot(xb - xa, yb - ya)
            if dist_m > reach_m:
                return (f"loops {a.loop_id} and {b.loop_id}, {dist_m:.0f} m apart, were actuated {dt_s:.2f} s apart "
                        f"(at {a.actuate_time_ns} and {b.actuate_time_ns} ns)")
    return None
