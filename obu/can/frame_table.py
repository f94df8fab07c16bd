"""A CAN log read once into compact arrays: what :class:`obu.can.replay_bus.ReplayBus` delivers from.

A replayed log is harness, not vehicle: on a car python-can hands the OBU binary frames from the kernel, and
parsing candump text while the run's clock is running costs the replaying host ~2 us a frame (a load-test worker
hosting 50 OBUs parses 9,000 lines a second). :func:`load_frame_table` therefore reads the whole log before the
replay starts, keeping only the frames the ID filter wants, into parallel arrays: receive times (``array('q')``,
log time ns), IDs (``array('L')``), a flags byte (extended ID, received) and the payloads (``bytes``, equal payloads
shared). Anything that is not a classic received data frame (remote, CAN FD, transmitted) is kept as its
:class:`can.Message` beside the arrays. Error frames are dropped (the replay never delivers them). About 60 bytes
a frame: a minute of a 175-frame/s car is 0.6 MB.

Bad lines: with ``skip_bad_lines`` (what :class:`obu.can.replay_bus.ReplayBus` asks for) a candump line that is not
a frame -- garbage, a byte that is not UTF-8, a timestamp beyond ``array('q')`` (int64 ns) -- is skipped and counted
(``bad_lines``, the first :data:`MAX_BAD_LINE_EXAMPLES` kept with file and line in ``bad_line_examples``), and the
frames after it are kept. Without it, the first bad line ends the table: ``error`` names it and the frames before it
are kept. Either way a log that cannot be read on (another format's reader failing, which cannot resume) keeps the
frames before the failure and ``error`` says why (the replay reports it when it gets that far).

Pure data, no clock; reads the file it is given.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from pathlib import Path

import can

from obu.can.log_frames import _bad_line, _candump_fields, _candump_line, iter_log_frames
from obu.can.source import MAX_LOG_T_NS

__all__ = ["MAX_BAD_LINE_EXAMPLES", "FrameTable", "load_frame_table"]

_EXT = 1
_RX = 2
MAX_BAD_LINE_EXAMPLES = 5


@dataclass(slots=True)
class FrameTable:
    """The wanted frames of one log, in file order (module docstring). ``special`` maps an index to the frame kept
    whole (not a classic received data frame); ``filtered`` counts the frames the ID filter skipped; ``bad_lines``
    the lines skipped as not frames (``bad_line_examples``: the first few, with file and line); ``error`` is why
    the log ends early (None: read to its end)."""

    t_ns: array[int] = field(default_factory=lambda: array("q"))
    ids: array[int] = field(default_factory=lambda: array("L"))
    flags: array[int] = field(default_factory=lambda: array("B"))
    data: list[bytes] = field(default_factory=list)
    special: dict[int, can.Message] = field(default_factory=dict)
    filtered: int = 0
    bad_lines: int = 0
    bad_line_examples: list[str] = field(default_factory=list)
    error: str | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    def note_bad_line(self, problem: str) -> None:
        """Count a skipped line (and keep it among the first examples)."""
        self.bad_lines += 1
        if len(self.bad_line_examples) < MAX_BAD_LINE_EXAMPLES:
            self.bad_line_examples.append(problem)

    def append_message(self, t_ns: int, msg: can.Message) -> None:
        """Keep one frame given as a message (plain received data frames go into the arrays). Raises ValueError
        (nothing kept) for a time outside int64 ns."""
        if not 0 <= t_ns < MAX_LOG_T_NS:
            raise ValueError(f"time {t_ns} ns is outside 0 .. the int64 ns range")
        k = len(self.t_ns)
        self.t_ns.append(t_ns)
        self.ids.append(msg.arbitration_id)
        self.flags.append((_EXT if msg.is_extended_id else 0) | (_RX if msg.is_rx else 0))
        self.data.append(bytes(msg.data))
        if msg.is_remote_frame or msg.is_fd or not msg.is_rx or msg.dlc != len(msg.data):
            self.special[k] = msg


def load_frame_table(path: str | Path, wanted_ids: frozenset[int] | None = None, *,
                     skip_bad_lines: bool = False) -> FrameTable:
    """Read ``path`` (candump ``.log`` on a fast path, any other format ``can.LogReader`` reads) into a
    :class:`FrameTable`, keeping the data frames whose ID is in ``wanted_ids`` (all when None); ``skip_bad_lines``:
    a line that is not a frame is counted and skipped, not the end (module docstring). Never raises for the log's
    contents (``error`` says where it stopped); a missing file is an ``OSError``."""
    path = Path(path)
    table = FrameTable()
    if path.suffix.lower() == ".log":
        _load_candump(path, wanted_ids, table, skip_bad_lines)
        return table
    skipped = {"feed_frames_filtered": 0}
    try:
        for t_ns, msg in iter_log_frames(path, wanted_ids=wanted_ids, skipped=skipped,
                                         on_bad_line=table.note_bad_line if skip_bad_lines else None):
            if not msg.is_error_frame:
                table.append_message(t_ns, msg)
    except Exception as exc:  # python-can's readers raise many kinds of errors for a bad file
        said = str(exc)  # iter_log_frames names the file already
        table.error = said if said.startswith(f"CAN log {path}:") else f"{type(exc).__name__}: {path}: {exc}"
    table.filtered = skipped["feed_frames_filtered"]
    return table


def _load_candump(path: Path, wanted: frozenset[int] | None, table: FrameTable, skip_bad_lines: bool) -> None:
    """The candump fast path (:func:`obu.can_feed._candump_fields`, no message built, equal payloads shared); any
    other line through :func:`obu.can_feed._candump_line`. Each line is read and judged on its own: a byte that is
    not UTF-8 (``surrogateescape``) or any exception spoils that line only."""
    t_arr, id_arr, fl_arr, data = table.t_ns, table.ids, table.flags, table.data
    payloads: dict[str, bytes] = {}
    filtered = 0
    with path.open(encoding="utf-8", errors="surrogateescape") as f:
        for n, line in enumerate(f, 1):
            try:
                parts = line.split()
                if not parts:
                    continue
                fields = _candump_fields(parts)
                if fields is None:  # remote, error and FD frames, odd timestamps
                    frame = _candump_line(line, wanted)
                    if frame is None:
                        continue
                    t_ns, msg = frame
                    if msg is None:
                        filtered += 1
                    elif not msg.is_error_frame:
                        table.append_message(t_ns, msg)
                    continue
                t_ns, ident, extended, rx, hexdata = fields
                if wanted is not None and ident not in wanted:
                    filtered += 1
                    continue
                payload = payloads.get(hexdata)
                if payload is None:
                    payload = payloads[hexdata] = bytes.fromhex(hexdata)
            except Exception as exc:  # whatever a line does, it ends here
                problem = _bad_line(path, n, line, exc)
                if not skip_bad_lines:
                    table.error = problem
                    break
                table.note_bad_line(problem)
                continue
            t_arr.append(t_ns)  # < MAX_LOG_T_NS: _candump_fields checked it
            id_arr.append(ident)
            fl_arr.append((_EXT if extended else 0) | (_RX if rx else 0))
            data.append(payload)
            if not rx:
                table.special[len(t_arr) - 1] = _message(table, len(t_arr) - 1)
    table.filtered = filtered


def _message(table: FrameTable, k: int) -> can.Message:
    fl = table.flags[k]
    payload = table.data[k]
    return can.Message(timestamp=0.0, arbitration_id=table.ids[k], is_extended_id=bool(fl & _EXT),
                       data=bytearray(payload), dlc=len(payload), is_rx=bool(fl & _RX))
