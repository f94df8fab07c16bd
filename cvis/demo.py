"""``cvis demo``: the main job on the bundled default data (wiring only; the work is in the packages).

1. Load and validate the bundled road database; one line of summary (``cvis roaddb show`` has the tables).
2. Start a real Zenoh router (``cvis router`` as a subprocess on a free loopback port), open an RSU-side and an
   OBU-side client session, and send each message type through it with its protocol QoS; decode and compare.
3. The networked system for real (:mod:`cvis.system`): simulate the demo scenario (:mod:`sim.demo_scenario`: two
   cars side by side, a platoon at 1 s headway, a westbound car, through I1 and I2), start a router, the two RSU
   daemons and one OBU daemon per car as separate processes on loopback, show the live position table
   (:func:`cvis.watch.positions_table`) until the scenario ends (or ``--duration``, or Ctrl-C), then the summary:
   accuracy against the simulator's truth per vehicle and overall, calibration counts, association correctness,
   latency (:mod:`cvis.scoring`).
4. If the real Toyota RAV4 drive is there (``../shared/data/comma2k19-rav4-i280``), its reckoning with virtual
   loops every 250 m (:mod:`obu.eval_real`).
"""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Annotated

import typer
import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from cvis.errors import CliError, check_output_dir
from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher
from cvis.scoring import AccuracyRow, RunScore
from cvis.termination import sigterm_raises
from protocol import keys
from protocol.codec import decode_message, encode
from protocol.detector import LoopActuation
from protocol.envelope import Envelope
from protocol.position import PositionReport, PositionStatus, Provenance
from protocol.status import Heartbeat
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from road_db.summary import headline
from road_db.validate import validate
from rsu.calibration import build_calibration

console = Console(stderr=False, width=None if sys.stdout.isatty() else 160)  # a log file gets unfolded tables

RAV4_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "comma2k19-rav4-i280"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def router_process(endpoint: str, timeout_s: float = 20.0) -> Iterator[subprocess.Popen[str]]:
    """A ``cvis router`` subprocess listening on ``endpoint``; stopped with SIGTERM on exit."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "cvis", "router", "--listen", endpoint], stderr=subprocess.PIPE, text=True
    )
    try:
        stderr = proc.stderr
        if stderr is None:  # pragma: no cover - Popen with stderr=PIPE always has it
            raise CliError("router: no stderr pipe")
        ready = threading.Event()
        lines: list[str] = []

        def _read() -> None:
            for line in stderr:
                lines.append(line)
                if "listening on" in line:
                    ready.set()

        threading.Thread(target=_read, daemon=True).start()
        if not ready.wait(timeout_s):
            raise CliError(f"router did not start within {timeout_s:.0f} s: {''.join(lines).strip()}")
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def demo_messages(index: RoadIndex, now_ns: int) -> list[tuple[str, Envelope]]:
    """One message of each type, built from the road database: (key, message) pairs."""
    loop = index.db.loops[0]
    actuation = LoopActuation(
        sender_id=f"detector-{loop.rsu_id}", seq=0, sent_at_ns=now_ns, rsu_id=loop.rsu_id, loop_id=loop.id,
        on_time_ns=now_ns - 5_000_000, off_time_ns=now_ns + 195_000_000, occupancy_s=0.2,
    )
    calibration = build_calibration(index, actuation, sender_id=loop.rsu_id, seq=0, sent_at_ns=now_ns)
    lane = index.lane(loop.lane_id)
    s_m = loop.s_m + 12.0
    pose = index.pose_at(loop.section_id, s_m, lane.centre_offset_m)
    latlon = index.to_geodetic(pose.x_m, pose.y_m)
    position = PositionReport(
        sender_id="demo-car", seq=0, sent_at_ns=now_ns, vehicle_id="demo-car", t_ns=now_ns,
        status=PositionStatus.TRACKING, section_id=loop.section_id, lane_id=lane.id, s_m=s_m,
        distance_to_stop_line_m=index.distance_to_stop_line_m(loop.section_id, s_m), lateral_offset_m=0.0,
        x_m=pose.x_m, y_m=pose.y_m, lat_deg=latlon[0] if latlon else None, lon_deg=latlon[1] if latlon else None,
        heading_rad=pose.heading_rad, speed_mps=12.0, yaw_rate_rps=0.0, sigma_along_m=0.1, sigma_across_m=0.1,
        lane_confidence=0.99,
        provenance=Provenance(
            rsu_id=loop.rsu_id, loop_id=loop.id, actuate_time_ns=actuation.on_time_ns, distance_since_m=12.0,
            time_since_s=1.0,
        ),
    )
    heartbeat = Heartbeat(
        sender_id=loop.rsu_id, seq=0, sent_at_ns=now_ns, role="rsu", uptime_s=1.0,
        counters={"actuations_seen": 1, "messages_sent": 1},
    )
    return [
        (keys.detector_key_for(actuation), actuation),
        (keys.calibration_key_for(calibration), calibration),
        (keys.position_key_for(position), position),
        (keys.STATUS.build("rsu", loop.rsu_id), heartbeat),
    ]


def exchange(endpoint: str, messages: list[tuple[str, Envelope]], timeout_s: float = 10.0) -> list[dict[str, object]]:
    """Publish ``messages`` from one client session, receive them in another; return one row per message."""
    settings = ZenohSettings(mode="client", connect=[endpoint])
    received: dict[str, tuple[bytes, int]] = {}
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:  # no zenoh calls, no blocking in here
        received[str(sample.key_expr)] = (sample.payload.to_bytes(), time.perf_counter_ns())
        if len(received) == len(messages):
            done.set()

    sent_at: dict[str, int] = {}
    with zenoh.open(zenoh_config(settings)) as rsu_side, zenoh.open(zenoh_config(settings)) as obu_side:
        obu_side.declare_subscriber(f"{keys.PREFIX}/**", on_sample)
        time.sleep(0.3)  # let the subscription reach the router before publishing
        for key, msg in messages:
            spec = keys.spec_of_key(key)
            qos = spec.qos or keys.CALIBRATION_QOS
            publisher = declare_publisher(rsu_side, key, qos)
            sent_at[key] = time.perf_counter_ns()
            publisher.put(encode(msg))
        done.wait(timeout_s)
    rows: list[dict[str, object]] = []
    for key, msg in messages:
        got = received.get(key)
        decoded = decode_message(got[0]) if got else None
        rows.append({
            "key": key, "type": msg.type, "bytes": len(got[0]) if got else 0,
            "latency_ms": (got[1] - sent_at[key]) / 1e6 if got else None, "equal": decoded == msg,
        })
    return rows


# --- stage 3: the summary tables -----------------------------------------------------------------------------------


def _m(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.2f}"


def _pct(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.1f} %"


def accuracy_table(rows: Sequence[AccuracyRow]) -> Table:
    """Along / across |error| (mean, p95, max, metres) and lane correct %, one row per :class:`AccuracyRow`."""
    table = Table("vehicle", "status", "reports", "along mean", "along p95", "along max", "across mean",
                  "across p95", "across max", "lane correct",
                  title="accuracy against the simulator's truth (front bumper, true lane frame, m)")
    for i, r in enumerate(rows):
        if r.label == "all" and i > 0 and rows[i - 1].label != "all":
            table.add_section()
        table.add_row(r.label, r.status, str(r.n), _m(r.along.mean_m), _m(r.along.p95_m), _m(r.along.max_m),
                      _m(r.across.mean_m), _m(r.across.p95_m), _m(r.across.max_m),
                      f"{_pct(r.lane_correct_pct)} of {r.n_lane}")
    return table


def association_table(score: RunScore) -> Table:
    """Per OBU: calibrations it received / accepted / rejected / ambiguous (its status counters) and whether each
    accepted crossing was its own (correct), another car's (wrong), and its own crossings not accepted (missed)."""
    table = Table("vehicle", "received", "accepted", "rejected", "ambiguous", "own crossings", "correct", "wrong",
                  "missed", title="calibration association per OBU (truth: who actuated each loop)")
    for vid, a in sorted(score.association.items()):
        c = score.counts.obu.get(vid, {})

        def n(name: str, counts: dict[str, int] = c) -> str:
            return str(counts[name]) if name in counts else "?"

        wrong = ", ".join(f"{loop} {t:.1f} s ({'/'.join(who)})" for loop, t, who in a.wrong)
        missed = ", ".join(f"{loop} {t:.1f} s" for loop, t in a.missed)
        table.add_row(vid, n("calibrations_received"), n("calibrations_accepted"), n("calibrations_rejected"),
                      n("calibrations_ambiguous"), str(a.own), str(len(a.correct)),
                      f"[red]{len(a.wrong)}: {wrong}[/red]" if a.wrong else "0",
                      f"{len(a.missed)}: {missed}" if a.missed else "0")
    return table


def counts_text(score: RunScore) -> Text:
    rsu = ", ".join(f"{r} {c['messages_sent']}" for r, c in sorted(score.counts.rsu.items()))
    cl, fl = score.calibration_latency, score.fix_latency
    lines = [
        f"actuations in the run {score.actuations}; calibrations sent by the RSUs {score.counts.sent} ({rsu}); "
        f"received by the collector {score.calibrations_received}; position reports received {score.reports_received}",
        f"association: {score.correct} correct, {score.wrong} wrong, {score.missed} missed",
        f"latency actuation -> calibration at the collector: p50 {_m(cl.p50_ms)} ms, p95 {_m(cl.p95_ms)} ms, "
        f"max {_m(cl.max_ms)} ms ({cl.n}); actuation -> first report with the fix: p50 {_m(fl.p50_ms)} ms, "
        f"max {_m(fl.max_ms)} ms ({fl.n}; the OBU waits for rival crossings before it decides)",
    ]
    if score.counts.unanswered:
        lines.append(f"no status from: {', '.join(score.counts.unanswered)}")
    return Text("\n".join(lines))


def scenario_table(index: RoadIndex, run_dir: Path, t0_ns: int) -> Table:
    """The run's loop actuations (truth: who crossed), sim seconds after ``t0_ns``."""
    from cvis.system import load_actuations

    table = Table("sim s", "loop", "RSU", "vehicle(s)", title="loop crossings of the run (truth)")
    for a in load_actuations(run_dir):
        table.add_row(f"{(a.on_time_ns - t0_ns) / 1e9:.2f}", a.loop_id, index.loop(a.loop_id).rsu_id,
                      ", ".join(a.vehicle_ids))
    return table


def run_system_stage(index: RoadIndex, road_db_path: Path, out: Path | None, duration_s: float | None) -> RunScore:
    """Stage 3 (module docstring): returns the score; prints progress, the live table and the summary."""
    from cvis.system import System, SystemConfig, SystemRunError
    from cvis.watch import WatchState, positions_table
    from sim.demo_scenario import write_demo_run

    tmp = None if out is not None else tempfile.TemporaryDirectory(prefix="cvis-demo-")
    run_dir = out if out is not None else Path(tmp.name) / "run"  # type: ignore[union-attr]
    stop = threading.Event()

    def _on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        t_sim = time.monotonic()
        summary = write_demo_run(index, run_dir)
        console.print(f"simulated {len(summary['vehicles'])} cars for {summary['duration_s']:g} s in "
                      f"{time.monotonic() - t_sim:.1f} s -> {run_dir}")
        console.print(scenario_table(index, run_dir, int(summary["t0_ns"])))
        system = System(SystemConfig(run_dir=run_dir, road_db=road_db_path))
        try:
            system.start(on_progress=lambda msg: console.print(f"  {msg}"))
            end_s = system.run.duration_s if duration_s is None else min(duration_s, system.run.duration_s)
            state = WatchState()
            col = system.collector
            if col is None:  # pragma: no cover - start() opens it
                raise SystemRunError("collector not open")
            with Live(console=console, refresh_per_second=4, transient=False) as live:
                while not stop.is_set() and system.sim_s() < end_s:
                    stop.wait(0.25)
                    col.drain()
                    system.check_alive()
                    state.latest = dict(col.latest)
                    state.received = len(col.reports)
                    live.update(Group(positions_table(state, time.time_ns(), console.width), Text(
                        f"sim {max(system.sim_s(), 0.0):5.1f} / {end_s:.0f} s   reports {len(col.reports)}   "
                        f"calibrations {len(col.calibrations)}   (Ctrl-C: stop and summarise)", style="dim")))
            if stop.is_set():
                console.print("stopped early: summarising what was received")
            final = system.query_all_status(timeout_s=3.0)
            exits = system.shutdown()
        finally:
            system.close()
        bad = [f"{e.name} {e.signal_name}: exit {e.returncode}{' (killed)' if e.killed else ''}"
               for e in exits.values() if e.returncode != 0 or e.killed]
        console.print(f"all {len(exits)} processes stopped" + (f"; [red]{'; '.join(bad)}[/red]" if bad else
                                                               " cleanly (exit 0)"))
        score = system.score(final)
        console.print(accuracy_table(score.accuracy))
        console.print(association_table(score))
        console.print(counts_text(score))
        console.print(f"logs of every process: {system.log_dir}" if out is not None else
                      "(run with --out DIR to keep the run, its logs and the OBU state files)")
        return score
    except SystemRunError as exc:
        raise CliError(str(exc), exit_code=1) from None
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if tmp is not None:
            tmp.cleanup()


def real_drive_stage() -> None:
    """Stage 4: the RAV4 drive with virtual loops every 250 m (skipped without the data)."""
    from obu.eval_real import DriveDataError, load_drive, run_real

    try:
        drive = load_drive(RAV4_DIR)
    except DriveDataError as exc:
        console.print(f"skipped: {exc}")
        return
    (row,) = run_real(drive, (250.0,), ("ours",))
    console.print(f"{drive.length_m:.0f} m, {drive.duration_s:.0f} s, {row.n_fixes} virtual loops 250 m apart "
                  f"(method ours): along |error| mean {row.along.mean_m:.2f} m, p95 {row.along.p95_m:.2f} m, "
                  f"max {row.along.max_m:.2f} m; across mean {row.cross.mean_m:.2f} m, p95 {row.cross.p95_m:.2f} m, "
                  f"max {row.cross.max_m:.2f} m (`cvis eval real` for every spacing and the paper's method)")


def demo(
    road_db_path: Annotated[Path | None, typer.Option("--road-db", help="road database (default: bundled)")] = None,
    duration: Annotated[float | None, typer.Option("--duration", min=1.0, help="seconds of the live stage (default: "
                                                   "the whole scenario, about 45 s)")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="keep the sim run, logs and state files here")] = None,
) -> None:
    """Run the main job on the bundled default data: the networked system with simulated cars, scored."""
    if out is not None:
        check_output_dir(out, "--out")  # now, not after the first stages
    with sigterm_raises():  # a kill stops the router, the RSUs and the OBUs too (cvis.termination)
        _demo(road_db_path, duration, out)


def _demo(road_db_path: Path | None, duration: float | None, out: Path | None) -> None:
    path = road_db_path or default_db_path()
    db = load_road_db(path)
    index = RoadIndex.build(db)
    problems = validate(db)
    console.rule(f"1. Road database: {path.name}")
    console.print(f"{db.name}: {headline(index)}; validation: {'ok' if not problems else f'{len(problems)} problems'}")
    if problems:
        raise CliError(f"{path}: {len(problems)} validation problem(s)", exit_code=1)

    console.rule("2. Every message type through a real Zenoh router on loopback")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with router_process(endpoint):
        rows = exchange(endpoint, demo_messages(index, time.time_ns()))
    table = Table("type", "bytes", "latency ms", "decoded == sent")
    table.add_column("key", no_wrap=True)
    for r in rows:
        lat = r["latency_ms"]
        table.add_row(str(r["type"]), str(r["bytes"]), "-" if lat is None else f"{lat:.2f}",
                      "yes" if r["equal"] else "[red]NO[/red]", str(r["key"]))
    console.print(table)
    if not all(r["equal"] for r in rows):
        raise CliError("a message did not arrive intact through the router", exit_code=1)

    console.rule("3. The system: router, RSUs of the database, one OBU process per simulated car")
    score = run_system_stage(index, path, out, duration)

    console.rule("4. A real drive (Toyota RAV4, comma2k19): reckoning between virtual loops 250 m apart")
    real_drive_stage()
    if score.wrong:
        raise CliError(f"{score.wrong} crossing(s) accepted by the wrong OBU", exit_code=1)
