"""Where CAN frames come from: a python-can bus chosen by name, or a log file replayed fast or in recorded time.

This is the I/O edge of CAN ingestion; decoding is :class:`obu.can.decoder.FrameDecoder` (pure). Frame times are
the bus receive times (``can.Message.timestamp``, seconds) converted to the OBU's time base, integer nanoseconds
(:func:`message_t_ns`). A log keeps its recorded timestamps in both replay modes; "realtime" only paces delivery.
Absolute times survive a ``.log`` (candump) file exactly and an ``.asc`` file to the millisecond; python-can's BLF
reader gives times relative to the file start only.
Replay pacing uses an injected ``clock`` (seconds, monotonic) and ``sleep`` so tests can drive it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import can
from can.io.generic import MessageReader
from pydantic import BaseModel, ConfigDict, Field, model_validator

from obu.can.decoder import FrameDecoder
from obu.profile import VehicleProfile
from obu.sample import MotionSample

__all__ = [
    "CanSettings",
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


def iter_log_messages(
    path: str | Path,
    *,
    realtime: bool = False,
    speed: float = 1.0,
    clock: Clock = time.monotonic,
    sleep: Sleep = time.sleep,
) -> Iterator[can.Message]:
    """The frames of a log file in file order, timestamps as recorded.

    ``realtime``: a frame recorded ``dt`` seconds after the first is yielded no earlier than ``dt / speed`` seconds
    (by ``clock``) after the first was, sleeping with ``sleep`` as needed; otherwise as fast as the file reads.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CAN log {path}: no such file")
    start_clock: float | None = None
    start_ts = 0.0
    # ASC files store times relative to a header date: ask for absolute ones (their start is exact to the ms)
    kwargs = {"relative_timestamp": False} if path.name.lower().endswith((".asc", ".asc.gz")) else {}
    with open_log_reader(path, **kwargs) as reader:
        for msg in reader:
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
) -> Iterator[MotionSample]:
    """Decode a log into MotionSamples (see iter_log_messages for pacing). Pass ``decoder`` to read its counters."""
    dec = FrameDecoder(profile) if decoder is None else decoder
    feed = dec.feed
    for msg in iter_log_messages(path, realtime=realtime, speed=speed, clock=clock, sleep=sleep):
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
