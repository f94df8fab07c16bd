"""The simulated vehicle's CAN bus: a recorded CAN log replayed onto a python-can ``virtual`` channel.

The OBU daemon then reads that channel through python-can exactly as it reads a vehicle's bus (ID filters, a
Notifier or the daemon's own polling), so the same code runs in the car and in demos, tests and load tests.

Two feeders, one time rule:

* :class:`CanLogFeed` -- one log, in its own thread (``cvis obu run --can-log``, one OBU per process);
* :class:`FeedHub` -- the logs of every OBU a load-test worker hosts, merged (a heap of each log's next frame) and
  sent by **one** thread, the host's, which calls :meth:`FeedHub.pump` in its loop: no thread per OBU waking 175
  times a second. :meth:`FeedHub.open_feed` has the signature of :func:`open_log_feed`, so the
  daemon takes either (``ObuDaemon(feed_opener=hub.open_feed)``); each OBU's :class:`HubFeed` keeps its own
  counters.

Time: a frame recorded at ``t`` (log time, ns) is stamped ``t + offset_ns`` with ``offset_ns = epoch_ns -
file_t0_ns`` -- the common clock the RSUs use -- and sent with ``preserve_timestamps`` so the receiver sees that
time. ``realtime``: a frame is sent once the clock (``clock_ns``, UTC ns; injected) reaches its stamped time -- the
thread feed waits for each frame (an ``Event.wait``, so :meth:`CanLogFeed.stop` ends it at once), the hub sends at
each pump every frame due by then -- and counted ``feed_late_frames`` when sent more than ``late_after_ns`` after
it; otherwise the log is sent as fast as the bus takes it. Error frames in the log are skipped; a frame the bus
refuses is counted and the feed goes on. A line of a candump log that is not a frame (garbage, a byte that is not
UTF-8, a timestamp beyond the int64 ns range) is skipped and counted ``feed_bad_lines`` -- the frames after it are
replayed -- and ``error`` keeps the first such problem (file and line) for the logs; a log of another format whose
reader fails part-way (python-can's readers cannot go on after an error) ends its feed there, counted
``feed_read_errors`` (``error`` then says why). Never an exception into the host.

Reading: candump ``.log`` files (what the sim writes) are parsed here, exactly to the nanosecond, classic data
frames on a fast path and any other line (remote, error, CAN FD) by python-can's own reader; other formats go
through ``can.LogReader``. Frames are :class:`can.Message` objects whose deep copy (the virtual bus copies every
frame for each receiver) is built field by field: ``copy.deepcopy`` of the payload was most of a send's cost.
"""

from __future__ import annotations

import heapq
import io
import itertools
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

import can
from can.io.canutils import CanutilsLogReader

from obu.can.source import MAX_LOG_T_NS, _exc_text, log_format_problem, open_log_reader

__all__ = ["CanLogFeed", "FeedError", "FeedHub", "FeedOpener", "HubFeed", "LogFeed", "first_frame_t_ns",
           "iter_log_frames", "log_offset_ns", "open_log_feed", "sim_run_t0_ns"]

logger = logging.getLogger(__name__)

_CAN_ERR_FLAG = 0x20000000
_COUNTERS = ("feed_frames_sent", "feed_send_errors", "feed_late_frames", "feed_late_max_us", "feed_bad_lines",
             "feed_read_errors")
_LOG_BAD_LINES = 5
"""Bad lines logged (warning) per feed; the others are only counted."""
BadLineHandler = Callable[[str], None]
"""Told each bad line of a log (a message naming the file and the line) when the reader skips it."""


class FeedError(ValueError):
    """The log cannot be replayed (missing file, unreadable, empty): the message names the file."""


class LogFeed(Protocol):
    """What the OBU daemon needs of a feed (:class:`CanLogFeed`, :class:`HubFeed`)."""

    counters: dict[str, int]
    error: str | None

    @property
    def done(self) -> bool: ...

    def start(self) -> None: ...

    def stop(self, timeout_s: float = 1.0) -> None: ...


class FeedOpener(Protocol):
    """:func:`open_log_feed`'s signature (a feed of a log, not started)."""

    def __call__(self, path: str | Path, channel: str, *, epoch_ns: int | None, lead_s: float,
                 file_t0_ns: int | None, realtime: bool, clock_ns: Callable[[], int] = ...) -> LogFeed: ...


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


def _send(bus: can.BusABC, msg: can.Message, t_ns: int, channel: str, counters: dict[str, int]) -> None:
    msg.timestamp = t_ns / 1e9
    msg.channel = channel
    try:
        bus.send(msg)
    except can.CanError as exc:
        counters["feed_send_errors"] += 1
        if counters["feed_send_errors"] <= 5:
            logger.warning("CAN feed: sending frame 0x%X on %s failed: %s", msg.arbitration_id, channel, exc)
        return
    counters["feed_frames_sent"] += 1


class _BadLines:
    """A feed's :data:`BadLineHandler`: counts ``feed_bad_lines``, keeps the first problem as the feed's ``error``
    and logs the first :data:`_LOG_BAD_LINES`."""

    __slots__ = ("feed",)

    def __init__(self, feed: CanLogFeed | HubFeed) -> None:
        self.feed = feed

    def __call__(self, problem: str) -> None:
        feed = self.feed
        n = feed.counters["feed_bad_lines"] = feed.counters["feed_bad_lines"] + 1
        if feed.error is None:
            feed.error = problem
        if n <= _LOG_BAD_LINES:
            more = " (further bad lines are only counted: feed_bad_lines)" if n == _LOG_BAD_LINES else ""
            logger.warning("CAN feed of %s: line skipped: %s%s", feed.path, problem, more)


def _late(counters: dict[str, int], late_ns: int, late_after_ns: int) -> None:
    if late_ns > late_after_ns:
        counters["feed_late_frames"] += 1
        if late_ns // 1000 > counters["feed_late_max_us"]:
            counters["feed_late_max_us"] = late_ns // 1000


class CanLogFeed:
    """Replays ``path`` onto the ``virtual`` python-can channel ``channel`` (module docstring), in its own thread.

    Open the receiving bus before :meth:`start` (a virtual channel delivers only to buses already on it).
    Counters: ``feed_frames_sent``, ``feed_send_errors``, ``feed_late_frames``, ``feed_late_max_us``,
    ``feed_bad_lines`` (skipped), ``feed_read_errors`` (the log could not be read on: the feed ended there).
    ``error``: the first bad line, or why the feed ended early.
    """

    def __init__(
        self,
        path: str | Path,
        channel: str,
        *,
        offset_ns: int,
        realtime: bool = True,
        clock_ns: Callable[[], int] = time.time_ns,
        late_after_ns: int = 5_000_000,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FeedError(f"CAN log {self.path}: no such file")
        self.channel = channel
        self.offset_ns = offset_ns
        self.realtime = realtime
        self._clock_ns = clock_ns
        self._late_after_ns = late_after_ns
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)

    @property
    def done(self) -> bool:
        """True once the whole log was sent (or the feed was stopped or failed)."""
        return self._done.is_set()

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("CanLogFeed.start called twice")
        self._thread = threading.Thread(target=self._run, name=f"can-feed-{self.channel}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop sending and wait for the thread (at most ``timeout_s``)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            with can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True) as bus:
                self._send_all(bus)
        except Exception as exc:  # a broken log must stop the feed, not the daemon
            self.error = f"{type(exc).__name__}: {exc}"
            self.counters["feed_read_errors"] += 1
            logger.error("CAN feed of %s stopped: %s", self.path, self.error)
        finally:
            self._done.set()
            logger.info("CAN feed of %s done: %s", self.path, self.counters)

    def _send_all(self, bus: can.BusABC) -> None:
        counters = self.counters
        for log_t_ns, msg in iter_log_frames(self.path, on_bad_line=_BadLines(self)):
            if self._stop.is_set():
                return
            if msg.is_error_frame:
                continue
            t_ns = log_t_ns + self.offset_ns
            if self.realtime:
                while (wait_ns := t_ns - self._clock_ns()) > 0:  # never early, however the wait rounds
                    if self._stop.wait(wait_ns / 1e9):
                        return
                _late(counters, self._clock_ns() - t_ns, self._late_after_ns)
            _send(bus, msg, t_ns, self.channel, counters)


def open_log_feed(
    path: str | Path,
    channel: str,
    *,
    epoch_ns: int | None,
    lead_s: float,
    file_t0_ns: int | None,
    realtime: bool,
    clock_ns: Callable[[], int] = time.time_ns,
) -> CanLogFeed:
    """A feed of ``path`` (not started) with the time mapping of :class:`obu.settings.CanFeedSettings`: the log
    time ``file_t0_ns`` (default: the sim run's ``t0_ns``, else the first frame) goes to ``epoch_ns`` (default:
    now + ``lead_s``). Raises :class:`FeedError` naming the file."""
    return CanLogFeed(path, channel, offset_ns=log_offset_ns(path, epoch_ns, lead_s, file_t0_ns, clock_ns),
                      realtime=realtime, clock_ns=clock_ns)


def log_offset_ns(path: str | Path, epoch_ns: int | None, lead_s: float, file_t0_ns: int | None,
                  clock_ns: Callable[[], int]) -> int:
    """What to add to a log time to put it on the common clock (:func:`open_log_feed`'s mapping), ns."""
    if file_t0_ns is None:
        file_t0_ns = sim_run_t0_ns(path)
    if file_t0_ns is None:
        file_t0_ns = first_frame_t_ns(path)
    epoch = epoch_ns if epoch_ns is not None else clock_ns() + round(lead_s * 1e9)
    return epoch - file_t0_ns


# --- one feeder for many OBUs ---------------------------------------------------------------------------------------


class HubFeed:
    """One OBU's log in a :class:`FeedHub` (the :class:`LogFeed` interface; same counters as :class:`CanLogFeed`).

    :meth:`start` opens its sending bus (the receiving one must be open already) and puts its first frame on the
    hub's heap; :meth:`stop` takes it off the hub. Not thread-safe: start, stop and the hub's pump in one thread.
    """

    def __init__(self, hub: FeedHub, path: Path, channel: str, offset_ns: int, realtime: bool) -> None:
        self.hub = hub
        self.path = path
        self.channel = channel
        self.offset_ns = offset_ns
        self.realtime = realtime
        self.error: str | None = None
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._frames: Iterator[tuple[int, can.Message]] | None = None
        self._bus: can.BusABC | None = None
        self._started = False
        self._done = False
        self.unread = 0
        """Frames sent since the receiver last took the count (:meth:`take_unread`)."""

    @property
    def done(self) -> bool:
        """True once the whole log was sent (or the feed was stopped or failed)."""
        return self._done

    def take_unread(self) -> int:
        """The frames sent since the last call (what the receiving OBU has to read), and reset the count."""
        n, self.unread = self.unread, 0
        return n

    def start(self) -> None:
        if self._started:
            raise RuntimeError("HubFeed.start called twice")
        self._started = True
        try:
            self._bus = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
            self._frames = iter_log_frames(self.path, on_bad_line=_BadLines(self))
        except Exception as exc:
            self._fail(exc)
            return
        self.hub._schedule(self)

    def next_frame(self) -> tuple[int, can.Message] | None:
        """The next frame to send (common-clock ns, message), error frames skipped; None at the end or on an error
        (which ends the feed)."""
        frames = self._frames
        if frames is None or self._done:
            return None
        try:
            for log_t_ns, msg in frames:
                if not msg.is_error_frame:
                    return log_t_ns + self.offset_ns, msg
        except Exception as exc:  # a broken log must stop this feed, not the host
            self.counters["feed_read_errors"] += 1
            self._fail(exc)
            return None
        self.stop()
        return None

    def send(self, msg: can.Message, t_ns: int, now_ns: int) -> None:
        if self._bus is None:
            return
        if self.realtime:
            _late(self.counters, now_ns - t_ns, self.hub.late_after_ns)
        _send(self._bus, msg, t_ns, self.channel, self.counters)
        self.unread += 1

    def _fail(self, exc: Exception) -> None:
        self.error = f"{type(exc).__name__}: {exc}"  # why it ended: over a bad line's
        logger.error("CAN feed of %s stopped: %s", self.path, self.error)
        self.stop()

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop sending (idempotent); the hub drops this feed's pending frame."""
        if self._done:
            return
        self._done = True
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        self._frames = None
        logger.info("CAN feed of %s done: %s", self.path, self.counters)


class FeedHub:
    """The replay of many logs from one thread (module docstring): each started :class:`HubFeed`'s next frame on a
    heap keyed by its send time; :meth:`pump` sends every frame due at the clock's now (at most ``max_frames``)."""

    def __init__(self, *, clock_ns: Callable[[], int] = time.time_ns, late_after_ns: int = 5_000_000) -> None:
        self._clock_ns = clock_ns
        self.late_after_ns = late_after_ns
        self.feeds: list[HubFeed] = []
        self.fed: set[HubFeed] = set()
        """The feeds that sent a frame in the last :meth:`pump` (their OBUs have something to read)."""
        self._heap: list[tuple[int, int, int, HubFeed, can.Message]] = []
        """(send at ns: -1 for a fast feed's frame, tie-breaking count, stamp ns, feed, frame)"""
        self._count = itertools.count()

    def open_feed(self, path: str | Path, channel: str, *, epoch_ns: int | None, lead_s: float,
                  file_t0_ns: int | None, realtime: bool, clock_ns: Callable[[], int] = time.time_ns) -> HubFeed:
        """A feed of ``path`` on this hub, not started (the time mapping of :func:`open_log_feed`; the hub's clock
        paces it). Raises :class:`FeedError` naming the file."""
        path = Path(path)
        if not path.is_file():
            raise FeedError(f"CAN log {path}: no such file")
        feed = HubFeed(self, path, channel, log_offset_ns(path, epoch_ns, lead_s, file_t0_ns, clock_ns), realtime)
        self.feeds.append(feed)
        return feed

    def _schedule(self, feed: HubFeed) -> None:
        nxt = feed.next_frame()
        if nxt is not None:
            t_ns, msg = nxt
            heapq.heappush(self._heap, (t_ns if feed.realtime else -1, next(self._count), t_ns, feed, msg))

    @property
    def next_due_ns(self) -> int | None:
        """When the next frame is due (common clock ns; -1: a fast feed's, at once), None when nothing is pending."""
        return self._heap[0][0] if self._heap else None

    @property
    def done(self) -> bool:
        """True when every feed opened so far is done."""
        return all(f.done for f in self.feeds)

    def pump(self, now_ns: int | None = None, max_frames: int = 100_000) -> int:
        """Send every frame due at ``now_ns`` (default: the clock now); returns how many. The feeds are taken in
        the order of their next frame's time, and each sends all its due frames in a row (every feed's frames in
        time order on its own channel)."""
        now = self._clock_ns() if now_ns is None else now_ns
        heap = self._heap
        fed = self.fed = set()
        sent = 0
        while heap and heap[0][0] <= now and sent < max_frames:
            _, _, t_ns, feed, msg = heap[0]
            if feed.done:
                heapq.heappop(heap)
                continue
            fed.add(feed)
            key = t_ns if feed.realtime else -1
            nxt: tuple[int, can.Message] | None = (t_ns, msg)
            while nxt is not None and key <= now and sent < max_frames:
                feed.send(nxt[1], nxt[0], now)
                sent += 1
                nxt = feed.next_frame()
                if nxt is not None:
                    key = nxt[0] if feed.realtime else -1
            if nxt is None:
                heapq.heappop(heap)
            else:
                heapq.heapreplace(heap, (key, next(self._count), nxt[0], feed, nxt[1]))
        return sent

    def close(self) -> None:
        """Stop every feed."""
        for feed in self.feeds:
            feed.stop()
        self._heap.clear()
