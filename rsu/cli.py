"""``cvis rsu ...``: argument parsing only (the work is in :mod:`rsu.replay`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from cvis.errors import CliError, check_output_file
from cvis.heap import freeze_startup_heap

MAX_LATENCY_MS = 3_600_000.0
"""``--latency-ms`` at most one hour: any real processing delay is far below it."""

app = typer.Typer(no_args_is_help=True, help="The roadside unit: loop actuations in, calibration messages out.")


@app.callback()
def _rsu() -> None:
    """The roadside unit: loop actuations in, calibration messages out."""


@app.command("replay")
def replay(
    out: Annotated[Path, typer.Option("--out", help="calibration messages to write (JSON Lines)")],
    road_db: Annotated[Path | None, typer.Option("--road-db", help="road database JSON (default: bundled)")] = None,
    sumo_instant: Annotated[
        Path | None, typer.Option("--sumo-instant", help="SUMO instantInductionLoop output XML")
    ] = None,
    actuations: Annotated[Path | None, typer.Option("--actuations", help="LoopActuation JSON Lines")] = None,
    rsu: Annotated[str | None, typer.Option("--rsu", help="only this RSU's loops")] = None,
    epoch_ns: Annotated[int, typer.Option("--epoch-ns", min=0, help="UTC ns of SUMO time 0")] = 0,
    latency_ms: Annotated[float, typer.Option(
        "--latency-ms", help="processing delay: sent_at - on_time (>= 0, finite, at most one hour)")] = 5.0,
    speed_trap: Annotated[bool, typer.Option("--speed-trap", help="copy SUMO's speed and length (dual loops)")
                          ] = False,
) -> None:
    """Write the calibration messages the RSUs would broadcast for a file of actuations.

    Exit 0 when the output was written, even if some inputs were skipped (each reported on stderr); exit 2 when the
    input cannot be read, or when it had inputs but none of them gave a message.
    """
    from road_db import default_db_path
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex
    from rsu.detector_files import DetectorFileError
    from rsu.replay import replay_files

    if (sumo_instant is None) == (actuations is None):
        raise CliError("give exactly one of --sumo-instant FILE and --actuations FILE")
    if not (math.isfinite(latency_ms) and 0.0 <= latency_ms <= MAX_LATENCY_MS):
        raise CliError(f"--latency-ms: must be a finite number of milliseconds in [0, {MAX_LATENCY_MS:.0f}], "
                       f"got {latency_ms}")
    check_output_file(out, "--out")
    index = RoadIndex.build(load_road_db(road_db if road_db is not None else default_db_path()))
    if rsu is not None:
        try:
            index.rsu(rsu)
        except LookupError as exc:
            raise CliError(f"--rsu: {exc}") from None
    out.parent.mkdir(parents=True, exist_ok=True)  # as the other commands' outputs
    try:
        summary = replay_files(index, out, sumo_instant=sumo_instant, actuations=actuations, rsu_id=rsu,
                               epoch_ns=epoch_ns, latency_ns=round(latency_ms * 1e6), speed_trap=speed_trap)
    except DetectorFileError as exc:
        raise CliError(str(exc)) from None
    for problem in summary.problems:
        typer.echo(f"{problem} [{problem.code}]", err=True)
    per_rsu = ", ".join(f"{k} {v}" for k, v in sorted(summary.per_rsu.items())) or "none"
    off_updates = f", {summary.off_updates} off updates" if summary.off_updates else ""
    typer.echo(
        f"rsu replay: {summary.actuations_read} actuations read, {len(summary.problems)} skipped inputs, "
        f"{summary.skipped_other_rsu} of other RSUs{off_updates}; {summary.messages_written} calibration messages "
        f"({per_rsu}) -> {out}",
        err=True,
    )
    if summary.messages_written == 0 and summary.problems:
        raise CliError(f"no valid actuation in the input ({len(summary.problems)} skipped)")


@app.command("run")
def run(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="settings TOML (see rsu/examples)")] = None,
    rsu_id: Annotated[str | None, typer.Option("--rsu-id", help="this RSU's ID in the road database")] = None,
    road_db: Annotated[Path | None, typer.Option("--road-db", help="road database JSON (default: bundled)")] = None,
    loop: Annotated[list[str] | None, typer.Option("--loop", help="only these loops of the RSU (repeat)")] = None,
    mode: Annotated[str | None, typer.Option("--mode", help="zenoh mode: client or peer")] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", "-e", help="zenoh endpoint (repeat)")] = None,
    listen: Annotated[list[str] | None, typer.Option("--listen", "-l", help="zenoh listen endpoint (peer)")] = None,
    source: Annotated[str | None, typer.Option("--source", help="zenoh | jsonl | sumo-instant | sim | traci")
                      ] = None,
    path: Annotated[Path | None, typer.Option("--path", help="file (jsonl, sumo-instant) or sim run directory")
                    ] = None,
    realtime: Annotated[bool | None, typer.Option("--realtime/--asap", help="replay pace")] = None,
    speed: Annotated[float | None, typer.Option("--speed", help="replay speed factor")] = None,
    epoch_ns: Annotated[int | None, typer.Option("--epoch-ns", help="UTC ns of the file's time 0")] = None,
    lead_s: Annotated[float | None, typer.Option("--lead-s", help="epoch = now + lead when --epoch-ns unset")
                      ] = None,
    file_t0_ns: Annotated[int | None, typer.Option("--file-t0-ns", help="file time mapped to the epoch")] = None,
    exit_at_end: Annotated[bool | None, typer.Option("--exit-at-end", help="stop when a replay is delivered")
                           ] = None,
    traci_port: Annotated[int | None, typer.Option("--traci-port", help="SUMO --remote-port")] = None,
    max_skew_s: Annotated[float | None, typer.Option("--max-skew-s", help="reject on times farther off")] = None,
    debounce_ms: Annotated[float | None, typer.Option("--debounce-ms", help="merge on-off-on within this")] = None,
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="-v info, -vv debug logs")] = 0,
) -> None:
    """Run the RSU daemon: actuations in, calibration messages out on Zenoh, until SIGINT/SIGTERM.

    Settings: these flags > environment CVIS_RSU_* > --config TOML > defaults. Exit 0 on a signal (or at the end
    of a replay with --exit-at-end), 2 for invalid settings, 1 when the Zenoh network cannot be joined.
    """
    import logging
    import signal
    import sys
    import threading
    from types import FrameType

    from rsu.daemon import DaemonError, build_daemon
    from rsu.settings import SettingsError, load_settings
    from rsu.sources import SourceError

    if verbose or not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING - 10 * min(verbose, 2), stream=sys.stderr,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    overrides = {
        "rsu_id": rsu_id, "road_db": road_db, "loops": loop or None,
        "zenoh": {"mode": mode, "connect": connect or None, "listen": listen or None},
        "source": {"kind": source, "path": path, "realtime": realtime, "speed": speed, "epoch_ns": epoch_ns,
                   "lead_s": lead_s, "file_t0_ns": file_t0_ns, "exit_at_end": exit_at_end, "traci_port": traci_port},
        "hygiene": {"max_skew_s": max_skew_s, "debounce_ms": debounce_ms},
    }
    where = str(config) if config is not None else "settings"
    try:
        settings = load_settings(config, overrides)
        daemon = build_daemon(settings)
    except SettingsError as exc:
        raise CliError(str(exc)) from None
    except (DaemonError, SourceError) as exc:
        raise CliError(f"{where}: {exc}") from None

    stop = threading.Event()

    def _handler(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def ready(zid: str) -> None:
        freeze_startup_heap()  # this process's start-up objects out of the full collections (cvis.heap)
        typer.echo(f"rsu {settings.rsu_id} running ({zid}): {len(daemon.loops)} loops, source "
                   f"{settings.source.kind}", err=True)

    try:
        rc = daemon.run(stop, on_ready=ready)
    except DaemonError as exc:
        raise CliError(str(exc), exit_code=1) from None
    except SourceError as exc:
        raise CliError(f"{where}: {exc}", exit_code=1) from None
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    raise typer.Exit(rc)
