"""CAN log files read into frames: ``(log time ns, can.Message)`` in file order (pure reading, no clock).

candump ``.log`` files (what the sim writes) are parsed here, exactly to the nanosecond: classic data frames on a
fast path, any other line (remote, error, CAN FD) by python-can's own reader; other formats go through
``can.LogReader`` (:func:`obu.can.source.open_log_reader`). A candump line that is not a frame (garbage, a byte that
is not UTF-8, a timestamp beyond the int64 ns range) raises, or is handed to the caller's ``on_bad_line`` and
skipped. Frames are :class:`can.Message` objects whose deep copy (the virtual bus copies every frame for each
receiver) is built field by field: ``copy.deepcopy`` of the payload was most of a send's cost. Used by the replay
feeds (:mod:`obu.can_feed`) and the replay bus's frame table (:mod:`obu.can.frame_table`).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
from can.io.canutils import CanutilsLogReader

from obu.can.source import MAX_LOG_T_NS, _exc_text, log_format_problem, open_log_reader

__all__ = ["BadLineHandler", "FeedError", "first_frame_t_ns", "iter_log_frames", "sim_run_t0_ns"]

_CAN_ERR_FLAG = 0x20000000
BadLineHandler = Callable[[str], None]
"""Told each bad line of a log (a message naming the file and the line) when the reader skips it."""


class FeedError(ValueError):
    """The log cannot be replayed (missing file, unreadable, empty): the message names the file."""



class _Frame(can.Message):
    """A :class:`can.Message` with a cheap deep copy (a plain ``can.Message``, the payload copied as a bytearray)."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        return can.Message(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                           is_extended_id=self.is_extended_id, is_remote_frame=self.is_remote_frame,
                           is_error_frame=self.is_error_frame, channel=self.channel, dlc=self.dlc,
                           data=bytearray(self.data), is_fd=self.is_fd, is_rx=self.is_rx,
                           bitrate_switch=self.bitrate_switch, error_state_indicator=self.error_state_indicator)


def _frame_of(msg: can.Message) -> _Frame:
    return _Frame(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                  is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, channel=msg.channel,
                  dlc=msg.dlc, data=msg.data, is_fd=msg.is_fd, is_rx=msg.is_rx, bitrate_switch=msg.bitrate_switch,
                  error_state_indicator=msg.error_state_indicator)


_SKIP = (-1, None)
"""What :func:`_candump_line` returns for a frame whose ID is not wanted."""


def _candump_fields(parts: list[str]) -> tuple[int, int, bool, bool, str] | None:
    """The fast path of a split candump line: ``(log time ns, ID, extended, received, hex payload)`` of a classic data
    frame with a plain timestamp; None for any other line (remote, error and FD frames, odd timestamps: python-can's
    reader reads those). Raises ValueError for an ID that is not hex or a time beyond int64 ns."""
    if len(parts) not in (3, 4) or parts[0][:1] != "(" or parts[0][-1:] != ")":
        return None
    can_id, _, data = parts[2].partition("#")
    sec, _, frac = parts[0][1:-1].partition(".")
    if not (sec.isdigit() and (not frac or frac.isdigit()) and data[:1] not in ("#", "r", "R") and len(can_id) <= 8):
        return None
    ident = int(can_id, 16)
    if ident & _CAN_ERR_FLAG:
        return None
    t_ns = int(sec) * 1_000_000_000 + int(frac.ljust(9, "0")[:9] or "0")
    if t_ns >= MAX_LOG_T_NS:
        raise ValueError(f"timestamp {parts[0]} is beyond the int64 ns range")
    return (t_ns, ident, len(can_id) > 3, len(parts) == 3 or parts[3].lower() == "r", data)


def _candump_line(line: str, wanted: frozenset[int] | None = None) -> tuple[int, can.Message | None] | None:
    """(log time ns, frame) of one candump line; None for a blank line; :data:`_SKIP` for a frame whose ID is not
    in ``wanted`` (judged on the ID alone on the fast path). Raises ValueError for a bad line."""
    parts = line.split()
    if not parts:
        return None
    fields = _candump_fields(parts)
    if fields is not None:
        t_ns, ident, extended, rx, data = fields
        if wanted is not None and ident not in wanted:
            return _SKIP
        payload = bytearray.fromhex(data)
        return t_ns, _Frame(timestamp=0.0, arbitration_id=ident, is_extended_id=extended, data=payload,
                            dlc=len(payload), is_rx=rx)
    for msg in CanutilsLogReader(io.StringIO(line)):  # remote, error and FD frames, odd timestamps: python-can's
        t_ns = _checked_t_ns(msg.timestamp, parts[0])
        if wanted is not None and not msg.is_error_frame and msg.arbitration_id not in wanted:
            return _SKIP
        return t_ns, _frame_of(msg)
    return None


def _checked_t_ns(timestamp: float, text: object) -> int:
    """A reader's timestamp (s) in ns; ValueError unless it is finite and in 0 .. int64 ns."""
    if not (math.isfinite(timestamp) and 0.0 <= timestamp * 1e9 < MAX_LOG_T_NS):
        raise ValueError(f"timestamp {text} is not within 0 .. the int64 ns range")
    return round(timestamp * 1e9)


def _bad_line(path: Path, n: int, line: str, exc: Exception) -> str:
    return f"{path}:{n}: not a candump frame: {line.strip()[:80]!r} ({exc})"


def iter_log_frames(path: str | Path, *, wanted_ids: frozenset[int] | None = None,
                    skipped: dict[str, int] | None = None,
                    on_bad_line: BadLineHandler | None = None) -> Iterator[tuple[int, can.Message]]:
    """``(log time ns, frame)`` of every frame of a log, in file order (module docstring). With ``wanted_ids`` only
    the data frames of those IDs (and error frames) are yielded, the others counted in
    ``skipped["feed_frames_filtered"]`` when given. A candump line that is not a frame raises ``ValueError`` naming
    the file and the line -- or, with ``on_bad_line``, is passed to it as that message and skipped. Any other
    format's reader failing raises ``ValueError`` naming the file (it cannot go on); a missing file is a
    :class:`FeedError`."""
    path = Path(path)
    if not path.is_file():
        raise FeedError(f"CAN log {path}: no such file")
    if path.suffix.lower() == ".log":
        # surrogateescape: a byte that is not UTF-8 spoils its line (which is then not a frame), not the file
        with path.open(encoding="utf-8", errors="surrogateescape") as f:
            for n, line in enumerate(f, 1):
                try:
                    frame = _candump_line(line, wanted_ids)
                except Exception as exc:  # python-can's parser raises more than ValueError for some lines
                    if on_bad_line is None:
                        raise ValueError(_bad_line(path, n, line, exc)) from None
                    on_bad_line(_bad_line(path, n, line, exc))
                    continue
                if frame is None:
                    continue
                t_ns, msg = frame
                if msg is None:
                    if skipped is not None:
                        skipped["feed_frames_filtered"] += 1
                    continue
                yield t_ns, msg
        return
    problem = log_format_problem(path)
    if problem is not None:
        raise ValueError(f"CAN log {path}: {problem}")
    count = 0
    try:
        with open_log_reader(path) as reader:
            for msg in reader:
                t_ns = _checked_t_ns(msg.timestamp, msg.timestamp)
                count += 1
                if wanted_ids is not None and not msg.is_error_frame and msg.arbitration_id not in wanted_ids:
                    if skipped is not None:
                        skipped["feed_frames_filtered"] += 1
                    continue
                yield t_ns, _frame_of(msg)
    except Exception as exc:  # python-can's readers raise many kinds of errors for a bad file
        raise ValueError(f"CAN log {path}: cannot read on after {count} frames: {_exc_text(exc)}") from exc


def first_frame_t_ns(path: str | Path) -> int:
    """The time of the first frame of a log, ns. Raises :class:`FeedError` for a missing or frameless log."""
    path = Path(path)
    if not path.is_file():
        raise FeedError(f"CAN log {path}: no such file")
    try:
        for t_ns, _ in iter_log_frames(path, on_bad_line=lambda _problem: None):  # the replay skips them too
            return t_ns
    except Exception as exc:  # python-can's readers raise many kinds of errors for a bad file
        said = str(exc)
        raise FeedError(said if said.startswith(f"CAN log {path}:") else f"CAN log {path}: cannot read: {exc}") \
            from exc
    raise FeedError(f"CAN log {path}: no frames")


def sim_run_t0_ns(log_path: str | Path) -> int | None:
    """The ``t0_ns`` of the sim run a log belongs to (``<run>/can/<vehicle>.log`` with ``<run>/summary.json``),
    or None when the log is not in a sim run. Raises :class:`FeedError` for an unreadable summary."""
    summary = Path(log_path).resolve().parent.parent / "summary.json"
    if not summary.is_file():
        return None
    try:
        t0 = json.loads(summary.read_text(encoding="utf-8")).get("t0_ns")
    except (OSError, ValueError, AttributeError) as exc:
        raise FeedError(f"{summary}: cannot read the sim run's t0_ns: {exc}") from exc
    if isinstance(t0, bool) or not isinstance(t0, int) or t0 < 0:
        raise FeedError(f"{summary}: t0_ns: expected a non-negative integer, got {t0!r}")
    return t0
