"""``cvis watch positions|calibrations``: subscribe to the streams and show them live (or as JSON Lines).

Wiring only: the zenoh callback decodes the payload and hands it to the main thread through a queue (it never
blocks or calls zenoh); the main thread keeps the newest report per vehicle and renders a rich table, or prints
each message as one JSON line with ``--json``. Bad payloads are counted and shown, never fatal.
"""

from __future__ import annotations

import json
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import FrameType
from typing import Annotated

import typer
import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from cvis.net import DEFAULT_ROUTER_ENDPOINT, ZenohSettings, open_session_retrying
from protocol import keys
from protocol.calibration import CalibrationMessage
from protocol.codec import decode_calibration, decode_position_report
from protocol.errors import ProtocolError
from protocol.position import PositionReport

app = typer.Typer(no_args_is_help=True, help="Subscribe to the position and calibration streams.")

ConnectOpt = Annotated[
    list[str] | None, typer.Option("--connect", "-e", help=f"router endpoint (default {DEFAULT_ROUTER_ENDPOINT})")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="print each message as one JSON line (for piping)")]
DurationOpt = Annotated[float | None, typer.Option("--duration", min=0.0, help="stop after this many seconds")]
CountOpt = Annotated[int | None, typer.Option("--count", min=1, help="stop after this many messages")]
ConnectTimeoutOpt = Annotated[float, typer.Option(
    "--connect-timeout", min=0.0, max=3600.0, help="seconds to keep trying to reach the router before giving up")]


@dataclass
class WatchState:
    """What the watcher has seen (main thread only)."""

    latest: dict[str, PositionReport] = field(default_factory=dict)
    calibrations: list[CalibrationMessage] = field(default_factory=list)
    received: int = 0
    bad: int = 0
    last_error: str = ""


def _fmt(value: float | None, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)


#: Narrower terminals (an 80-column ``docker compose attach``) get the compact table.
WIDE_TABLE_COLUMNS = 120


def positions_table(state: WatchState, now_ns: int, width: int = WIDE_TABLE_COLUMNS) -> Table:
    """One row per vehicle: its newest report; ``age`` is the time since the report's ``t_ns``, the flags follow
    the status (``can_timeout``: the position is held, not reckoned; ``ambiguous_lane``, ...). Below
    :data:`WIDE_TABLE_COLUMNS` columns the table keeps what tells who is where (status, lane, position along the
    section, 1-sigma across, age) and the cells fold rather than being cut."""
    wide = width >= WIDE_TABLE_COLUMNS
    table = Table(title="positions")
    headers = (["vehicle", "status", "section", "lane", "s m", "to stop line m", "speed m/s", "1-sigma m (al/ac)",
                "lane conf", "last calibration", "age s"] if wide else
               ["vehicle", "status", "lane", "s m", "to stop m", "σ across m", "age s"])
    for header in headers:
        table.add_column(header, overflow="fold")
    for vid in sorted(state.latest):
        r = state.latest[vid]
        status = " ".join((r.status.value, *r.flags))
        age = f"{(now_ns - r.t_ns) / 1e9:.1f}"
        if not wide:
            table.add_row(vid, status, r.lane_id or r.section_id or "-", _fmt(r.s_m), _fmt(r.distance_to_stop_line_m),
                          _fmt(r.sigma_across_m, ".2f"), age)
            continue
        prov = r.provenance
        cal = f"{prov.rsu_id}/{prov.loop_id}" if prov else "-"
        since = f"{_fmt(prov.distance_since_m)} m, {_fmt(prov.time_since_s)} s" if prov else "-"
        sig = f"{_fmt(r.sigma_along_m, '.2f')} / {_fmt(r.sigma_across_m, '.2f')}"
        table.add_row(vid, status, r.section_id or "-", r.lane_id or "-", _fmt(r.s_m),
                      _fmt(r.distance_to_stop_line_m), _fmt(r.speed_mps), sig, _fmt(r.lane_confidence, ".2f"),
                      f"{cal} ({since})", age)
    return table


def calibrations_table(state: WatchState, rows: int = 20) -> Table:
    """The newest calibration messages."""
    table = Table("actuated (UTC ns)", "rsu", "section", "loop", "lane", "seq", "downstream", title="calibrations")
    for m in state.calibrations[-rows:]:
        table.add_row(str(m.actuate_time_ns), m.rsu_id, m.section_id, m.loop_id, m.lane_id, str(m.seq),
                      ", ".join(f"{d.loop_id} {d.distance_m:.1f} m" for d in m.downstream[:3]))
    return table


def _run(
    selector: str,
    decode: Callable[[bytes], PositionReport | CalibrationMessage],
    connect: list[str] | None,
    as_json: bool,
    duration_s: float | None,
    count: int | None,
    render: Callable[[WatchState], Table],
    connect_timeout_s: float = 10.0,
) -> None:
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    stop = threading.Event()

    def _handler(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _handler)

    def on_sample(sample: zenoh.Sample) -> None:  # no zenoh calls, no blocking
        inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    state = WatchState()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    settings = ZenohSettings(mode="client", connect=connect or [DEFAULT_ROUTER_ENDPOINT])
    console = Console(stderr=True)
    # the router may come up after the watcher; an unreachable one ends in ``error: cannot join ...`` (ConnectionError)
    opened = open_session_retrying(settings, stop, connect_timeout_s)
    if opened is None:  # interrupted while waiting for the router
        return
    with opened as session:
        session.declare_subscriber(selector, on_sample)
        live = None if as_json else Live(render(state), console=console, refresh_per_second=4)
        if live is not None:
            live.start()
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                if count is not None and state.received >= count:
                    break
                try:
                    key, payload = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    msg = decode(payload)
                except ProtocolError as exc:
                    state.bad += 1
                    state.last_error = f"{key}: {exc}"
                    continue
                state.received += 1
                if isinstance(msg, PositionReport):
                    state.latest[msg.vehicle_id] = msg
                else:
                    state.calibrations.append(msg)
                    del state.calibrations[:-1000]
                if as_json:
                    sys.stdout.write(json.dumps({"key": key, **msg.model_dump(mode="json")}) + "\n")
                    sys.stdout.flush()
                elif live is not None:
                    footer = Text(f"{state.received} received, {state.bad} bad {state.last_error}", style="dim")
                    live.update(Group(render(state), footer))
        finally:
            if live is not None:
                live.stop()
    if state.bad:
        console.print(f"{state.bad} bad payload(s); last: {state.last_error}")


@app.command("positions")
def positions(
    section: Annotated[str | None, typer.Option("--section", help="only this road section")] = None,
    vehicle: Annotated[str | None, typer.Option("--vehicle", help="only this vehicle")] = None,
    connect: ConnectOpt = None,
    as_json: JsonOpt = False,
    duration: DurationOpt = None,
    count: CountOpt = None,
    connect_timeout: ConnectTimeoutOpt = 10.0,
) -> None:
    """Live table of the lane-level position streams (newest report per vehicle)."""
    if section is not None and vehicle is not None:
        selector = keys.position_key(section, vehicle)
    elif section is not None:
        selector = keys.position_section_selector(section)
    elif vehicle is not None:
        selector = keys.position_vehicle_selector(vehicle)
    else:
        selector = keys.position_all_selector()
    width = Console(stderr=True).width
    _run(selector, decode_position_report, connect, as_json, duration, count,
         lambda st: positions_table(st, time.time_ns(), width), connect_timeout)


@app.command("calibrations")
def calibrations(
    section: Annotated[str | None, typer.Option("--section", help="only this road section")] = None,
    connect: ConnectOpt = None,
    as_json: JsonOpt = False,
    duration: DurationOpt = None,
    count: CountOpt = None,
    connect_timeout: ConnectTimeoutOpt = 10.0,
) -> None:
    """Live table of the calibration messages the RSUs broadcast."""
    selector = keys.calibration_section_selector(section) if section else keys.calibration_all_selector()
    _run(selector, decode_calibration, connect, as_json, duration, count, calibrations_table, connect_timeout)
