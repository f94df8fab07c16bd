"""The OBU daemon's inbox: what other threads hand to its main loop (wiring only, no logic).

* python-can's Notifier thread (or, with ``poll_can``, the main loop itself while it polls the bus) puts each
  decoded :class:`obu.sample.MotionSample`;
* zenoh's threads run :meth:`Inbox.on_calibration`, which only stamps the arrival time (``clock_ns``), decodes the
  payload and puts a :class:`QueuedCalibration` -- or a :class:`BadInput` naming what was wrong -- never calling
  zenoh, never blocking, never raising.

The queue is bounded (``maxsize``): a full queue drops the item and counts it (:attr:`Inbox.overflow`).
:attr:`Inbox.rx_latencies_ns` keeps, for the newest ``latency_memory`` calibrations taken, arrival minus actuation
time (what a load test reports as delivery to the OBUs; the two clocks are assumed one).
:meth:`Inbox.drain` (main thread only) returns what waits, the polled samples first.
"""

from __future__ import annotations

import queue
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from obu.sample import MotionSample
from protocol.calibration import CalibrationMessage
from protocol.codec import decode_calibration
from protocol.errors import ProtocolError
from protocol.keys import parse_calibration_key

__all__ = ["BadInput", "Inbox", "InboxItem", "QueuedCalibration"]


@dataclass(frozen=True, slots=True)
class QueuedCalibration:
    """A decoded calibration message and its arrival time (UTC ns, the daemon's clock)."""

    msg: CalibrationMessage
    received_at_ns: int


@dataclass(frozen=True, slots=True)
class BadInput:
    """A payload that could not be taken: ``code`` (``bad_payload`` or ``key_mismatch``), its key, why."""

    code: str
    key: str
    reason: str


InboxItem = MotionSample | QueuedCalibration | BadInput


class Inbox:
    """A bounded queue of :data:`InboxItem` s between the callback threads and the main loop (module docstring)."""

    def __init__(self, maxsize: int, clock_ns: Callable[[], int], max_batch: int = 10_000,
                 latency_memory: int = 4096) -> None:
        self._queue: queue.Queue[InboxItem] = queue.Queue(maxsize=maxsize)
        self._rx_latencies: deque[int] = deque(maxlen=latency_memory)
        self._clock_ns = clock_ns
        self._max_batch = max_batch
        self._overflow_lock = threading.Lock()
        self._overflow = 0
        self._polled: list[InboxItem] | None = None
        self.high_water = 0
        """The most items that waited at once (queued plus polled), at the start of a :meth:`drain`."""

    # -- producers (any thread) ----------------------------------------------------------------------------------
    def put(self, item: InboxItem) -> None:
        """Queue ``item`` (dropped and counted when the queue is full)."""
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._overflow_lock:
                self._overflow += 1

    def put_sample(self, sample: MotionSample) -> None:
        """A CAN sample: kept aside while the main loop polls the bus (:meth:`begin_poll`), else queued."""
        if self._polled is not None:
            self._polled.append(sample)
            return
        self.put(sample)

    def on_calibration(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: stamp, decode, check the key, queue; nothing else (never raises)."""
        received = self._clock_ns()
        key = "?"
        try:
            key = str(sample.key_expr)
            msg = decode_calibration(sample.payload.to_bytes())
            where = parse_calibration_key(key)
        except ProtocolError as exc:
            self.put(BadInput("bad_payload", key, str(exc)))
            return
        except Exception as exc:  # a callback must not raise into zenoh
            self.put(BadInput("bad_payload", key, f"{type(exc).__name__}: {exc}"))
            return
        if (where.section_id, where.loop_id) != (msg.section_id, msg.loop_id):
            self.put(BadInput("key_mismatch", key, f"message of loop {msg.loop_id!r} on section {msg.section_id!r}"))
            return
        self._rx_latencies.append(received - msg.actuate_time_ns)  # deque.append: safe from any thread
        self.put(QueuedCalibration(msg, received))

    # -- the main loop -------------------------------------------------------------------------------------------
    def begin_poll(self) -> None:
        """The main loop is about to poll the bus: its samples go aside until :meth:`drain`."""
        self._polled = []

    def drain(self, timeout_s: float) -> list[InboxItem]:
        """The polled samples, then what is queued (at most ``max_batch`` in all); waits up to ``timeout_s`` for a
        first item when nothing was polled."""
        polled, self._polled = self._polled or [], None
        q = self._queue
        depth = len(q.queue)  # no lock: a deque's length is read atomically (an item put meanwhile waits a turn)
        if not depth and timeout_s <= 0:  # the usual turn of a polling host: no exception, no lock
            self.high_water = max(self.high_water, len(polled))
            return polled
        waiting = depth + len(polled)  # the depth, not the batch (which max_batch caps)
        try:
            first = q.get(timeout=timeout_s) if timeout_s > 0 and not polled else q.get_nowait()
        except queue.Empty:
            return polled
        items = [*polled, first]
        get = q.get_nowait
        try:
            while len(items) < self._max_batch:
                items.append(get())
        except queue.Empty:
            pass
        self.high_water = max(self.high_water, waiting, len(items))
        return items

    def empty(self) -> bool:
        """Nothing queued (polled samples not counted)."""
        return self._queue.empty()

    @property
    def rx_latencies_ns(self) -> list[int]:
        """Arrival minus actuation time of the newest calibrations taken (ns; oldest first)."""
        return list(self._rx_latencies)

    @property
    def overflow(self) -> int:
        """Items dropped because the queue was full."""
        with self._overflow_lock:
            return self._overflow
