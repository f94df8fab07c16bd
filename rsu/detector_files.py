"""Detector feeds from files: JSON Lines of LoopActuation, and SUMO ``instantInductionLoop`` output XML.

Both readers return the actuations they could read and the problems they met (file, line, a code, a message):
a bad line or event is skipped and reported (one line each), never fatal. A file that cannot be read at all
(missing, not XML, an unknown encoding) raises :class:`DetectorFileError`.

SUMO ``instantInductionLoop`` output (``<instantE1>`` root, one ``<instantOut>`` per event)::

    <instantOut id="det0" time="12.34" state="enter" vehID="veh0" speed="13.89" length="5.00" type="car"/>

* ``state="enter"`` -- the vehicle's front entered the detector: an actuation, ``on_time_ns =
  epoch_ns + round(time * 1e9)`` (SUMO's ``time`` is seconds since the simulation start; ``epoch_ns`` maps it onto
  UTC ns, default 0); a time that is not a number >= 0 or maps beyond int64 ns is reported (``bad_event``);
* ``state="leave"`` -- its back left: the off time of that vehicle's open actuation on that detector (``occupancy_s``
  follows); a leave without an enter (the vehicle was on the loop at the start) is reported;
* ``state="stay"`` and other states are ignored.

The detector ``id`` maps to a loop ID as the SUMO importer maps it (:func:`road_db.formats.sumo_xml.db_id`); a
detector that is not a loop of the database is reported (``unknown_loop``). SUMO knows each vehicle's true speed and
length; a single loop does not, so they are copied into the actuation only with ``speed_trap=True`` (a dual-loop
speed trap). The actuation's envelope: ``sender_id`` = ``sender_id`` argument, ``seq`` = its order in the file's
output (sorted by on time), ``sent_at_ns`` = the on time.
"""

from __future__ import annotations

import math
import xml.parsers.expat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from protocol.codec import decode_loop_actuation
from protocol.detector import LoopActuation
from protocol.envelope import INT64_MAX
from protocol.errors import ProtocolError
from protocol.validation import from_validation_error
from road_db.formats.sumo_xml import db_id

__all__ = ["DetectorFileError", "InputProblem", "SourcedActuation", "read_actuations_jsonl", "read_sumo_instant"]


class DetectorFileError(ValueError):
    """A detector file that cannot be read at all; the message names the file (and line)."""


@dataclass(frozen=True, slots=True)
class InputProblem:
    """A skipped input: where (``file:line``), a short ``code`` for counters, and a message."""

    where: str
    code: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


@dataclass(frozen=True, slots=True)
class SourcedActuation:
    """An actuation and where in its file it came from (``file:line``)."""

    where: str
    actuation: LoopActuation


def read_actuations_jsonl(path: str | Path) -> tuple[list[SourcedActuation], list[InputProblem]]:
    """LoopActuation messages, one JSON object per line (blank lines skipped)."""
    path = Path(path)
    out: list[SourcedActuation] = []
    problems: list[InputProblem] = []
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise DetectorFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    with fh:
        for line_no, raw in enumerate(fh, start=1):
            line = raw.strip()
            if not line:
                continue
            try:
                out.append(SourcedActuation(f"{path}:{line_no}", decode_loop_actuation(line)))
            except ProtocolError as exc:
                problems.append(InputProblem(f"{path}:{line_no}", "bad_message", str(exc)))
    return out, problems


@dataclass(slots=True)
class _Open:
    loop_id: str
    on_time_ns: int
    speed_mps: float | None
    length_m: float | None
    line: int
    off_time_ns: int | None = None


def read_sumo_instant(
    path: str | Path,
    loop_rsu: Mapping[str, str],
    *,
    epoch_ns: int = 0,
    speed_trap: bool = False,
    sender_id: str = "sumo",
) -> tuple[list[SourcedActuation], list[InputProblem]]:
    """Actuations from SUMO instantInductionLoop output; ``loop_rsu`` maps the database's loop IDs to their RSU."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DetectorFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    problems: list[InputProblem] = []
    done: list[_Open] = []
    open_: dict[tuple[str, str], _Open] = {}
    parser = xml.parsers.expat.ParserCreate()
    root_seen: list[str] = []

    def problem(code: str, message: str) -> None:
        problems.append(InputProblem(f"{path}:{parser.CurrentLineNumber}", code, message))

    def start(tag: str, attrs: dict[str, str]) -> None:
        if not root_seen:
            root_seen.append(tag)
            if tag != "instantE1":
                raise DetectorFileError(f"{path}:{parser.CurrentLineNumber}: not SUMO instantInductionLoop output "
                                        f"(root element <{tag}>, expected <instantE1>)")
            return
        if tag != "instantOut":
            return
        missing = [a for a in ("id", "time", "state", "vehID") if a not in attrs]
        if missing:
            problem("bad_event", f"<instantOut> without {', '.join(missing)}")
            return
        state = attrs["state"]
        if state not in ("enter", "leave"):
            return
        try:
            time_s = float(attrs["time"])
            speed = float(attrs["speed"]) if "speed" in attrs else None
            length = float(attrs["length"]) if "length" in attrs else None
        except ValueError as exc:
            problem("bad_event", f"<instantOut id={attrs['id']!r}>: {exc}")
            return
        if not (math.isfinite(time_s) and time_s >= 0.0):
            problem("bad_event", f"<instantOut id={attrs['id']!r}>: time {attrs['time']!r} is not a time >= 0")
            return
        offset_ns = time_s * 1e9
        t_ns = epoch_ns + round(offset_ns) if math.isfinite(offset_ns) else None
        if t_ns is None or t_ns > INT64_MAX:
            problem("bad_event", f"<instantOut id={attrs['id']!r}>: time {attrs['time']!r} s after the epoch "
                    f"{epoch_ns} is beyond the int64 nanosecond range")
            return
        loop_id = db_id(attrs["id"])
        if loop_id not in loop_rsu:
            problem("unknown_loop", f"detector {attrs['id']!r} is not a loop of the road database")
            return
        key = (loop_id, attrs["vehID"])
        if state == "enter":
            if key in open_:
                done.append(open_.pop(key))
            ok_speed = speed if speed is not None and 0.0 <= speed <= 200.0 else None
            ok_len = length if length is not None and 0.0 < length <= 50.0 else None
            open_[key] = _Open(loop_id, t_ns, ok_speed, ok_len, parser.CurrentLineNumber)
            return
        entry = open_.pop(key, None)
        if entry is None:
            problem("leave_without_enter", f"vehicle {attrs['vehID']!r} left detector {attrs['id']!r} without "
                    "entering it (on the loop at the start?)")
            return
        entry.off_time_ns = max(t_ns, entry.on_time_ns)
        done.append(entry)

    parser.StartElementHandler = start
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as exc:
        raise DetectorFileError(f"{path}:{exc.lineno}: not well-formed XML: "
                                f"{xml.parsers.expat.ErrorString(exc.code)}") from None
    except LookupError as exc:  # the XML declaration names an encoding Python does not know
        raise DetectorFileError(f"{path}:{parser.CurrentLineNumber}: cannot read the XML: {exc}") from None
    done.extend(open_.values())
    done.sort(key=lambda e: (e.on_time_ns, e.loop_id))
    out: list[SourcedActuation] = []
    for e in done:
        try:
            out.append(SourcedActuation(f"{path}:{e.line}", LoopActuation(
                sender_id=sender_id, seq=len(out), sent_at_ns=e.on_time_ns, rsu_id=loop_rsu[e.loop_id],
                loop_id=e.loop_id, on_time_ns=e.on_time_ns, off_time_ns=e.off_time_ns,
                occupancy_s=None if e.off_time_ns is None else (e.off_time_ns - e.on_time_ns) / 1e9,
                speed_mps=e.speed_mps if speed_trap else None, vehicle_length_m=e.length_m if speed_trap else None,
            )))
        except ValueError as exc:  # a ValidationError: e.g. an occupancy beyond the protocol's limit
            reason = from_validation_error("LoopActuation", exc) if isinstance(exc, ValidationError) else exc
            problems.append(InputProblem(f"{path}:{e.line}", "bad_event", str(reason)))
    return out, problems
