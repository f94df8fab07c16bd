"""Offline replay: a CAN log and a calibration file through the OBU core, position reports to a file.

``cvis obu replay`` wires exactly the :class:`obu.tracker.Tracker` the daemon runs to files, so what is evaluated
is what runs on the road.

* CAN: :func:`obu.can.source.iter_log_samples` (as fast as the file reads; frame times as recorded). A candump
  line that is not a frame is skipped and counted (``ReplaySummary.can_bad_lines``, the first
  :data:`MAX_CAN_PROBLEMS` kept with file and line), as the daemon's replay counts ``feed_bad_lines``; a log that
  cannot be read on (another format's reader failing) raises :class:`obu.can.source.LogReadError`, and a log with
  no frame or none the profile decodes into a sample :class:`ReplayError`: there is nothing to replay.
* Calibrations: one :class:`protocol.calibration.CalibrationMessage` JSON object per line, as on the wire
  (:func:`protocol.codec.decode_calibration`); blank lines are skipped; a bad line is counted and reported with its
  line number, not fatal while some line is a message; a file with lines of which none is a message (e.g. a CAN
  log given by mistake) raises :class:`ReplayError`, before anything is written. The file may hold messages caused
  by other vehicles: the tracker's association decides.
* Delivery time: a message reaches the OBU at its ``sent_at_ns`` plus ``latency_ns`` (default 0: ``sent_at_ns``
  already includes the RSU's processing delay; add the network's). Messages and samples are merged by time; a
  message delivered at the same nanosecond as a sample is handled after it.
* Start: ``at_start`` (e.g. the daemon's start pose, :func:`obu.settings.apply_start_pose`) is called with the
  first sample's time before that sample and the messages due by then are handled.
* Reports: one every ``1 / rate_hz`` seconds on the grid of multiples of the period (UTC ns), from the first sample
  to the last, each made after every input up to its time. At the end the tracker decides the messages still
  queued (their outcomes are counted in the summary). They are written to a temporary file beside ``out_path``,
  renamed over it at the end: a replay that fails leaves no partial output (and an older file as it was).

:func:`run_replay` is the pure merge (an iterator of reports); :func:`replay_files` adds the file I/O.
"""

from __future__ import annotations

import bisect
import contextlib
import logging
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from obu.can.decoder import FrameDecoder
from obu.can.source import iter_log_samples
from obu.profile import VehicleProfile
from obu.sample import FLAG_TIME_STEP, MotionSample
from obu.tracker import Tracker
from protocol.calibration import CalibrationMessage
from protocol.codec import decode_calibration, encode
from protocol.errors import ProtocolError
from protocol.position import PositionReport

__all__ = ["MAX_CAN_PROBLEMS", "BadLine", "ReplayError", "ReplaySummary", "read_calibrations", "replay_files",
           "run_replay"]

logger = logging.getLogger(__name__)

MAX_CAN_PROBLEMS = 20
"""Bad CAN lines kept (with file and line) in a summary; the others are only counted."""


class ReplayError(ValueError):
    """The replay cannot be done: the message names the file and the problem."""


@dataclass(frozen=True, slots=True)
class BadLine:
    """A line of an input file that could not be used: 1-based ``line_no`` and why."""

    line_no: int
    message: str


@dataclass(slots=True)
class ReplaySummary:
    """Counts of one replay (``tracker`` is the tracker's counters, ``decoder`` the CAN decoder's)."""

    samples: int = 0
    calibrations_read: int = 0
    bad_lines: list[BadLine] = field(default_factory=list)
    reports_written: int = 0
    tracker: dict[str, int] = field(default_factory=dict)
    decoder: dict[str, int] = field(default_factory=dict)
    can_bad_lines: int = 0
    """Lines of the CAN log skipped as not frames."""
    can_problems: list[str] = field(default_factory=list)
    """The first :data:`MAX_CAN_PROBLEMS` of them (file, line and why)."""


def read_calibrations(path: str | Path) -> tuple[list[CalibrationMessage], list[BadLine]]:
    """The calibration messages of a JSON Lines file, and the lines that are not one (with the reason)."""
    msgs: list[CalibrationMessage] = []
    bad: list[BadLine] = []
    with Path(path).open("rb") as fh:
        for line_no, raw in enumerate(fh, start=1):
            line = raw.strip()
            if not line:
                continue
            try:
                msgs.append(decode_calibration(line))
            except ProtocolError as exc:
                bad.append(BadLine(line_no, str(exc)))
    return msgs, bad


def run_replay(
    tracker: Tracker,
    samples: Iterable[MotionSample],
    calibrations: Sequence[CalibrationMessage],
    *,
    rate_hz: float = 10.0,
    latency_ns: int = 0,
    hears: Callable[[CalibrationMessage], bool] | None = None,
    at_start: Callable[[int], object] | None = None,
) -> Iterator[PositionReport]:
    """Merge samples and calibrations by time through ``tracker``; yield its reports at ``rate_hz`` (pure).
    ``hears``: whether the vehicle receives a message when it is due (e.g. the daemon's section subscriptions,
    which follow the reports yielded so far); a message it does not hear is dropped. ``at_start``: called with
    the first sample's time before the tracker takes that sample or a message (e.g. to give it the start pose, as
    the daemon does before its first input). A sample flagged
    FLAG_TIME_STEP (the log's clock was set back) restarts the tracker's time line and the report grid
    (:meth:`obu.tracker.Tracker.restart_time_line`), and the messages due after its time are delivered (again) on
    the new line: a clock set back was wrong before, so those delivered early on the old line are the new line's.
    Each of those then has two outcomes, one per line: counted ``calibrations_reoffered`` in the tracker's
    counters (the replay's summary says so)."""
    if not rate_hz > 0.0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    period_ns = max(round(1e9 / rate_hz), 1)
    queue = sorted(calibrations, key=lambda m: m.sent_at_ns)
    due_ns = [m.sent_at_ns + latency_ns for m in queue]
    qi = 0
    next_report: int | None = None
    last_t: int | None = None
    started = False

    def deliver(until_ns: int, inclusive: bool) -> None:
        nonlocal qi
        while qi < len(queue):
            msg = queue[qi]
            at = msg.sent_at_ns + latency_ns
            if at > until_ns or (at == until_ns and not inclusive):
                return
            if hears is None or hears(msg):
                tracker.on_calibration(msg, at)
            qi += 1

    for sample in samples:
        t = sample.t_ns
        if sample.flags & FLAG_TIME_STEP:
            tracker.restart_time_line(t)
            next_report, last_t = None, None
            back = min(qi, bisect.bisect_left(due_ns, t))
            tracker.counters["calibrations_reoffered"] = tracker.counters.get("calibrations_reoffered", 0) + qi - back
            qi = back
        if not started:
            started = True
            if at_start is not None:
                at_start(t)
        if next_report is None:
            next_report = -(-t // period_ns) * period_ns
        while next_report < t:
            deliver(next_report, inclusive=True)
            yield tracker.report(next_report)
            next_report += period_ns
        deliver(t, inclusive=False)
        tracker.on_sample(sample)
        last_t = t if last_t is None else max(last_t, t)
    if next_report is not None and last_t is not None and next_report == last_t:
        deliver(next_report, inclusive=True)
        yield tracker.report(next_report)
    end_ns = last_t if last_t is not None else 0
    while qi < len(queue):
        msg = queue[qi]
        tracker.on_calibration(msg, msg.sent_at_ns + latency_ns)
        end_ns = max(end_ns, msg.sent_at_ns + latency_ns)
        qi += 1
    tracker.flush(end_ns)


def replay_files(
    profile: VehicleProfile,
    can_path: str | Path,
    tracker: Tracker,
    calibrations_path: str | Path | None,
    out_path: str | Path,
    *,
    rate_hz: float = 10.0,
    latency_ns: int = 0,
    at_start: Callable[[int], object] | None = None,
) -> ReplaySummary:
    """Replay a CAN log and a calibration file through ``tracker``, writing the reports as JSON Lines (module
    docstring; ``at_start`` as :func:`run_replay`'s). Raises :class:`ReplayError` for a CAN log that cannot be
    read or gives no sample, and for a calibration file with lines of which none is a message."""
    summary = ReplaySummary()
    msgs: list[CalibrationMessage] = []
    if calibrations_path is not None:
        msgs, summary.bad_lines = read_calibrations(calibrations_path)
        if not msgs and summary.bad_lines:
            first = summary.bad_lines[0]
            raise ReplayError(f"{calibrations_path}: no line is a calibration message ({len(summary.bad_lines)} bad "
                              f"lines; the first, line {first.line_no}: {first.message})")
    summary.calibrations_read = len(msgs)
    decoder = FrameDecoder(profile)

    def bad_can_line(problem: str) -> None:
        summary.can_bad_lines += 1
        if len(summary.can_problems) < MAX_CAN_PROBLEMS:
            summary.can_problems.append(problem)

    samples = iter_log_samples(profile, can_path, decoder=decoder, on_bad_line=bad_can_line)
    out_path = Path(out_path)
    # a regular file (or none yet) is written beside and renamed; /dev/stdout, a FIFO or a symlink is written as is
    direct = out_path.is_symlink() or (out_path.exists() and not out_path.is_file())
    tmp = out_path if direct else out_path.with_name(f".{out_path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as out:
            for report in run_replay(tracker, samples, msgs, rate_hz=rate_hz, latency_ns=latency_ns,
                                     at_start=at_start):
                out.write(encode(report))
                out.write(b"\n")
                summary.reports_written += 1
        _check_samples(profile, can_path, decoder, summary)
        if not direct:
            os.replace(tmp, out_path)
    except BaseException:
        if not direct:
            with contextlib.suppress(OSError):
                tmp.unlink()
        raise
    tracker.drain_outcomes()
    summary.samples = tracker.counters["samples"]
    summary.tracker = dict(tracker.counters)
    summary.decoder = dict(decoder.counters)
    logger.info("replay of %s: %s", can_path, summary.tracker)
    return summary


def _check_samples(profile: VehicleProfile, can_path: str | Path, decoder: FrameDecoder,
                   summary: ReplaySummary) -> None:
    """A replay of a log without a sample is an error (nothing was replayed), naming why."""
    c = decoder.counters
    if c["samples"] > 0:
        return
    bad = f" ({summary.can_bad_lines} bad lines skipped)" if summary.can_bad_lines else ""
    if c["frames_seen"] == 0:
        raise ReplayError(f"CAN log {can_path}: no CAN frames{bad}")
    ids = ", ".join(f"0x{i:X}" for i in sorted(decoder.frame_ids))
    raise ReplayError(f"CAN log {can_path}: none of its {c['frames_seen']} frames gave a motion sample of profile "
                      f"{profile.name} (it reads the IDs {ids}; {c['decoded']} decoded){bad}")
