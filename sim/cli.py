"""``cvis sim ...``: argument parsing only (the work is in :mod:`sim.world`, :mod:`sim.scenarios`, :mod:`sim.output`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from cvis.errors import CliError, check_output_dir

MAX_DURATION_S = 86_400.0
"""The longest run `cvis sim run --duration` takes (a day of simulated time)."""

app = typer.Typer(no_args_is_help=True, help="The vehicle simulator with ground truth.")


def _parse_options(items: list[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CliError(f"--option {item!r}: expected KEY=VALUE")
        try:
            out[key] = int(value)
        except ValueError:
            try:
                out[key] = float(value)
            except ValueError:
                out[key] = value
    return out


@app.command("scenarios")
def scenarios_cmd() -> None:
    """List the named scenarios."""
    from sim.scenarios import SCENARIOS

    for name, fn in SCENARIOS.items():
        typer.echo(f"{name:14s} {(fn.__doc__ or '').strip().splitlines()[0] if fn.__doc__ else ''}")


@app.command("run")
def run_cmd(
    scenario: Annotated[str, typer.Option("--scenario", "-s", help="scenario name (see `cvis sim scenarios`)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="output directory")],
    seed: Annotated[int, typer.Option("--seed", help="scenario and sensor seed")] = 0,
    duration: Annotated[float | None, typer.Option("--duration", help="simulated seconds (default: the "
                                                   "scenario's)", min=0.001)] = None,
    sensors: Annotated[str, typer.Option("--sensors", help="sensor preset: realistic, perfect, exact")] = "realistic",
    profile: Annotated[str, typer.Option("--profile", help="vehicle profile: cvis_sim_car, cvis_sim_car_obd")] = (
        "cvis_sim_car"),
    road_db: Annotated[Path | None, typer.Option("--road-db", help="road database JSON (default: the bundled "
                                                 "corridor)")] = None,
    log_format: Annotated[str, typer.Option("--log-format", help="CAN log format: log (candump), asc, blf")] = "log",
    truth_format: Annotated[str, typer.Option("--truth-format", help="npz, csv or npz,csv")] = "npz,csv",
    report: Annotated[str, typer.Option("--report", help="loop actuations reported at 'on' or 'off'")] = "on",
    option: Annotated[list[str] | None, typer.Option("--option", help="scenario option KEY=VALUE (repeatable), "
                                                     "e.g. vehicles=20")] = None,
    realtime: Annotated[bool, typer.Option("--realtime", help="pace to the wall clock")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress line")] = False,
) -> None:
    """Run a scenario; write per-vehicle CAN logs, actuations (.jsonl), their truth and per-vehicle truth."""
    import time

    from obu.profile import find_profile
    from road_db import default_db_path
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex
    from sim.detectors import DetectorConfig
    from sim.ecu import SENSOR_PRESETS, EcuModel
    from sim.output import ActuationSink, CanLogSink, RunStats, run, write_summary, write_truth
    from sim.scenarios import build_scenario
    from sim.world import DEFAULT_T0_NS, World, WorldConfig

    if sensors not in SENSOR_PRESETS:
        raise CliError(f"--sensors {sensors!r}: unknown preset; known: {', '.join(SENSOR_PRESETS)}")
    if log_format not in ("log", "asc", "blf"):
        raise CliError(f"--log-format {log_format!r}: use log, asc or blf")
    formats = [f for f in truth_format.split(",") if f]
    if not formats or any(f not in ("npz", "csv") for f in formats):
        raise CliError(f"--truth-format {truth_format!r}: use npz, csv or npz,csv")
    if report not in ("on", "off"):
        raise CliError(f"--report {report!r}: use on or off")
    if duration is not None and not duration <= MAX_DURATION_S:  # also NaN and inf
        raise CliError(f"--duration {duration:g}: at most {MAX_DURATION_S:g} s")
    check_output_dir(out, "--out")  # now, not after the simulation
    index = RoadIndex.build(load_road_db(road_db or default_db_path()))
    prof = find_profile(profile)
    scen = build_scenario(scenario, index, seed, sensors=sensors, profile=prof.name, **_parse_options(option))
    t0 = DEFAULT_T0_NS
    signal_origin = 0
    if realtime:
        t0 = time.time_ns()
        signal_origin = t0
    config = WorldConfig(t0_ns=t0, seed=seed, signal_origin_ns=signal_origin,
                         detectors=DetectorConfig(report="on" if report == "on" else "off"))
    world = World(index, {prof.name: EcuModel(prof)}, config, scen.vehicles)
    out.mkdir(parents=True, exist_ok=True)
    can_sink = CanLogSink(out / "can", suffix="." + log_format)
    act_sink = ActuationSink(out / "actuations.jsonl", out / "actuation_truth.jsonl")
    total = scen.duration_s if duration is None else duration

    def progress(stats: RunStats, w: World) -> None:
        if quiet:
            return
        rtf = stats.sim_s / stats.wall_s if stats.wall_s > 0 else 0.0
        sys.stderr.write(f"\rsim {stats.sim_s:7.1f}/{total:.1f} s  vehicles {len(w.active_ids)} active "
                         f"{len(w.finished_ids)} done {w.pending_count} waiting  frames {stats.frames}  "
                         f"actuations {stats.actuations}  x{rtf:.1f} real time ")
        sys.stderr.flush()

    try:
        stats = run(world, total, [can_sink, act_sink], realtime=realtime, progress=progress)
    finally:
        can_sink.close()
        act_sink.close()
    if not quiet:
        sys.stderr.write("\n")
    truth_dir = out / "truth"
    for vid in world.vehicle_ids():
        write_truth(world.truth(vid), truth_dir, formats)
    with (out / "crossings.jsonl").open("w", encoding="utf-8") as f:
        import json

        for c in world.crossings:
            f.write(json.dumps({"loop_id": c.loop_id, "vehicle_id": c.vehicle_id, "entry_t_ns": c.entry_t_ns,
                                "exit_t_ns": c.exit_t_ns}) + "\n")
    write_summary(world, out / "summary.json", {"scenario": scen.name, "seed": seed, "options": scen.options,
                                                 "duration_s": total, "wall_s": stats.wall_s})
    typer.echo(f"wrote {out}: {len(world.vehicle_ids())} vehicles, {stats.frames} CAN frames, "
               f"{stats.actuations} actuations, {stats.sim_s:.1f} s simulated in {stats.wall_s:.1f} s")
