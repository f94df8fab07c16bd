"""Where CAN frames come from: a python-can bus chosen by name, or a log file replayed fast or in recorded time.

This is the I/O edge of CAN ingestion; decoding is :class:`obu.can.decoder.FrameDecoder` (pure). Frame times are
the bus receive times (``can.Message.timestamp``, seconds) converted to the OBU's time base, integer nanoseconds
(:func:`message_t_ns`). A log keeps its recorded timestamps in both replay modes; "realtime" only paces delivery.
Absolute times survive a ``.log`` (candump) file exactly and an ``.asc`` file to the millisecond; python-can's BLF
reader gives times relative to the file start only.
Replay pacing uses an injected ``clock`` (seconds, monotonic) and ``sleep`` so tests can drive it.

Bad logs: a log that cannot be read raises :class:`LogReadError` (a ``ValueError``) naming the file -- and the line
for a text log (candump ``.log``, ``.asc``) -- never python-can's own exception. A candump line that is not a frame
(garbage, a byte that is not UTF-8, a timestamp outside 0 .. the int64 ns range) is the same error, or, with an
``on_bad_line`` handler, is told to it and skipped: the frames after it are read (python-can's candump reader is
started again after the bad line). Other formats' readers cannot go on after an error: it is raised.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import logging
import math
import time
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import IO, Any, Literal, cast

import can
from can.io.canutils import CanutilsLogReader
from can.io.generic import MessageReader
from pydantic import BaseModel, ConfigDict, Field, model_validator

from obu.can.decoder import FrameDecoder
from obu.profile import VehicleProfile
from obu.sample import MotionSample

__all__ = [
    "MAX_LOG_T_NS",
    "CanSettings",
    "LogReadError",
    "can_filters_for",
    "iter_log_messages",
    "iter_log_samples",
    "message_t_ns",
    "open_bus",
    "read_log_samples",
    "send_log",
]

logger = logging.getLogger(__name__)

Clock = Callable[[], float]
Sleep = Callable[[float], None]
BadLineHandler = Callable[[str], None]
"""Told each bad line of a log (a message naming the file and the line) when it is skipped."""

MAX_LOG_T_NS = 2**63
"""Frame times are int64 ns (year 2262): a log time at or beyond is not a frame's."""


class LogReadError(ValueError):
    """A CAN log cannot be read (on): the message names the file, and the line of a text log."""


class CanSettings(BaseModel):
    """Either a live bus (``interface`` + ``channel``) or a log file (``log_file`` + ``replay``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    interface: str | None = Field(
        default=None, description="python-can interface name: socketcan, virtual, pcan, kvaser, slcan, ..."
    )
    channel: str | None = Field(default=None, description="e.g. can0 (socketcan) or any name (virtual)")
    bitrate: int | None = Field(default=None, gt=0, le=8_000_000, description="bit/s, where the interface sets it")
    log_file: Path | None = Field(default=None, description="any format can.LogReader reads: .log .asc .blf ...")
    replay: Literal["realtime", "fast"] = Field(default="fast", description="pace of a log replay")
    replay_speed: float = Field(default=1.0, gt=0.0, le=1000.0, description="time scale in realtime replay")

    @model_validator(mode="after")
    def _check(self) -> CanSettings:
        if (self.interface is None) == (self.log_file is None):
            raise ValueError("give either interface (a live bus) or log_file (a replay), not both or neither")
        return self


def message_t_ns(msg: can.Message) -> int:
    """A frame's bus receive time in integer nanoseconds (sub-microsecond exact for epoch-based timestamps)."""
    return round(msg.timestamp * 1e9)


def can_filters_for(decoder: FrameDecoder) -> list[dict[str, Any]]:
    """python-can ``can_filters`` passing only the frames the decoder needs (kernel-level on socketcan)."""
    return [
        {"can_id": fid, "can_mask": 0x1FFFFFFF if fid > 0x7FF else 0x7FF, "extended": fid > 0x7FF}
        for fid in sorted(decoder.frame_ids)
    ]


def open_bus(settings: CanSettings, can_filters: list[dict[str, Any]] | None = None) -> can.BusABC:
    """Open the live bus the settings name. Raises ValueError for log settings, can.CanError when it fails."""
    if settings.interface is None:
        raise ValueError(f"settings name a log file ({settings.log_file}), not a bus: use iter_log_messages")
    kwargs: dict[str, Any] = {"interface": settings.interface, "channel": settings.channel}
    if settings.bitrate is not None:
        kwargs["bitrate"] = settings.bitrate
    if can_filters is not None:
        kwargs["can_filters"] = can_filters
    logger.info("opening CAN bus interface=%s channel=%s", settings.interface, settings.channel)
    return can.Bus(**kwargs)



def log_format_problem(path: Path) -> str | None:
    """Why python-can would not read ``path`` as a CAN log (it picks the reader by the file name's suffix, also under
    ``.gz``: ``car.asc.gz``), or None when its name is one of the formats it reads."""
    from can.io.player import MESSAGE_READERS

    suffixes = [x.lower() for x in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    if suffixes and suffixes[-1] in MESSAGE_READERS:
        return None
    name = "".join(path.suffixes) or "no suffix"
    known = ", ".join(sorted(MESSAGE_READERS))
    return f"{name} is not a log format python-can reads (it goes by the file name: {known})"


def open_log_reader(path: Path, **kwargs: Any) -> MessageReader:
    """``can.LogReader(path)``, with a file whose name python-can does not know as a log format reported as a
    ``ValueError`` naming the file and the suffixes it reads (:func:`log_format_problem`)."""
    problem = log_format_problem(path)
    if problem is not None:
        raise ValueError(f"CAN log {path}: {problem}")
    return can.LogReader(path, **kwargs)


class _Lines:
    """A text file's lines as python-can's text readers iterate them, counted: ``n`` is the number of the last line
    read, ``last`` that line; ``reading`` is True while (or when an exception left) the file being read, not a
    line being parsed. Closing it closes the file."""

    def __init__(self, file: IO[str]) -> None:
        self._file = file
        self.n = 0
        self.last = ""
        self.reading = False

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        self.reading = True
        line = next(self._file)
        self.reading = False
        self.n += 1
        self.last = line
        return line

    def readline(self, size: int = -1) -> str:
        line = self._file.readline(size)
        if line:
            self.n += 1
            self.last = line
        return line

    def close(self) -> None:
        self._file.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)


def _is_candump(path: Path) -> bool:
    return path.name.lower().endswith((".log", ".log.gz"))


def _line_problem(path: Path, lines: _Lines, what: str) -> str:
    return f"CAN log {path}:{lines.n}: not a candump frame: {lines.last.strip()[:80]!r} ({what})"


def _exc_text(exc: BaseException) -> str:
    """``Type: message``, the type with its module unless a builtin (``struct.error``, not ``error``)."""
    kind = type(exc)
    name = kind.__qualname__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"
    return f"{name}: {exc}"


def _checked_timestamp(msg: can.Message) -> str | None:
    """Why a frame's timestamp cannot be a frame time (not finite, negative, beyond int64 ns), or None."""
    ts = msg.timestamp
    if math.isfinite(ts) and 0.0 <= ts * 1e9 < MAX_LOG_T_NS:
        return None
    return f"timestamp {ts!r} is not within 0 .. the int64 ns range"


def _candump_messages(path: Path, on_bad_line: BadLineHandler | None) -> Generator[can.Message, None, None]:
    """python-can's candump reader over the file, started again after each bad line (module docstring)."""
    opener = gzip.open if path.suffix.lower() == ".gz" else open
    with opener(path, "rt", encoding="utf-8", errors="surrogateescape") as fh:
        lines = _Lines(fh)
        while True:
            try:
                for msg in CanutilsLogReader(cast(io.TextIOWrapper, lines)):
                    bad_time = _checked_timestamp(msg)
                    if bad_time is not None:
                        problem = _line_problem(path, lines, bad_time)
                        if on_bad_line is None:
                            raise LogReadError(problem)
                        on_bad_line(problem)
                        continue
                    yield msg
                return
            except LogReadError:
                raise
            except Exception as exc:  # python-can's parser: ValueError, IndexError, ...; a broken .gz: OSError
                if lines.reading:  # not a line: the file itself fails (a broken .gz): it cannot go on
                    raise LogReadError(f"CAN log {path}: cannot read on after line {lines.n}: {_exc_text(exc)}"
                                       ) from None
                problem = _line_problem(path, lines, _exc_text(exc))
                if on_bad_line is None:
                    raise LogReadError(problem) from None
                on_bad_line(problem)


def _reader_messages(path: Path) -> Generator[can.Message, None, None]:
    """Any other format through ``can.LogReader``, its errors raised as :class:`LogReadError` naming the file (and
    the line, for a text format)."""
    # ASC files store times relative to a header date: ask for absolute ones (their start is exact to the ms)
    kwargs = {"relative_timestamp": False} if path.name.lower().endswith((".asc", ".asc.gz")) else {}
    problem = log_format_problem(path)
    if problem is not None:
        raise LogReadError(f"CAN log {path}: {problem}")
    count = 0
    lines: _Lines | None = None
    try:
        with open_log_reader(path, **kwargs) as reader:
            file = getattr(reader, "file", None)
            if isinstance(file, io.TextIOBase):  # a text format: count its lines, to say where it failed
                lines = _Lines(cast(IO[str], file))
                reader.file = lines  # type: ignore[attr-defined]
            for msg in reader:
                bad_time = _checked_timestamp(msg)
                if bad_time is not None:
                    raise ValueError(bad_time)
                count += 1
                yield msg
    except Exception as exc:  # python-can's readers raise many kinds of errors for a bad file (struct.error, ...)
        where = f"{path}:{lines.n}" if lines is not None and lines.n else str(path)
        raise LogReadError(f"CAN log {where}: cannot read (after {count} frames): {_exc_text(exc)}") from None


def iter_log_messages(
    path: str | Path,
    *,
    realtime: bool = False,
    speed: float = 1.0,
    clock: Clock = time.monotonic,
    sleep: Sleep = time.sleep,
    on_bad_line: BadLineHandler | None = None,
) -> Iterator[can.Message]:
    """The frames of a log file in file order, timestamps as recorded.

    ``realtime``: a frame recorded ``dt`` seconds after the first is yielded no earlier than ``dt / speed`` seconds
    (by ``clock``) after the first was, sleeping with ``sleep`` as needed; otherwise as fast as the file reads.
    Raises :class:`LogReadError` naming the file (and line) for a log it cannot read; ``on_bad_line``: a candump
    line that is not a frame is told to it and skipped instead (module docstring).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CAN log {path}: no such file")
    start_clock: float | None = None
    start_ts = 0.0
    messages = _candump_messages(path, on_bad_line) if _is_candump(path) else _reader_messages(path)
    with contextlib.closing(messages):
        for msg in messages:
            if realtime:
                if start_clock is None:
                    start_clock, start_ts = clock(), msg.timestamp
                else:
                    wait = start_clock + (msg.timestamp - start_ts) / speed - clock()
                    if wait > 0.0:
                        sleep(wait)
            yield msg


def iter_log_samples(
    profile: VehicleProfile,
    path: str | Path,
    realtime: bool = False,
    *,
    decoder: FrameDecoder | None = None,
    speed: float = 1.0,
    clock: Clock = time.monotonic,
    sleep: Sleep = time.sleep,
    on_bad_line: BadLineHandler | None = None,
) -> Iterator[MotionSample]:
    """Decode a log into MotionSamples (see iter_log_messages for pacing and bad lines). Pass ``decoder`` to read
    its counters."""
    dec = FrameDecoder(profile) if decoder is None else decoder
    feed = dec.feed
    for msg in iter_log_messages(path, realtime=realtime, speed=speed, clock=clock, sleep=sleep,
                                 on_bad_line=on_bad_line):
        if msg.is_error_frame or msg.is_remote_frame:
            continue
        sample = feed(msg.arbitration_id, msg.data, round(msg.timestamp * 1e9))
        if sample is not None:
            yield sample


def read_log_samples(profile: VehicleProfile, path: str | Path) -> list[MotionSample]:
    """Every MotionSample of a log, decoded as fast as possible."""
    dec = FrameDecoder(profile)
    samples = list(iter_log_samples(profile, path, decoder=dec))
    logger.info("decoded %s: %s", path, dec.counters)
    return samples


def send_log(
    path: str | Path,
    bus: can.BusABC,
    *,
    realtime: bool = True,
    speed: float = 1.0,
    clock: Clock = time.monotonic,
    sleep: Sleep = time.sleep,
) -> int:
    """Replay a log onto a bus (e.g. a ``virtual`` one feeding a daemon); returns the number of frames sent."""
    count = 0
    for msg in iter_log_messages(path, realtime=realtime, speed=speed, clock=clock, sleep=sleep):
        if msg.is_error_frame:
            continue
        bus.send(msg)
        count += 1
    return count
