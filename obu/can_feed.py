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

Reading: :mod:`obu.can.log_frames` (candump ``.log`` exactly to the nanosecond, other formats through python-can).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Protocol

import can

from obu.can.log_frames import FeedError, first_frame_t_ns, iter_log_frames, sim_run_t0_ns  # re-exported

__all__ = ["CanLogFeed", "FeedError", "FeedHub", "FeedOpener", "HubFeed", "LogFeed", "first_frame_t_ns",
           "iter_log_frames", "log_offset_ns", "open_log_feed", "sim_run_t0_ns"]

logger = logging.getLogger(__name__)

_COUNTERS = ("feed_frames_sent", "feed_send_errors", "feed_late_frames", "feed_late_max_us", "feed_bad_lines",
             "feed_read_errors")
_LOG_BAD_LINES = 5
"""Bad lines logged (warning) per feed; the others are only counted."""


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
