"""A lane-change assistant's view of one road section: who is in which lane, nearest the stop line first.

Subscribes to the lane-level position stream of one section (``cvis/v1/position/<section>/*``) through a Zenoh
router and, once a second, prints the vehicles per lane with their distance to the stop line and the gap to the
vehicle ahead in the same lane. Only ``tracking`` reports place a vehicle in a lane: a ``degraded`` one is on the
section but its lane is not known to lane level (1-sigma across >= 0.5 m, or stale inputs), so it is listed apart
("lane unknown"); ``acquiring`` and ``lost`` ones are left out. A vehicle not heard of for 1 s is dropped (it left
the section, or its OBU stopped). A distance to the stop line is ``-`` on a section without one.

    python examples/lane_neighbours.py --connect tcp/127.0.0.1:7447 --section e_link --duration 30

It waits up to ``--connect-timeout`` seconds for the router; Ctrl-C stops it like the end of ``--duration``.
The zenoh callback only queues the bytes (it must never block); the main thread decodes (a bad report is printed
and skipped), keeps the newest report per vehicle and prints. Everything on the wire comes from ``protocol`` (keys
and the strict decoder).
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time

from cvis.net import ZenohSettings, open_session_retrying
from protocol import keys
from protocol.codec import decode_position_report
from protocol.errors import ProtocolError
from protocol.position import PositionReport, PositionStatus

UNKNOWN_LANE = "lane unknown"


def neighbours(latest: dict[str, PositionReport], now_ns: int, max_age_s: float = 1.0) -> dict[str, list[str]]:
    """Per lane, the vehicles nearest the stop line first, as ``"car3 42.1 m (gap 12.0 m)"`` lines; the degraded
    ones (on the section, lane not known) under :data:`UNKNOWN_LANE`, last."""
    lanes: dict[str, list[PositionReport]] = {}
    unsure: list[PositionReport] = []
    for r in latest.values():
        if (now_ns - r.t_ns) / 1e9 > max_age_s or r.section_id is None:
            continue
        if r.status is PositionStatus.TRACKING and r.lane_id is not None:
            lanes.setdefault(r.lane_id, []).append(r)
        elif r.status is PositionStatus.DEGRADED:
            unsure.append(r)
    out: dict[str, list[str]] = {}
    for lane, cars in [*sorted(lanes.items()), *([(UNKNOWN_LANE, unsure)] if unsure else [])]:
        cars.sort(key=lambda r: r.s_m or 0.0, reverse=True)  # s grows downstream: the first is ahead
        lines = []
        for ahead, car in zip([None, *cars], cars, strict=False):
            stop = "-" if car.distance_to_stop_line_m is None else f"{car.distance_to_stop_line_m:.1f} m"
            gap = ("" if ahead is None or lane == UNKNOWN_LANE
                   else f" (gap {(ahead.s_m or 0.0) - (car.s_m or 0.0):.1f} m)")
            lines.append(f"{car.vehicle_id} {stop}{gap}")
        out[lane] = lines
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="router endpoint")
    parser.add_argument("--section", default="e_link", help="road section to watch")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds to run")
    parser.add_argument("--every", type=float, default=1.0, help="seconds between printouts")
    parser.add_argument("--connect-timeout", type=float, default=10.0, help="seconds to wait for the router")
    args = parser.parse_args(argv)

    inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    latest: dict[str, PositionReport] = {}
    try:
        session = open_session_retrying(ZenohSettings(mode="client", connect=[args.connect]), threading.Event(),
                                        args.connect_timeout)
    except ConnectionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    assert session is not None  # no stop event is ever set
    with session:
        session.declare_subscriber(keys.position_section_selector(args.section),
                                   lambda sample: inbox.put(sample.payload.to_bytes()))
        deadline = time.monotonic() + args.duration
        next_print = time.monotonic() + args.every
        try:
            while time.monotonic() < deadline:
                try:
                    report = decode_position_report(inbox.get(timeout=0.05))
                    latest[report.vehicle_id] = report
                except queue.Empty:
                    pass
                except ProtocolError as exc:
                    print(f"bad report: {exc}")
                if time.monotonic() >= next_print:
                    next_print += args.every
                    rows = neighbours(latest, time.time_ns())
                    print(f"{args.section}: " + ("; ".join(f"{lane}: {', '.join(cars)}" for lane, cars in rows.items())
                                                 or "no vehicle"), flush=True)
        except KeyboardInterrupt:  # Ctrl-C: stop like the end of --duration
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
