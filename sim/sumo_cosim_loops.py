"""SUMO's loop passages as the sim's actuations, and which SUMO vehicles can carry an OBU (pure).

:func:`detect` feeds the exact passages SUMO's instantInductionLoops report (front bumper on, rear bumper off)
through the sim's detector cards (:class:`sim.detectors.LoopDetectors`), in time order, so the actuations get the
same scan quantisation, jitter and truth records as in ``cvis sim run``; they are then numbered per sender in
on-time order.

:func:`equip` decides, per SUMO vehicle, when its OBU starts. An OBU learns where it is from a **start hint**, the
section and lane of the first loop it will cross (:func:`cvis.sim_run.start_hints`): while acquiring it takes the
first crossing of that section and lane that is alone in the OBU's acquisition window
(:mod:`obu.association`). The sim's own scenarios are built so that no other car crosses that loop between a
car's departure and its own crossing; SUMO traffic is not, and cars queue through the same loop one after another.
So each car's OBU (its CAN log, its truth, its crossings) starts ``margin_s`` (0.3 s) after the last **rival**
actuation -- one of another vehicle on a loop of the same section and lane -- before its own first crossing, and
never before the car enters the network: as if the car had been parked there. A rival's calibration then predates
the OBU's first sample and cannot be taken. A car whose first crossing has a rival less than ``min_lead_s`` (1 s)
before it (its OBU would start too late to reckon the crossing) or within ``window_s`` after it (in the OBU's
acquisition window: two lone candidates, both ambiguous), or that changes lanes over it (a first fix takes the
body as parallel to the lane), or that crosses no loop, stays **traffic**: no OBU; it
still actuates loops and is named in the actuation truth. A queue released at a green light crosses the loop at
about 2 s headways, so most cars of a queue stay traffic. Times are ns on the sim clock.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from obu.association import AssociationConfig
from road_db.index import RoadIndex
from sim.detectors import Crossing, DetectorConfig, DetectorEvent, LoopDetectors, loop_zones
from sim.sumo_cosim_sumo import INSTANT_PREFIX
from sim.sumo_cosim_traces import LoopEvent

__all__ = ["Detected", "Equipping", "detect", "equip"]


@dataclass(frozen=True)
class Detected:
    """Actuations (on-time order, numbered per sender), every vehicle's crossings (entry order), the actuations
    the scan missed, and the events of detectors that are not one of our instant loops."""

    events: list[DetectorEvent]
    crossings: list[Crossing]
    missed_by_scan: int
    unknown_events: int


def detect(index: RoadIndex, events: Iterable[LoopEvent], loop_of: Mapping[str, str], vehicle_of: Callable[[str], str],
           sim_ns: Callable[[float], int], t_end_ns: int, config: DetectorConfig, seed: int) -> Detected:
    """Run SUMO's loop events (time order) through the detector cards (module docstring). ``loop_of`` maps SUMO
    detector IDs to loop IDs; ``vehicle_of`` SUMO vehicle IDs to ours; ``sim_ns`` SUMO seconds to sim ns."""
    zones = loop_zones(index)
    k_of = {z.loop_id: k for k, z in enumerate(zones)}
    cards = LoopDetectors(zones, config, seed=seed * 7919 + 17)
    out: list[DetectorEvent] = []
    open_: dict[tuple[str, str], int] = {}
    crossings: list[Crossing] = []
    unknown = 0
    for ev in events:
        loop_id = loop_of.get(ev.detector[len(INSTANT_PREFIX):]) if ev.detector.startswith(INSTANT_PREFIX) else None
        if loop_id is None:
            unknown += 1
            continue
        t = sim_ns(ev.t_s)
        vid = vehicle_of(ev.sumo_vehicle)
        cards.flush(t, out)
        if ev.state == "enter":
            cards.on_entry(k_of[loop_id], vid, t, out)
            open_[(loop_id, vid)] = t
        else:
            cards.on_exit(k_of[loop_id], vid, t)
            entry = open_.pop((loop_id, vid), None)
            if entry is not None:
                crossings.append(Crossing(loop_id, vid, entry, t))
    cards.flush(t_end_ns, out)
    crossings.extend(Crossing(lp, vid, t, None) for (lp, vid), t in open_.items())
    crossings.sort(key=lambda c: (c.entry_t_ns, c.loop_id, c.vehicle_id))
    out.sort(key=lambda e: (e.actuation.on_time_ns, e.actuation.loop_id))
    seqs: dict[str, int] = {}
    numbered = []
    for e in out:
        seq = seqs.get(e.actuation.sender_id, 0)
        seqs[e.actuation.sender_id] = seq + 1
        numbered.append(DetectorEvent(e.actuation.model_copy(update={"seq": seq}), e.truth))
    return Detected(numbered, crossings, cards.missed_by_scan, unknown)


@dataclass(frozen=True)
class Equipping:
    """When each equipped vehicle's OBU starts (ns), in candidate order; why the others stay traffic."""

    start_ns: dict[str, int]
    traffic: dict[str, str]


def equip(index: RoadIndex, candidates: Mapping[str, int], detected: Detected, *, margin_s: float = 0.3,
          min_lead_s: float = 1.0, window_s: float | None = None, limit: int | None = None,
          heading_off_rad: Callable[[str, int], float] | None = None, max_heading_off_rad: float = 0.02
          ) -> Equipping:
    """The OBU start of each candidate (vehicle -> the time it entered the network) that can acquire from its
    start hint (module docstring), at most ``limit`` of them, in candidate order. ``window_s`` defaults to the
    OBU's acquisition window (:attr:`obu.association.AssociationConfig.acquire_window_s`) plus 50 ms (detector
    scan and jitter). ``heading_off_rad(vehicle, t_ns)``: how far the body heading is from the lane's around a
    time; a car more than ``max_heading_off_rad`` off at its first crossing changes lanes over the loop."""
    if window_s is None:
        window_s = AssociationConfig().acquire_window_s + 0.05
    first: dict[str, Crossing] = {}
    for c in detected.crossings:
        first.setdefault(c.vehicle_id, c)
    by_lane: dict[tuple[str, str], list[DetectorEvent]] = {}
    for e in detected.events:
        loop = index.loop(e.actuation.loop_id)
        by_lane.setdefault((loop.section_id, loop.lane_id), []).append(e)
    margin_ns, lead_ns, window_ns = round(margin_s * 1e9), round(min_lead_s * 1e9), round(window_s * 1e9)
    start: dict[str, int] = {}
    traffic: dict[str, str] = {}
    for vid, entered_ns in candidates.items():
        if limit is not None and len(start) >= limit:
            traffic[vid] = "over max_vehicles"
            continue
        cross = first.get(vid)
        if cross is None:
            traffic[vid] = "crosses no loop"
            continue
        loop = index.loop(cross.loop_id)
        acts = by_lane.get((loop.section_id, loop.lane_id), [])
        own = [e for e in acts if e.actuation.loop_id == cross.loop_id and vid in e.truth.vehicle_ids
               and e.truth.entry_t_ns <= cross.entry_t_ns + 1]
        if not own or len(own[-1].truth.vehicle_ids) > 1:
            traffic[vid] = "its first actuation is shared with another vehicle" if own else "first crossing unseen"
            continue
        on_ns = own[-1].actuation.on_time_ns
        if heading_off_rad is not None and heading_off_rad(vid, cross.entry_t_ns) > max_heading_off_rad:
            traffic[vid] = "changes lanes over its first loop"
            continue
        rivals = [e.actuation.on_time_ns for e in acts if vid not in e.truth.vehicle_ids]
        if any(on_ns - lead_ns < t <= on_ns + window_ns for t in rivals):
            traffic[vid] = "another vehicle crosses its first loop lane just before or after it"
            continue
        before = [t for t in rivals if t <= on_ns - lead_ns]
        t_start = max([entered_ns, *(t + margin_ns for t in before)])
        if t_start > on_ns - lead_ns + margin_ns:
            traffic[vid] = "enters the network too close to its first loop"
            continue
        start[vid] = t_start
    return Equipping(start, traffic)
