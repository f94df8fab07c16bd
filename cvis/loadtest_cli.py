"""``cvis loadtest``: the command (:func:`loadtest`, to mount with ``app.command("loadtest")(loadtest)``; :data:`app`
is a typer app holding only it, for ``cvis.cli.run(app, argv)``). The wiring is :mod:`cvis.loadtest`.
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cvis.errors import CliError, check_output_dir, check_output_file
from cvis.loadtest import (
    CAN_RATE_RANGE_HZ,
    LoadTestConfig,
    LoadTestResult,
    run_loadtest,
    simulated_world,
    write_json,
)
from cvis.loadtest import Progress as LoadProgress
from cvis.loadtest_plots import write_plots, write_sweep_plots
from cvis.loadtest_report import REAL_TIME_CRITERIA
from cvis.loadtest_sumo import sumo_world
from cvis.loadtest_sweep import parse_sizes, run_sweep, sweep_failure
from cvis.sim_run import SystemRunError
from cvis.termination import terminated

__all__ = ["HOLDS_REAL_TIME", "RING_DB", "app", "loadtest", "parse_lanes", "report_table", "size_hint",
           "sweep_table"]

_C = REAL_TIME_CRITERIA
HOLDS_REAL_TIME = (
    f"A run holds real time when its real-time factor (simulated s per wall s) is >= "
    f"{_C['real_time_factor_min']:g}, the position report lag (CAN time to the collector) p99 is <= "
    f"{_C['report_lag_p99_max_ms']:g} ms, at most {_C['late_frames_max_pct']:g} % of the CAN frames are sent more than "
    f"{_C['late_after_ms']:g} ms late (one worker turn + 30 ms: a worker falling behind) and no OBU queue "
    f"overflows.")

app = typer.Typer(add_completion=False, no_args_is_help=False)

RING_DB = Path("road_db/data/ring.json")
"""The bundled ring database (about 400 cars at once; the corridor about 30 per 80 s signal cycle), from the repo."""


def size_hint(message: str, road_db: Path | None, sumo: str | None) -> str:
    """``message`` (a world that cannot host the traffic) with, on the bundled corridor, where large sizes fit."""
    if road_db is not None or sumo is not None or "cars fit" not in message:
        return message
    return (f"{message}; for large sizes use --road-db {RING_DB} (about 400 cars at once; the corridor takes about "
            "30 cars per 80 s signal cycle)")


def _f(value: Any, unit: str = "", digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def report_table(report: dict[str, Any]) -> Table:
    """The terminal summary of a load test report (:func:`cvis.loadtest_report.build_report`)."""
    t = Table(title=f"cvis loadtest: {report['config']['obus']} OBUs, {report['config']['duration_s']:g} s")
    t.add_column("figure")
    t.add_column("value", justify="right")
    cal, assoc, lat = report["calibration"], report["association"], report["latency_ms"]
    t.add_row("calibrations sent / received / applied",
              f"{cal['sent']} / {cal['received']} / {cal['applied']} (actuations {cal['actuations']})")
    t.add_row("calibrations lost", str(cal["lost"]))
    undecided = assoc.get("undecided") or 0
    t.add_row("own crossings correct / missed",
              f"{assoc['correct']} / {assoc['missed']} of {assoc['crossings']} "
              f"(missed {_f(assoc['missed_pct'], ' %', 1)})"
              + (f", {undecided} after the end undecided" if undecided else ""))
    t.add_row("others' crossings wrongly accepted / ambiguous decisions", f"{assoc['wrong']} / {assoc['ambiguous']}")
    for rsu_id, row in sorted(report.get("loss", {}).get("calibrations", {}).get("per_rsu", {}).items()):
        if row.get("lost"):  # only the RSUs that lost any (the JSON has every RSU)
            t.add_row(f"calibrations lost from {rsu_id}", f"{row['lost']} of {row['sent']}")
    for key, label in (("actuation_to_obu", "latency actuation -> OBUs (every OBU that heard it)"),
                       ("actuation_to_collector", "latency actuation -> collector"),
                       ("actuation_to_rsu_put", "  of which actuation -> RSU's put"),
                       ("rsu_put_to_collector", "  and RSU's put -> collector"),
                       ("actuation_to_fix_report", "latency actuation -> fix in a report"),
                       ("report_to_collector", "latency report -> collector")):
        s = lat.get(key)
        if s is None:  # a report written before the split was measured
            continue
        t.add_row(f"{label} p50/p95/p99/max ms",
                  " / ".join(_f(s[k], "", 1) for k in ("p50", "p95", "p99", "max")))
    for status, row in report["accuracy"].items():
        t.add_row(f"{status}: along p50/p95/max m",
                  " / ".join(_f(row["along"][k]) for k in ("p50_m", "p95_m", "max_m")) + f" (n {row['n']})")
        t.add_row(f"{status}: across p50/p95/max m, lane %",
                  " / ".join(_f(row["across"][k]) for k in ("p50_m", "p95_m", "max_m"))
                  + f", {_f(row['lane_correct_pct'], ' %', 2)}")
    for row in report.get("by_distance", []):  # bins of distance since the last calibration (JSON's by_distance)
        if not row["n"]:
            continue
        span = (f"{row['from_m']:g}-{row['to_m']:g} m" if row["to_m"] is not None else f">= {row['from_m']:g} m")
        t.add_row(f"since calibration {span}",
                  f"along / across p95 {_f(row['along']['p95_m'])} / {_f(row['across']['p95_m'])} m, "
                  f"lane {_f(row['lane_correct_pct'], ' %', 1)} (n {row['n']})")
    pos = report["loss"]["positions"]
    t.add_row("positions published / received (loss)",
              f"{pos['published']} / {pos['received']} ({_f(pos['loss_pct'], ' %', 3)})")
    for name, p in report["processes"].items():
        t.add_row(f"{name}{' (' + str(p['obus']) + ' OBUs)' if p['obus'] else ''}: CPU during the run, RSS",
                  f"{_f(p.get('run_cpu_pct') or p['cpu_pct'], ' %', 1)}, {_f(p['rss_max_mb'], ' MB', 0)}")
    rt = report["realtime"]
    t.add_row("OBU cost: CPU ms per simulated s per OBU (workers)", _f(rt["obu_cpu_ms_per_sim_s"], " ms", 2))
    t.add_row("CPU cores used by all processes during the run", _f(rt["cpu_cores_used"], "", 2))
    t.add_row("real-time factor (sim s / wall s)", _f(rt["real_time_factor"], "", 3))
    late = rt.get("late_start_s") or 0.0
    t.add_row("late start (last process ready after the first CAN frame's time)",
              "no" if not late else f"{late:.1f} s: {rt.get('start_frames_left_out', 0)} CAN frames "
              f"({rt.get('start_late_frames_left_out', 0)} late) and {rt.get('start_reports_left_out', 0)} "
              "reports before it caught up not judged")
    t.add_row("holds real time (report lag p99, CAN frames > 50 ms late, worker overruns)",
              f"{'yes' if rt['holds_real_time'] else 'NO'} ({_f(rt['report_lag_p99_ms'], ' ms', 1)}, "
              f"{rt['can_frames_late']} of {rt['can_frames_sent']}, max {_f(rt['can_late_max_ms'], ' ms', 1)}"
              f"{' (the late start included)' if late else ''}, "
              f"{rt['worker_overruns']} of {rt['worker_turns']} turns)")
    if rt.get("verdict"):
        t.add_row("verdict", rt["verdict"])
    return t


def sweep_table(sweep: dict[str, Any]) -> Table:
    """The terminal summary of a sweep (:func:`cvis.loadtest_sweep.run_sweep`)."""
    t = Table(title=f"cvis loadtest --sweep: largest N that held real time: {sweep['largest_real_time'] or 'none'}")
    for col in ("N", "OBUs", "workers", "RTF", "lag p99 ms", "late %", "CPU ms/s/OBU", "cores", "lost", "wrong",
                "missed %", "lane %", "cal p99 ms OBUs / coll.", "real time"):
        t.add_column(col, justify="right")
    for r in sweep["rows"]:
        if r["obus"] is None:
            t.add_row(str(r["vehicles"]), "-", "-", "-", "-", "-", "-", "-", "-", "-", "-", "-", "-",
                      f"error: {str(r['error'])[:60]}")
            continue
        t.add_row(str(r["vehicles"]), str(r["obus"]), str(r["workers"]), _f(r["real_time_factor"], "", 3),
                  _f(r["report_lag_p99_ms"], "", 1), _f(r["can_late_pct"], "", 3), _f(r["obu_cpu_ms_per_sim_s"]),
                  _f(r["cpu_cores_used"]), str(r["lost"]), str(r["wrong"]), _f(r["missed_pct"], "", 1),
                  _f(r["lane_correct_pct"]),
                  f"{_f(r.get('obu_calibration_latency_p99_ms'), '', 1)} / "
                  f"{_f(r['calibration_latency_p99_ms'], '', 1)}",
                  ("yes" if r["holds_real_time"] else "NO")
                  + (f" (late start {r['late_start_s']:.1f} s)" if r.get("late_start_s") else ""))
    if any(f"--road-db {RING_DB}" in str(r.get("error") or "") for r in sweep["rows"]):
        t.caption = f"sizes that do not fit on the corridor: use --road-db {RING_DB} (about 400 cars at once)"
    return t


def parse_lanes(text: str) -> tuple[int, ...]:
    """``"0,1"`` -> ``(0, 1)``: the lane indices (0 = rightmost) cars depart in. ``CliError`` naming a bad item."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        if not item.isdigit() or int(item) > 15:
            raise CliError(f"--lanes: {item!r} is not a lane index (0 = rightmost, at most 15); e.g. --lanes 0,1")
        out.append(int(item))
    return tuple(sorted(set(out)))


@app.command("loadtest")
def loadtest(
    vehicles: Annotated[int | None, typer.Option("--vehicles", "-n", help=r"simulated vehicles \[default: 20]")] = None,
    duration: Annotated[float, typer.Option("--duration", help="simulated seconds, in [10, 3600]")] = 60.0,
    road_db: Annotated[Path | None, typer.Option("--road-db", help="road database (default: the bundled corridor; "
                                                 "any valid database hosts the scenario's topology streams)")] = None,
    headway_s: Annotated[float, typer.Option("--headway-s", help="platoon headway, s (front to front), "
                                             "in [0.8, 4]")] = 1.0,
    lanes: Annotated[str | None, typer.Option("--lanes", help="lane indices cars depart in, e.g. 0,1 "
                                              "(0 = rightmost; default: every lane)")] = None,
    rate_hz: Annotated[float, typer.Option("--rate-hz", help="CAN sample rate of the sim cars, Hz, in "
                                           f"[{CAN_RATE_RANGE_HZ[0]:g}, {CAN_RATE_RANGE_HZ[1]:g}] (50: the "
                                           "profile's own rates, vehicle speed 25 Hz; otherwise every "
                                           "message at this rate)")] = 50.0,
    report_rate_hz: Annotated[float, typer.Option("--report-rate-hz", help="position report rate of the OBUs, Hz, "
                                                  "in [0.1, 50]")] = 10.0,
    seed: Annotated[int, typer.Option("--seed", help="scenario seed")] = 0,
    obus_per_worker: Annotated[int | None, typer.Option("--obus-per-worker", help="OBUs hosted by one worker "
                                                        "process, in [1, 500] (default: two workers per core)")] = None,
    worker_tick_ms: Annotated[float, typer.Option("--worker-tick-ms", help="how often a worker steps its OBUs "
                                                  "(each reads the CAN frames due), ms, in [5, 200]; a frame "
                                                  "counts as late beyond one turn + 30 ms")] = 20.0,
    can_bus: Annotated[str, typer.Option("--can-bus", help="each OBU's python-can bus: replay (its CAN log as a bus "
                                         "interface, paced by the clock) or virtual (a feeder thread per worker "
                                         "sends the log onto a virtual channel: what that hop costs)")] = "replay",
    zenoh_mode: Annotated[str, typer.Option("--zenoh-mode", help="peer (default): RSUs, OBU workers and the "
                                            "collector also listen on loopback and, told of each other by the "
                                            "router, connect directly; client: every process a client of the "
                                            "router (each message takes the router hop)")] = "peer",
    streams: Annotated[str, typer.Option("--streams", help="auto | corridor | topology: the load scenario's "
                                         "streams (auto: the corridor's on the bundled corridor)")] = "auto",
    sweep: Annotated[str | None, typer.Option("--sweep", help="run these sizes in sequence, e.g. 10,50,100,200 "
                                              "(one run each; one JSON, a table, sweep.png with --plot) and report "
                                              "the largest that held real time. " + HOLDS_REAL_TIME)] = None,
    sumo: Annotated[str | None, typer.Option("--sumo", metavar="CONFIG.sumocfg", help="SUMO co-simulation: "
                                             "traffic, signals, loops and truth from this SUMO configuration, the "
                                             "road database from its network; --vehicles caps the vehicles with "
                                             "an OBU. 'example': the bundled example")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="write the report (or the sweep) as JSON here")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="write PNG plots into this directory")] = None,
    work_dir: Annotated[Path | None, typer.Option("--work-dir", help="keep the sim run and the logs here "
                                                  "(default: a temporary directory, removed)")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="daemons log at INFO")] = False,
) -> None:
    """Load-test calibration: N simulated vehicles through router, RSUs and OBU workers on loopback.

    The world is the load scenario on ``--road-db`` (the bundled corridor takes about 30 cars per 80 s signal
    cycle; ``road_db/data/ring.json`` about 400 at once). See ``--sweep`` for what "holds real time" means.
    """
    console = Console(stderr=True, soft_wrap=True)  # a line per message, also in a log (no wrapping at 80)
    if road_db is not None and not road_db.is_file():
        raise CliError(f"--road-db: no such file {road_db}")
    if out is not None:
        check_output_file(out, "--out")  # now, not after the run
    if sumo is not None:
        if sumo != "example" and not Path(sumo).is_file():
            raise CliError(f"--sumo: no such file {sumo}")
        if road_db is not None:
            raise CliError("--sumo imports the road database from the SUMO network: give --sumo or --road-db")
    if sweep is not None and vehicles is not None:
        raise CliError("give --vehicles or --sweep, not both")
    if vehicles is not None and not 1 <= vehicles <= 5000:
        raise CliError(f"--vehicles: {vehicles}: must be in [1, 5000]")
    if not 10.0 <= duration <= 3600.0:
        raise CliError(f"--duration: {duration:g} s: must be in [10, 3600] s")
    if not 0.8 <= headway_s <= 4.0:
        raise CliError(f"--headway-s: {headway_s:g} s: must be in [0.8, 4] s (a platoon at a shorter headway "
                       f"cannot be told apart by its loops)")
    if not CAN_RATE_RANGE_HZ[0] <= rate_hz <= CAN_RATE_RANGE_HZ[1]:
        raise CliError(f"--rate-hz: {rate_hz:g} Hz: the CAN sample rate must be in "
                       f"[{CAN_RATE_RANGE_HZ[0]:g}, {CAN_RATE_RANGE_HZ[1]:g}] Hz")
    if not 0.1 <= report_rate_hz <= 50.0:
        raise CliError(f"--report-rate-hz: {report_rate_hz:g} Hz: must be in [0.1, 50] Hz")
    if obus_per_worker is not None and not 1 <= obus_per_worker <= 500:
        raise CliError(f"--obus-per-worker: {obus_per_worker}: must be in [1, 500]")
    if not 5.0 <= worker_tick_ms <= 200.0:
        raise CliError(f"--worker-tick-ms: {worker_tick_ms:g} ms: must be in [5, 200] ms")
    if can_bus not in ("replay", "virtual"):
        raise CliError(f"--can-bus: {can_bus!r}: one of replay, virtual")
    if zenoh_mode not in ("client", "peer"):
        raise CliError(f"--zenoh-mode: {zenoh_mode!r}: one of client, peer")
    if streams not in ("auto", "corridor", "topology"):
        raise CliError(f"--streams: {streams!r}: one of auto, corridor, topology")
    try:
        sizes = parse_sizes(sweep) if sweep is not None else None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    for option, path in (("--work-dir", work_dir), ("--plot", plot)):
        if path is not None:
            check_output_dir(path, option)  # now, not after the run
    tmp = None if work_dir is not None else tempfile.TemporaryDirectory(prefix="cvis-loadtest-")
    root = work_dir if work_dir is not None else Path(tmp.name if tmp is not None else ".")
    cfg = LoadTestConfig(vehicles=vehicles or 20, duration_s=duration, work_dir=root, road_db=road_db,
                         headway_s=headway_s, seed=seed, obus_per_worker=obus_per_worker,
                         report_rate_hz=report_rate_hz, can_rate_hz=rate_hz,
                         lanes=parse_lanes(lanes) if lanes is not None else None, streams=streams, verbose=verbose,
                         can_bus=can_bus, worker_tick_s=worker_tick_ms / 1e3,
                         zenoh_mode="client" if zenoh_mode == "client" else "peer")
    reached_s = [0.0]  # simulated time reached, for the line an interruption prints
    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                      TimeElapsedColumn(), console=console, transient=True,
                      disable=not console.is_terminal) as bar:  # no terminal: plain lines instead (below)
            task = bar.add_task("sim time", total=duration, info="starting")

            plain_every_s = max(10.0, duration / 10.0)  # no terminal (a log, CI): a line this often instead
            next_plain = [plain_every_s]

            def on_progress(p: LoadProgress) -> None:
                reached_s[0] = max(p.sim_s, 0.0)
                info = (f"{p.sim_s:5.1f} s  {p.reports_per_s:6.0f} reports/s  {p.calibrations} calibrations  "
                        f"{p.accepted_reports} tracking  late frames {_f(p.late_frames_pct, ' %', 2)}  "
                        f"lag p99 {_f(p.report_lag_p99_ms, ' ms', 0)}")
                bar.update(task, completed=min(max(p.sim_s, 0.0), p.duration_s), info=info)
                if not console.is_terminal:
                    if p.sim_s < next_plain[0] - plain_every_s:  # a new run of a sweep
                        next_plain[0] = plain_every_s
                    if p.sim_s >= next_plain[0]:
                        console.print(f"  sim time {info.strip()}")
                        next_plain[0] = (p.sim_s // plain_every_s + 1) * plain_every_s

            def say(message: str) -> None:
                console.print(message)

            world = simulated_world if sumo is None else sumo_world(sumo)

            def run_one(c: LoadTestConfig, progress: Any, message: Any) -> LoadTestResult:
                try:
                    return run_loadtest(c, progress, message, world=world)
                except ValueError as exc:  # on the corridor: name the database large sizes fit on
                    raise ValueError(size_hint(str(exc), road_db, sumo)) from None

            if sizes is None:
                result: LoadTestResult = run_one(cfg, on_progress, say)
            else:
                def on_start(k: int, of: int, n: int) -> None:
                    bar.reset(task, total=duration, info="starting")
                    bar.update(task, description=f"sweep {k}/{of}: {n} vehicles")
                    console.print(f"sweep {k}/{of}: {n} vehicles for {duration:g} s")

                def on_done(row: dict[str, Any]) -> None:
                    if row["obus"] is None:
                        console.print(f"  {row['vehicles']} vehicles: {row['error']}")
                    else:
                        verdict = row.get("verdict") or ("holds real time" if row["holds_real_time"]
                                                         else "NOT real time")
                        console.print(f"  {row['vehicles']} vehicles: {verdict} "
                                      f"(RTF {_f(row['real_time_factor'], '', 3)}, lag p99 "
                                      f"{_f(row['report_lag_p99_ms'], ' ms', 1)}, "
                                      f"{_f(row['obu_cpu_ms_per_sim_s'], ' ms', 2)} CPU per sim s per OBU)")

                swept = run_sweep(sizes, cfg, on_start=on_start, on_done=on_done, on_progress=on_progress,
                                  on_message=say, run=run_one)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    except SystemRunError as exc:
        raise CliError(f"the system failed: {exc}") from None
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM (cvis.termination): every process is stopped by now
        console.print(f"interrupted ({'SIGTERM' if terminated() else 'Ctrl-C'}) at {reached_s[0]:.1f} s of "
                      f"simulated time: every process stopped, no report written")
        raise
    finally:
        if tmp is not None:
            tmp.cleanup()
    if sizes is not None:
        out_console = Console() if sys.stdout.isatty() else Console(width=150)  # 14 columns
        out_console.print(sweep_table(swept))
        if out is not None:
            write_json(swept, out)
            console.print(f"sweep: {out}")
        if plot is not None:
            for p in write_sweep_plots(swept, plot):
                console.print(f"plot: {p}")
        failure = sweep_failure(swept)
        if failure is not None:  # nothing ran at all: an error, not a result
            raise CliError(failure, exit_code=1)
        return
    Console().print(report_table(result.report))
    if out is not None:
        write_json(result.report, out)
        console.print(f"report: {out}")
    if plot is not None:
        for p in write_plots(result, plot):
            console.print(f"plot: {p}")
