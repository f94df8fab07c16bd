"""``cvis obu ...``: argument parsing only (the work is in :mod:`obu.replay` and :mod:`obu.tracker`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from cvis.errors import CliError, check_output_file, describe_validation_error
from cvis.heap import freeze_startup_heap
from obu.association import AcquireMode
from obu.tracker import Method

if TYPE_CHECKING:
    from obu.can_feed import LogFeed
    from obu.settings import StartHint
    from road_db.index import RoadIndex

START_POSE_METAVAR = "X,Y,HEADING_DEG"
START_POSE_HELP = ("start pose of the front bumper in the database's local frame (m, m, deg counter-clockwise from "
                   "east), e.g. where the car was parked")
"""``--start-pose`` of ``obu run`` and ``obu replay`` (both parsed by :func:`_pose_overrides`)."""

app = typer.Typer(no_args_is_help=True, help="The onboard unit: lane-level positions from CAN and calibrations.")


@app.callback()
def _obu() -> None:
    """The onboard unit: lane-level positions from CAN and calibrations."""


@app.command("replay")
def replay(
    profile: Annotated[str, typer.Option("--profile", help="vehicle profile: a built-in name or a TOML or JSON file")],
    can_log: Annotated[Path, typer.Option("--can", help="CAN log (.log candump, .asc, .blf, ...)")],
    out: Annotated[Path, typer.Option("--out", help="position reports to write (JSON Lines)")],
    road_db: Annotated[Path | None, typer.Option("--road-db", help="road database JSON (default: bundled)")] = None,
    calibrations: Annotated[
        Path | None, typer.Option("--calibrations", help="CalibrationMessages, one JSON object per line")
    ] = None,
    rate_hz: Annotated[float, typer.Option("--rate-hz", min=0.01, max=1000.0, help="report rate")] = 10.0,
    method: Annotated[Method, typer.Option("--method", help="ours (default) or paper")] = Method.OURS,
    vehicle_id: Annotated[str, typer.Option("--vehicle-id", help="this vehicle's ID (reports' sender)")] = "vehicle",
    acquire: Annotated[
        AcquireMode | None,
        typer.Option("--acquire", help="first: accept the first lone crossing (single-vehicle replay); hint: only "
                     "a crossing on --start-section; pose: gate the first crossing on --start-pose. Default: pose "
                     "with --start-pose, hint with --start-section, else first (refused when the calibrations "
                     "prove to come from several vehicles)"),
    ] = None,
    start_section: Annotated[str | None, typer.Option("--start-section", help="section of the first loop")] = None,
    start_lane: Annotated[str | None, typer.Option("--start-lane", help="lane of the first loop")] = None,
    start_pose: Annotated[str | None, typer.Option(
        "--start-pose", metavar=START_POSE_METAVAR,
        help=START_POSE_HELP + "; the pose at the first sample's time (with --acquire pose)")] = None,
    latency_ms: Annotated[float, typer.Option("--latency-ms", min=0.0, help="added to each sent_at_ns")] = 0.0,
) -> None:
    """Replay a CAN log and calibration messages through the OBU core; write PositionReports (JSON Lines).

    A CAN log line that is not a frame is skipped, each named (file:line) on stderr and counted in the summary; a
    log that cannot be read, or holds no frame the profile decodes, is an error (exit 2, no output written). The
    same for calibrations: a line that is not a message is skipped (the first 20 named on stderr, all counted); a
    file with lines of which none is a message is an error (exit 2, no output written)."""
    from obu.association import AssociationConfig
    from obu.can.source import LogReadError
    from obu.profile import find_profile
    from obu.replay import MAX_CAN_PROBLEMS, ReplayError, replay_files
    from obu.settings import apply_start_pose
    from obu.tracker import Tracker, TrackerConfig
    from protocol.ids import check_id
    from road_db import default_db_path
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex

    check_id(vehicle_id, "option", "--vehicle-id")
    if not can_log.is_file():
        raise CliError(f"--can {can_log}: no such file")
    if calibrations is not None and not calibrations.is_file():
        raise CliError(f"--calibrations {calibrations}: no such file")
    check_output_file(out, "--out")  # now, not after the replay
    vehicle = find_profile(profile)
    index = RoadIndex.build(load_road_db(road_db if road_db is not None else default_db_path()))
    for name, value, lookup in (("--start-section", start_section, index.section),
                                ("--start-lane", start_lane, index.lane)):
        if value is not None:
            try:
                lookup(value)
            except LookupError as exc:
                raise CliError(f"{name}: {exc}") from None
    mode = acquire if acquire is not None else (
        AcquireMode.POSE if start_pose is not None else AcquireMode.HINT if start_section is not None
        else AcquireMode.FIRST)
    if mode is AcquireMode.HINT and start_section is None:
        typer.echo("warning: --acquire hint without --start-section: the OBU will never acquire", err=True)
    if mode is AcquireMode.FIRST and calibrations is not None:
        _check_one_vehicle(calibrations, index, explicit=acquire is not None)
    hint = _replay_start_hint(mode, method, start_section, start_lane, start_pose)
    config = TrackerConfig(association=AssociationConfig(acquire=mode, start_section_id=start_section,
                                                         start_lane_id=start_lane))
    tracker = Tracker(index, vehicle, method=method, vehicle_id=vehicle_id, config=config)
    at_start = None if hint is None else (lambda t_ns: apply_start_pose(tracker, hint, index, t_ns))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)  # as the other commands' outputs
    except OSError as exc:
        raise CliError(f"--out {out}: cannot create {out.parent}: {exc.strerror or exc}") from None
    try:
        summary = replay_files(vehicle, can_log, tracker, calibrations, out, rate_hz=rate_hz,
                               latency_ns=round(latency_ms * 1e6), at_start=at_start)
    except (LogReadError, ReplayError) as exc:
        raise CliError(str(exc)) from None
    for problem in summary.can_problems:
        typer.echo(f"warning: {problem} (skipped)", err=True)
    if summary.can_bad_lines > MAX_CAN_PROBLEMS:
        typer.echo(f"warning: CAN log {can_log}: {summary.can_bad_lines - MAX_CAN_PROBLEMS} more bad lines skipped",
                   err=True)
    for bad in summary.bad_lines[:MAX_CAN_PROBLEMS]:
        typer.echo(f"{calibrations}:{bad.line_no}: {bad.message}", err=True)
    if len(summary.bad_lines) > MAX_CAN_PROBLEMS:
        typer.echo(f"{calibrations}: {len(summary.bad_lines) - MAX_CAN_PROBLEMS} more bad lines skipped", err=True)
    c = summary.tracker
    typer.echo(
        f"replay ({method.value}): {summary.samples} samples, {summary.calibrations_read} calibrations read"
        f" ({len(summary.bad_lines)} bad lines), {c['calibrations_accepted']} accepted,"
        f" {c['calibrations_rejected']} rejected, {c['calibrations_ambiguous']} ambiguous,"
        f" {c['duplicates']} duplicates; {summary.reports_written} reports -> {out}",
        err=True,
    )
    if c.get("calibrations_reoffered"):
        typer.echo(f"  the CAN clock was set back: {c['calibrations_reoffered']} calibrations delivered early on the"
                   " old time line were offered again on the new one (each has an outcome on both)", err=True)
    reasons = sorted((k, v) for k, v in c.items() if "." in k)
    if reasons:
        typer.echo("  decisions: " + ", ".join(f"{k} {v}" for k, v in reasons), err=True)
    if summary.can_bad_lines:
        typer.echo(f"  CAN log {can_log}: {summary.can_bad_lines} bad lines skipped", err=True)


def _pose_overrides(text: str | None) -> dict[str, float]:
    """``--start-pose X,Y,HEADING_DEG`` as ``[start]`` settings (``CliError`` unless it is three finite numbers)."""
    if text is None:
        return {}
    import math

    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise CliError(f"--start-pose {text!r}: expected X,Y,HEADING_DEG (three numbers: m, m, deg)")
    return {"x_m": values[0], "y_m": values[1], "heading_deg": values[2]}


def _check_one_vehicle(calibrations: Path, index: RoadIndex, *, explicit: bool) -> None:
    """``--acquire first`` takes the first lone crossing, whoever made it: refuse a calibration file that proves
    to hold several vehicles' crossings (:mod:`obu.acquisition_check`) unless ``first`` was asked for explicitly
    (then a warning)."""
    from obu.acquisition_check import other_vehicles_evidence
    from obu.replay import read_calibrations

    messages, _ = read_calibrations(calibrations)
    evidence = other_vehicles_evidence(messages, index)
    if evidence is None:
        return
    what = (f"{calibrations} holds crossings of more than one vehicle ({evidence}): before its first fix the OBU "
            "cannot tell its own first crossing from another's")
    if explicit:
        typer.echo(f"warning: --acquire first: {what}; the first lone crossing is taken whoever made it", err=True)
        return
    raise CliError(f"{what}. Give where it starts: --start-section (and --start-lane) of its first loop, or "
                   f"--start-pose {START_POSE_METAVAR}; or --acquire first to take the first lone crossing anyway")


def _replay_start_hint(mode: AcquireMode, method: Method, section: str | None, lane: str | None,
                       pose_text: str | None) -> StartHint | None:
    """``obu replay``'s start pose as the daemon's ``[start]`` settings (parsed and validated as ``obu run``'s
    ``--start-pose``), or None without one; ``CliError`` when the pose and the acquisition mode do not go together."""
    from pydantic import ValidationError

    from obu.settings import StartHint

    pose = _pose_overrides(pose_text)
    if mode is AcquireMode.POSE and not pose:
        raise CliError(f"--acquire pose needs --start-pose {START_POSE_METAVAR} (else the OBU never acquires)")
    if not pose:
        return None
    if mode is not AcquireMode.POSE:
        raise CliError(f"--start-pose is used with --acquire pose, not {mode.value!r} (give --acquire pose)")
    if method is not Method.OURS:
        raise CliError("--acquire pose needs --method ours (the paper's method has no covariance)")
    try:
        return StartHint(section_id=section, lane_id=lane, acquire="pose", **pose)
    except ValidationError as exc:
        raise CliError(f"--start-pose {pose_text!r}: {describe_validation_error(exc)}") from None


def _warn_bad_log(feed: LogFeed | None) -> None:
    """At exit: what of the replayed CAN log was skipped or could not be read (the heartbeat counted it too)."""
    if feed is None:
        return
    bad, failed = feed.counters.get("feed_bad_lines", 0), feed.counters.get("feed_read_errors", 0)
    if bad:
        first = "" if failed else f" (the first: {feed.error})"
        typer.echo(f"warning: CAN log: {bad} bad lines skipped{first}", err=True)
    if failed:
        typer.echo(f"warning: CAN log: the replay ended early: {feed.error}", err=True)


@app.command("run")
def run(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="settings TOML (see obu/examples)")] = None,
    vehicle_id: Annotated[str | None, typer.Option("--vehicle-id", help="this vehicle's ID")] = None,
    profile: Annotated[str | None, typer.Option("--profile", help="vehicle profile: built-in name or TOML or JSON file")
                       ] = None,
    road_db: Annotated[Path | None, typer.Option("--road-db", help="road database JSON (default: bundled)")] = None,
    method: Annotated[Method | None, typer.Option("--method", help="ours (default) or paper")] = None,
    rate_hz: Annotated[float | None, typer.Option("--rate-hz", help="report rate (default 10, <= CAN rate)")] = None,
    mode: Annotated[str | None, typer.Option("--mode", help="zenoh mode: client or peer")] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", "-e", help="zenoh endpoint (repeat)")] = None,
    listen: Annotated[list[str] | None, typer.Option("--listen", "-l", help="zenoh listen endpoint (peer)")] = None,
    interface: Annotated[str | None, typer.Option("--can-interface", help="python-can interface (live bus)")
                         ] = None,
    channel: Annotated[str | None, typer.Option("--can-channel", help="CAN channel")] = None,
    bitrate: Annotated[int | None, typer.Option("--can-bitrate", help="CAN bit rate, bit/s")] = None,
    can_log: Annotated[Path | None, typer.Option("--can-log", help="CAN log replayed as the bus")] = None,
    replay: Annotated[str | None, typer.Option("--replay", help="log replay pace: realtime or fast")] = None,
    epoch_ns: Annotated[int | None, typer.Option("--epoch-ns", help="UTC ns the log's file_t0 maps to")] = None,
    lead_s: Annotated[float | None, typer.Option("--lead-s", help="epoch = now + lead when --epoch-ns unset")
                      ] = None,
    file_t0_ns: Annotated[int | None, typer.Option("--file-t0-ns", help="log time mapped onto the epoch")] = None,
    exit_at_end: Annotated[bool | None, typer.Option("--exit-at-end", help="stop when the replay is processed")
                           ] = None,
    start_section: Annotated[str | None, typer.Option("--start-section", help="section of the first loop")] = None,
    start_lane: Annotated[str | None, typer.Option("--start-lane", help="lane of the first loop")] = None,
    start_s: Annotated[float | None, typer.Option(
        "--start-s", help="start pose on --start-lane: front bumper this far along --start-section, m")] = None,
    start_pose: Annotated[str | None, typer.Option(
        "--start-pose", metavar=START_POSE_METAVAR, help=START_POSE_HELP)] = None,
    depth: Annotated[int | None, typer.Option("--subscription-depth", help="connections followed downstream")
                     ] = None,
    state_file: Annotated[Path | None, typer.Option("--state-file", help="learned-parameter file (JSON)")] = None,
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="-v info, -vv debug logs")] = 0,
) -> None:
    """Run the OBU daemon: CAN and calibrations in, position reports out on Zenoh, until SIGINT/SIGTERM.

    Settings: these flags > environment CVIS_OBU_* > --config TOML > defaults. Exit 0 on a signal (or at the end
    of a replay with --exit-at-end), 2 for invalid settings, 1 when the Zenoh network cannot be joined.
    """
    import logging
    import signal
    import sys
    import threading
    from types import FrameType

    from obu.daemon import DaemonError, ObuDaemon, open_session
    from obu.settings import SettingsError, load_resources, load_settings

    if not logging.getLogger().handlers:
        logging.basicConfig(stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if verbose or logging.getLogger().level > logging.WARNING:
        logging.getLogger().setLevel(logging.WARNING - 10 * min(verbose, 2))
    overrides = {
        "vehicle_id": vehicle_id, "profile": profile, "road_db": road_db, "method": method,
        "report_rate_hz": rate_hz,
        "zenoh": {"mode": mode, "connect": connect or None, "listen": listen or None},
        "can": {"interface": interface, "channel": channel, "bitrate": bitrate, "log_file": can_log,
                "replay": replay, "epoch_ns": epoch_ns, "lead_s": lead_s, "file_t0_ns": file_t0_ns,
                "exit_at_end": exit_at_end},
        "start": {"section_id": start_section, "lane_id": start_lane, "s_m": start_s, **_pose_overrides(start_pose)},
        "subscriptions": {"depth": depth},
        "state": {"path": state_file},
    }
    where = str(config) if config is not None else "settings"
    try:
        settings = load_settings(config, overrides)
        index, vehicle = load_resources(settings, where)
    except SettingsError as exc:
        raise CliError(str(exc)) from None

    stop = threading.Event()

    def _handler(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def ready(daemon: ObuDaemon) -> None:
        freeze_startup_heap()  # this process's start-up objects out of the full collections (cvis.heap)
        source = f"replay of {settings.can.log_file}" if settings.can.is_replay else f"bus {settings.can.interface}"
        typer.echo(f"obu {settings.vehicle_id} running ({daemon.session.zid()}): profile {vehicle.name}, "
                   f"{source} on channel {settings.can_channel}, {settings.report_rate_hz:g} Hz reports", err=True)

    try:
        session = open_session(settings, stop)
        if session is None:
            raise typer.Exit(0)
        with session:
            daemon = ObuDaemon(settings, session, index, vehicle)
            rc = daemon.run(stop, on_ready=ready)
        _warn_bad_log(daemon.feed)
    except DaemonError as exc:
        raise CliError(f"{where}: {exc}", exit_code=1) from None
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    raise typer.Exit(rc)
