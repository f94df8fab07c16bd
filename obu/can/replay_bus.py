"""A python-can bus whose traffic is a recorded CAN log: the vehicle's ECUs, replayed, as a bus interface.

:class:`ReplayBus` is a :class:`can.BusABC`: the OBU opens it, sets its ID filters and reads it with ``recv`` (its
own polling or a :class:`can.Notifier`), exactly as it reads a vehicle's socketcan bus. Its receive side is the log,
read whole by :meth:`start` into compact arrays (:mod:`obu.can.frame_table`: candump ``.log`` exactly to the
nanosecond, any other format through ``can.LogReader``), so that no text is parsed while the run's clock runs; a
frame recorded at ``t`` (log time, ns) is received with the timestamp ``t + offset_ns`` (the common clock) once the
injected clock (``clock_ns``, UTC ns) has reached it (``realtime``), or at once (fast).

It replaces the two-hop replay of :mod:`obu.can_feed` (a feeder sends each frame onto a python-can ``virtual``
channel, which copies it into a queue, and the OBU receives it from there) where that hop is only cost: a load-test
host stepping a hundred OBUs spends more on the virtual channel's locks and copies than the OBUs on their frames.
Nothing is sent through it: :meth:`send` raises ``can.CanOperationError`` (a replay is one-way).

Filters: exact-ID filters (``can_mask`` covering the whole ID, what :func:`obu.can.source.can_filters_for`
gives) are applied before a frame is built, like a socketcan kernel filter (a candump line whose ID is not wanted is
skipped on its ID alone, counted when the log is read); any other filter is applied in software as each frame comes
due (either way a filtered frame is counted ``feed_frames_filtered`` and never ends a ``recv`` early).

Feed interface (:class:`obu.can_feed.LogFeed`): :meth:`start` (nothing is received before), :meth:`stop`,
:attr:`done` (the whole log delivered, stopped, or failed), :attr:`error` and the counters of
:class:`obu.can_feed.CanLogFeed` -- ``feed_frames_sent`` (received), ``feed_send_errors`` (always 0),
``feed_late_frames`` (received more than ``late_after_ns`` after their time: a reader falling behind),
``feed_late_max_us`` -- plus ``feed_frames_filtered`` (skipped by the ID filter). A candump line that is not a frame
is skipped and counted ``feed_bad_lines`` (known at :meth:`start`, when the log is read; ``error`` keeps the first,
with file and line, and the first few are logged) and the frames after it are replayed, as
:class:`obu.can_feed.CanLogFeed` does. A log that cannot be read on (another format's reader failing) is replayed up
to the failure, which then ends the feed (``feed_read_errors``, ``error``, logged), and the bus stays silent: it
never raises into the reader.

Registered with python-can as the interface ``cvis_replay`` (``can.Bus(interface="cvis_replay", channel=LOG)``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from obu.can.frame_table import FrameTable, load_frame_table
from obu.can.log_frames import FeedError, _Frame

__all__ = ["ReplayBus"]

logger = logging.getLogger(__name__)

_FULL_STD = 0x7FF


_new = object.__new__


def _frame(timestamp: float, arbitration_id: int, is_extended_id: bool, channel: str, payload: bytes,
           is_rx: bool) -> _Frame:
    """A classic data frame: what ``_Frame(timestamp, arbitration_id, is_extended_id, False, False, channel,
    len(payload), bytearray(payload), False, is_rx)`` makes, its slots set directly (half the cost: no argument
    binding, no checks in ``Message.__init__``). :meth:`ReplayBus.recv` has these lines written out."""
    msg: _Frame = _new(_Frame)
    msg.timestamp = timestamp
    msg.arbitration_id = arbitration_id
    msg.is_extended_id = is_extended_id
    msg.is_remote_frame = False
    msg.is_error_frame = False
    msg.channel = channel
    msg.is_fd = False
    msg.is_rx = is_rx
    msg.bitrate_switch = False
    msg.error_state_indicator = False
    msg.data = bytearray(payload)
    msg.dlc = len(payload)
    return msg


class _Finished(Exception):
    """Raised out of ``_recv_internal`` when the replay ends while a ``recv`` waits (caught by :meth:`recv`)."""


_FULL_EXT = 0x1FFFFFFF


class ReplayBus(can.BusABC):
    """The frames of ``channel`` (a CAN log's path) as a python-can bus (module docstring).

    ``offset_ns`` maps log time to the common clock; ``realtime`` paces delivery by ``clock_ns``;
    ``late_after_ns`` is the lateness counted ``feed_late_frames``. Raises :class:`obu.can_feed.FeedError` for a
    missing log.
    """

    def __init__(
        self,
        channel: str | Path,
        can_filters: Any = None,
        *,
        offset_ns: int = 0,
        realtime: bool = True,
        clock_ns: Callable[[], int] = time.time_ns,
        late_after_ns: int = 5_000_000,
        **kwargs: Any,
    ) -> None:
        self.path = Path(channel)
        if not self.path.is_file():
            raise FeedError(f"CAN log {self.path}: no such file")
        self.channel_info = f"cvis_replay {self.path}"
        self.offset_ns = offset_ns
        self.realtime = realtime
        self._clock_ns = clock_ns
        self._late_after_ns = late_after_ns
        self.error: str | None = None
        self.counters: dict[str, int] = dict.fromkeys(
            ("feed_frames_sent", "feed_send_errors", "feed_late_frames", "feed_late_max_us", "feed_frames_filtered",
             "feed_bad_lines", "feed_read_errors"), 0)
        self._wanted: frozenset[int] | None = None
        self._table: FrameTable | None = None
        self._i = 0  # the next frame of the table
        self._started = False
        self._done = False
        self._stop = threading.Event()
        self._channel = str(self.path)
        super().__init__(channel=self._channel, can_filters=can_filters, **kwargs)

    # -- python-can ------------------------------------------------------------------------------------------------
    def _apply_filters(self, filters: Any) -> None:
        """Exact-ID filters become a set checked on the ID before a frame is built; others stay in software (so do
        filters set once the replay has started): :meth:`_recv_internal` applies them."""
        if self._started:
            return
        self._wanted = None
        if not filters:
            return
        wanted = set()
        for f in filters:
            ext = f.get("extended")
            full = _FULL_EXT if ext or f["can_id"] > _FULL_STD else _FULL_STD
            if f.get("can_mask", 0) & full != full:
                return  # a masked range: python-can's software filtering (BusABC.recv) does it
            wanted.add(int(f["can_id"]) & full)
        self._wanted = frozenset(wanted)
        self._filters = None  # done here, not again in BusABC.recv

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            table = self._table
            wait_s = None
            if table is not None:
                due = self._pop_due(table)
                if isinstance(due, float):
                    wait_s = due
                else:
                    msg, t_ns, now = due
                    if self._filters is not None and not self._matches_filters(msg):
                        self.counters["feed_frames_filtered"] += 1
                        continue
                    return self._take(t_ns, msg, now), True
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return None, True
                wait_s = left if wait_s is None else min(wait_s, left)
            if self._stop.wait(wait_s if wait_s is not None else 0.1) and self._done:
                raise _Finished

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's ``recv``: the next frame due within ``timeout`` (None: wait for one), filtered; a finished
        replay returns None at once. (``BusABC.recv``'s loop is not needed: :meth:`_recv_internal` waits and
        filters itself, and going through it cost a microsecond a frame.)

        The path of a frame that is due with no software filter is :meth:`_pop_due`, :meth:`_build` and
        :meth:`_take` written out in one function (the same steps in the same order): the calls and the tuple
        between them were a third of a frame's cost."""
        table = self._table
        if table is not None and self._filters is None:  # the fast path: a frame is due, no software filter
            i = self._i
            t_ns = table.t_ns[i] + self.offset_ns
            now = self._clock_ns() if self.realtime else None
            if now is None or t_ns <= now:
                self._i = i + 1
                special = table.special
                if special and i in special:
                    msg = special[i]
                    msg.timestamp = t_ns / 1e9
                    msg.channel = self._channel
                else:  # _build's frame, its slots set directly (Message.__init__ sets the same ones, no check)
                    fl = table.flags[i]
                    payload = table.data[i]
                    msg = _new(_Frame)
                    msg.timestamp = t_ns / 1e9
                    msg.arbitration_id = table.ids[i]
                    msg.is_extended_id = fl & 1 != 0
                    msg.is_remote_frame = False
                    msg.is_error_frame = False
                    msg.channel = self._channel
                    msg.is_fd = False
                    msg.is_rx = fl & 2 != 0
                    msg.bitrate_switch = False
                    msg.error_state_indicator = False
                    msg.data = bytearray(payload)
                    msg.dlc = len(payload)
                if i + 1 == len(table.t_ns):
                    self._end(table)
                c = self.counters
                if now is not None and now - t_ns > self._late_after_ns:
                    c["feed_late_frames"] += 1
                    if (now - t_ns) // 1000 > c["feed_late_max_us"]:
                        c["feed_late_max_us"] = (now - t_ns) // 1000
                c["feed_frames_sent"] += 1
                return msg
            if timeout == 0.0:
                return None
        if self._done:
            return None
        try:
            return self._recv_internal(timeout)[0]
        except _Finished:
            return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError(f"{self.channel_info}: a replayed log is receive-only")

    def shutdown(self) -> None:
        self.stop()
        super().shutdown()

    # -- feed ------------------------------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        """True once the whole log was received (or the replay was stopped or failed)."""
        return self._done

    def start(self) -> None:
        """Start delivering (a bus opened but not started receives nothing)."""
        if self._started:
            raise RuntimeError("ReplayBus.start called twice")
        self._started = True
        try:
            table = load_frame_table(self.path, self._wanted, skip_bad_lines=True)
        except Exception as exc:
            self.counters["feed_read_errors"] += 1
            self._fail(f"{type(exc).__name__}: {exc}")
            return
        self.counters["feed_frames_filtered"] += table.filtered
        if table.bad_lines:
            self.counters["feed_bad_lines"] += table.bad_lines
            self.error = table.bad_line_examples[0]
            for problem in table.bad_line_examples:
                logger.warning("CAN replay of %s: line skipped: %s", self.path, problem)
            if table.bad_lines > len(table.bad_line_examples):
                logger.warning("CAN replay of %s: %d bad lines skipped in all (feed_bad_lines)", self.path,
                               table.bad_lines)
        if len(table):
            self._table = table
        else:
            self._end(table)

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop delivering (idempotent); a reader waiting in ``recv`` returns at once."""
        if not self._done:
            self._done = True
            self._table = None
            logger.info("CAN replay of %s done: %s", self.path, self.counters)
        self._stop.set()

    # -- internals -------------------------------------------------------------------------------------------------
    def _pop_due(self, table: FrameTable) -> tuple[can.Message, int, int | None] | float:
        """The next frame, taken, if the clock has reached it: ``(frame, its time, now)`` (now None: fast
        replay); else the seconds until it is due."""
        i = self._i
        t_ns = table.t_ns[i] + self.offset_ns
        now = self._clock_ns() if self.realtime else None
        if now is not None and t_ns > now:
            return (t_ns - now) * 1e-9
        self._i = i + 1
        msg = self._build(table, i, t_ns)
        if self._i == len(table):
            self._end(table)
        return msg, t_ns, now

    def _build(self, table: FrameTable, i: int, t_ns: int) -> can.Message:
        special = table.special.get(i) if table.special else None
        if special is not None:
            special.timestamp = t_ns / 1e9
            special.channel = self._channel
            return special
        fl = table.flags[i]
        return _frame(t_ns / 1e9, table.ids[i], fl & 1 != 0, self._channel, table.data[i], fl & 2 != 0)

    def _end(self, table: FrameTable) -> None:
        """The table's last frame was taken: a broken log fails here (as far as it could be read), else done."""
        if table.error is not None:
            self.counters["feed_read_errors"] += 1
            self._fail(table.error)
        else:
            self.stop()

    def _take(self, t_ns: int, msg: can.Message, now_ns: int | None) -> can.Message:
        c = self.counters
        if now_ns is not None and now_ns - t_ns > self._late_after_ns:
            c["feed_late_frames"] += 1
            if (now_ns - t_ns) // 1000 > c["feed_late_max_us"]:
                c["feed_late_max_us"] = (now_ns - t_ns) // 1000
        c["feed_frames_sent"] += 1
        return msg

    def _fail(self, error: str) -> None:
        self.error = error
        logger.error("CAN replay of %s stopped: %s", self.path, self.error)
        self.stop()
