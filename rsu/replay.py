"""Offline RSU replay: detector actuations from a file -> the calibration messages the RSUs would broadcast.

``cvis rsu replay`` wires :func:`rsu.calibration.build_calibration` (the message builder the daemon uses) to files.
Actuations are processed in on-time order; each RSU numbers its messages from 0 (``seq``, the envelope's per-sender
counter; ``sender_id`` = the RSU ID) and sends each at ``on_time_ns + latency_ns`` (the RSU's processing delay,
default 5 ms). With ``rsu_id`` only that RSU's actuations are used; the others are counted as skipped. An actuation
whose loop is not in the database, or belongs to another RSU than it names, or that gives no valid message (e.g. a
``sent_at_ns`` beyond int64 ns), is reported with its ``file:line`` and skipped; the others are still written.

Of the daemon's detector hygiene (:mod:`rsu.hygiene`) only the duplicate rule is applied, as the daemon applies it:
an actuation with the same RSU, loop and ``on_time_ns`` as the loop's previous message gives no second message --
reported as ``duplicate``, or, when it only adds the ``off_time_ns`` the first one lacked, counted as an off update.
The other rules (time skew, out of order, chatter debounce, fault flags) are not applied: the output is one message
per distinct actuation of the file, not a simulation of a live daemon.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from protocol.calibration import CalibrationMessage
from protocol.codec import encode
from protocol.validation import from_validation_error
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from rsu.detector_files import InputProblem, SourcedActuation, read_actuations_jsonl, read_sumo_instant

__all__ = ["DEFAULT_LATENCY_NS", "RsuReplaySummary", "build_messages", "replay_files"]

DEFAULT_LATENCY_NS = 5_000_000


@dataclass(slots=True)
class RsuReplaySummary:
    actuations_read: int = 0
    skipped_other_rsu: int = 0
    messages_written: int = 0
    off_updates: int = 0
    """Actuations that repeated an earlier one only to add its off time: no second message (as in the daemon)."""
    per_rsu: dict[str, int] = field(default_factory=dict)
    problems: list[InputProblem] = field(default_factory=list)


def build_messages(
    index: RoadIndex,
    actuations: Iterable[SourcedActuation],
    *,
    rsu_id: str | None = None,
    latency_ns: int = DEFAULT_LATENCY_NS,
    summary: RsuReplaySummary | None = None,
) -> list[CalibrationMessage]:
    """Calibration messages for actuations (pure), in on-time order, numbered per RSU; one per distinct actuation
    (duplicates and off updates give none, see the module docstring). Bad items go to ``summary.problems``."""
    summ = summary if summary is not None else RsuReplaySummary()
    seqs: dict[str, int] = {}
    last: dict[tuple[str, str], tuple[int, bool, str]] = {}
    """(RSU, loop) -> the on time of its newest message, whether that actuation had its off time, where it was."""
    out: list[CalibrationMessage] = []
    # A stable sort: actuations with the same on time on the same loop stay in file order (first one wins).
    for item in sorted(actuations, key=lambda a: (a.actuation.on_time_ns, a.actuation.loop_id)):
        act = item.actuation
        if rsu_id is not None and act.rsu_id != rsu_id:
            summ.skipped_other_rsu += 1
            continue
        key = (act.rsu_id, act.loop_id)
        prev = last.get(key)
        if prev is not None and prev[0] == act.on_time_ns:
            if not prev[1] and act.off_time_ns is not None:
                last[key] = (act.on_time_ns, True, prev[2])
                summ.off_updates += 1
            else:
                summ.problems.append(InputProblem(item.where, "duplicate", (
                    f"actuation of loop {act.loop_id!r} at {act.on_time_ns}: already seen at {prev[2]}")))
            continue
        seq = seqs.get(act.rsu_id, 0)
        try:
            msg = build_calibration(index, act, sender_id=act.rsu_id, seq=seq, sent_at_ns=act.on_time_ns + latency_ns)
        except ValueError as exc:  # CalibrationError, or a ValidationError (a value no message can carry)
            reason = from_validation_error("CalibrationMessage", exc) if isinstance(exc, ValidationError) else exc
            summ.problems.append(InputProblem(item.where, "rejected", str(reason)))
            continue
        seqs[act.rsu_id] = seq + 1
        last[key] = (act.on_time_ns, act.off_time_ns is not None, item.where)
        out.append(msg)
    for rsu, n in seqs.items():
        summ.per_rsu[rsu] = summ.per_rsu.get(rsu, 0) + n
    return out


def replay_files(
    index: RoadIndex,
    out_path: str | Path,
    *,
    sumo_instant: str | Path | None = None,
    actuations: str | Path | None = None,
    rsu_id: str | None = None,
    epoch_ns: int = 0,
    latency_ns: int = DEFAULT_LATENCY_NS,
    speed_trap: bool = False,
) -> RsuReplaySummary:
    """Read one detector file (exactly one of ``sumo_instant`` / ``actuations``), write calibration JSON Lines."""
    if (sumo_instant is None) == (actuations is None):
        raise ValueError("give exactly one of sumo_instant and actuations")
    summary = RsuReplaySummary()
    acts: list[SourcedActuation] = []
    if sumo_instant is not None:
        loop_rsu = {loop.id: loop.rsu_id for loop in index.db.loops}
        acts, summary.problems = read_sumo_instant(sumo_instant, loop_rsu, epoch_ns=epoch_ns, speed_trap=speed_trap)
    elif actuations is not None:
        acts, summary.problems = read_actuations_jsonl(actuations)
    summary.actuations_read = len(acts)
    msgs = build_messages(index, acts, rsu_id=rsu_id, latency_ns=latency_ns, summary=summary)
    with Path(out_path).open("wb") as fh:
        for msg in msgs:
            fh.write(encode(msg))
            fh.write(b"\n")
    summary.messages_written = len(msgs)
    return summary
