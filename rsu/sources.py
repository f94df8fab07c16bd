"""Detector sources of the RSU daemon: one interface, one class per kind, chosen by name (:func:`open_source`).

Every source is polled by the daemon's main loop with its clock (``poll(now_ns)``, UTC ns) and returns
:class:`SourceEvent` values: an actuation, or a problem (a bad payload, a bad file line) to count and log. No source
blocks: the daemon sleeps, at most until :meth:`DetectorSource.next_due_ns`.

* :class:`ZenohFeedSource` (``zenoh``) -- ``LoopActuation`` on ``cvis/v1/detector/{rsu}/*``. The zenoh callback only
  copies the key, the payload bytes and the receive time into a bounded queue (it never calls zenoh or blocks);
  a full queue counts ``queue_overflow`` for each sample it had to drop. Decoding happens in :meth:`poll`.
* :class:`ReplaySource` (``jsonl``, ``sumo-instant``, ``sim``) -- a file's actuations in time order. Real time:
  an actuation of file time ``t`` is due at ``epoch_ns + (t - file_t0_ns) / speed`` and its on/off times are
  rewritten onto that clock (occupancy scaled with them). As fast as possible: all due at once, times unchanged
  unless ``epoch_ns`` is given; the clock of an event is then its own on time (a virtual clock: the time-skew rule
  of :mod:`rsu.hygiene` does not apply to old files). Actuations of other RSUs in the file are skipped (counted). An
  actuation whose rewritten times are not valid (before 1970 or beyond int64 ns, e.g. ``epoch_ns`` 0 with a
  ``file_t0_ns`` after it) is a problem event (code ``bad_time``), not an actuation.
* :class:`TraciSource` (``traci``, :mod:`rsu.source_traci`) -- a running SUMO, stepped by this client, its induction
  loops read with ``traci.inductionloop.getVehicleData`` after every step; SUMO time 0 is the epoch. A vehicle whose
  times map onto no valid UTC ns time is a problem event (code ``bad_time``) too.

The interface and its event are in :mod:`rsu.source_base`.
"""

from __future__ import annotations

import json
import logging
import queue
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import zenoh

from protocol.codec import decode_loop_actuation
from protocol.detector import LoopActuation
from protocol.envelope import INT64_MAX
from protocol.errors import ProtocolError
from protocol.keys import detector_rsu_selector, parse_detector_key
from rsu.detector_files import (
    DetectorFileError,
    InputProblem,
    SourcedActuation,
    read_actuations_jsonl,
    read_sumo_instant,
)
from rsu.settings import SourceSettings
from rsu.source_base import DetectorSource, SourceError, SourceEvent, checked_actuation
from rsu.source_traci import TraciSource

__all__ = [
    "DetectorSource",
    "ReplaySource",
    "SourceError",
    "SourceEvent",
    "TraciSource",
    "ZenohFeedSource",
    "open_source",
    "sim_run_t0_ns",
]

log = logging.getLogger(__name__)

# --- zenoh feed ------------------------------------------------------------------------------------------------


class ZenohFeedSource(DetectorSource):
    """Live ``LoopActuation`` messages of one RSU's detectors over Zenoh (see the module docstring)."""

    kind = "zenoh"

    def __init__(self, rsu_id: str, queue_size: int = 100_000, clock_ns: Callable[[], int] = time.time_ns) -> None:
        super().__init__()
        self.rsu_id = rsu_id
        self.selector = detector_rsu_selector(rsu_id)
        self._queue: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize=queue_size)
        self._clock_ns = clock_ns
        self._overflow = 0
        self._subscriber: zenoh.Subscriber[None] | None = None
        self._stack = ExitStack()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Inside a zenoh callback: copy out and return; no zenoh calls, no blocking.
        try:
            self._queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), self._clock_ns()))
        except queue.Full:
            self._overflow += 1
        if self.wake is not None:
            self.wake.set()

    def start(self, session: zenoh.Session | None, now_ns: int) -> None:
        if session is None:
            raise SourceError("the zenoh detector source needs a zenoh session")
        self._subscriber = self._stack.enter_context(session.declare_subscriber(self.selector, self._on_sample))

    def poll(self, now_ns: int, max_events: int = 1000) -> list[SourceEvent]:
        if self._overflow:
            self.counters["queue_overflow"] = self._overflow
        out: list[SourceEvent] = []
        while len(out) < max_events:
            try:
                key, payload, t_ns = self._queue.get_nowait()
            except queue.Empty:
                break
            out.append(self._decode(key, payload, t_ns))
        return out

    def _decode(self, key: str, payload: bytes, t_ns: int) -> SourceEvent:
        try:
            rsu_id, loop_id = parse_detector_key(key)
            act = decode_loop_actuation(payload)
        except ProtocolError as exc:
            return SourceEvent(t_ns, key, problem=InputProblem(key, "bad_payload", str(exc)))
        if (act.rsu_id, act.loop_id) != (rsu_id, loop_id):
            return SourceEvent(t_ns, key, problem=InputProblem(key, "key_mismatch", (
                f"payload names RSU {act.rsu_id!r} loop {act.loop_id!r}, the key {rsu_id!r} {loop_id!r}")))
        return SourceEvent(t_ns, key, actuation=act)

    def close(self) -> None:
        self._stack.close()
        self._subscriber = None


# --- file replays ----------------------------------------------------------------------------------------------


def _scaled(t_ns: int, t0_ns: int, epoch_ns: int, speed: float) -> int:
    return epoch_ns + round((t_ns - t0_ns) / speed)


class ReplaySource(DetectorSource):
    """A file's actuations (already read), emitted in on-time order, in real time or as fast as possible.

    ``epoch_ns`` None and ``realtime``: the epoch is fixed at :meth:`start` as ``now_ns + lead_ns``.
    ``file_t0_ns`` None: the first actuation's on time.
    """

    def __init__(
        self,
        kind: str,
        items: Sequence[SourcedActuation],
        problems: Sequence[InputProblem] = (),
        *,
        rsu_id: str,
        realtime: bool = True,
        speed: float = 1.0,
        epoch_ns: int | None = None,
        lead_ns: int = 1_000_000_000,
        file_t0_ns: int | None = None,
    ) -> None:
        super().__init__()
        if not speed > 0.0:
            raise ValueError(f"replay speed must be > 0, got {speed}")
        self.kind = kind
        mine = [i for i in items if i.actuation.rsu_id == rsu_id]
        self.counters["source_other_rsu"] = len(items) - len(mine)
        self.counters["source_actuations"] = len(mine)
        self._items = sorted(mine, key=lambda i: (i.actuation.on_time_ns, i.actuation.loop_id))
        self._problems = list(problems)
        self.realtime = realtime
        self.speed = speed
        self.epoch_ns = epoch_ns
        self.lead_ns = lead_ns
        self.file_t0_ns = file_t0_ns if file_t0_ns is not None else (
            self._items[0].actuation.on_time_ns if self._items else 0)
        self._next = 0
        self._started = False

    def start(self, session: zenoh.Session | None, now_ns: int) -> None:
        if self.epoch_ns is None and self.realtime:
            self.epoch_ns = now_ns + self.lead_ns
        self._started = True
        other = self.counters["source_other_rsu"]
        if not self._items:  # a wrong file or --rsu-id: say so, instead of running on with nothing to send
            log.warning("%s source: no actuation for this RSU%s", self.kind,
                        f" (all {other} are other RSUs')" if other else " (the source is empty)")
        elif other:
            log.info("%s source: %d actuations for this RSU, %d of other RSUs skipped", self.kind,
                     len(self._items), other)

    def _mapped(self, act: LoopActuation) -> LoopActuation:
        """``act`` with its times rewritten onto the epoch; :class:`ProtocolError` when they are not valid."""
        if self.epoch_ns is None:
            return act
        e, t0, k = self.epoch_ns, self.file_t0_ns, self.speed
        on = _scaled(act.on_time_ns, t0, e, k)
        off = None if act.off_time_ns is None else max(on, _scaled(act.off_time_ns, t0, e, k))
        if off is not None:
            occ: float | None = (off - on) / 1e9
        else:
            occ = None if act.occupancy_s is None else act.occupancy_s / k
        return checked_actuation(**{**act.model_dump(), "on_time_ns": on, "off_time_ns": off, "occupancy_s": occ,
                                    "sent_at_ns": on})

    def due_ns(self, index: int) -> int:
        """When item ``index`` is due (UTC ns); its mapped on time in real time, else 0 (at once)."""
        if not self.realtime:
            return 0
        return self._mapped_on(self._items[index].actuation)

    def _mapped_on(self, act: LoopActuation) -> int:
        return act.on_time_ns if self.epoch_ns is None else _scaled(act.on_time_ns, self.file_t0_ns,
                                                                   self.epoch_ns, self.speed)

    def next_due_ns(self) -> int | None:
        return self.due_ns(self._next) if self._next < len(self._items) else None

    @property
    def done(self) -> bool:
        return self._started and not self._problems and self._next >= len(self._items)

    def poll(self, now_ns: int, max_events: int = 1000) -> list[SourceEvent]:
        if not self._started:
            raise RuntimeError("ReplaySource.poll before start")
        out = [SourceEvent(now_ns, p.where, problem=p) for p in self._problems[:max_events]]
        del self._problems[: len(out)]
        while len(out) < max_events and self._next < len(self._items):
            if self.realtime and self.due_ns(self._next) > now_ns:
                break
            item = self._items[self._next]
            self._next += 1
            try:
                act = self._mapped(item.actuation)
            except ProtocolError as exc:
                out.append(SourceEvent(now_ns, item.where, problem=InputProblem(item.where, "bad_time", (
                    f"on the epoch {self.epoch_ns} (file time {self.file_t0_ns}, speed {self.speed:g}): {exc}"))))
                continue
            if self.realtime:
                out.append(SourceEvent(now_ns, item.where, actuation=act))
            else:
                out.append(SourceEvent(act.on_time_ns, item.where, actuation=act, wall_ns=now_ns))
        return out


def sim_run_t0_ns(run_dir: Path) -> int:
    """The world start time of a sim run (``summary.json``'s ``t0_ns``), else the sim's default start."""
    summary = run_dir / "summary.json"
    if summary.exists():
        try:
            data = json.loads(summary.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as exc:  # ValueError: JSONDecodeError, UnicodeDecodeError
            raise SourceError(f"{summary}: cannot read t0_ns: {exc}") from None
        if not isinstance(data, dict):
            raise SourceError(f"{summary}: not a sim run summary (a JSON object with t0_ns), "
                              f"got a JSON {type(data).__name__}")
        t0 = data.get("t0_ns")
        if isinstance(t0, bool) or not isinstance(t0, int) or not 0 <= t0 <= INT64_MAX:
            raise SourceError(f"{summary}: t0_ns must be an integer in [0, {INT64_MAX}] (UTC ns), got {t0!r}")
        return t0
    from sim.world import DEFAULT_T0_NS

    log.warning("%s not found: taking the sim's default start %d as the run's time 0", summary, DEFAULT_T0_NS)
    return int(DEFAULT_T0_NS)


# --- choosing a source -----------------------------------------------------------------------------------------


def open_source(
    settings: SourceSettings, *, rsu_id: str, loop_rsu: Mapping[str, str], owned_loops: Sequence[str],
    queue_size: int = 100_000,
) -> DetectorSource:
    """The source ``settings`` describe (files are read here). ``loop_rsu`` maps every loop of the road database to
    its RSU (for SUMO detector files). Raises :class:`SourceError` for a file that cannot be read."""
    lead_ns = round(settings.lead_s * 1e9)
    common: dict[str, Any] = {"rsu_id": rsu_id, "realtime": settings.realtime, "speed": settings.speed,
                              "epoch_ns": settings.epoch_ns, "lead_ns": lead_ns}
    path = settings.path
    try:
        if settings.kind == "zenoh":
            return ZenohFeedSource(rsu_id, queue_size=queue_size)
        if settings.kind == "jsonl" and path is not None:
            items, problems = read_actuations_jsonl(path)
            return ReplaySource("jsonl", items, problems, file_t0_ns=settings.file_t0_ns, **common)
        if settings.kind == "sumo-instant" and path is not None:
            items, problems = read_sumo_instant(path, loop_rsu, epoch_ns=0, speed_trap=settings.speed_trap)
            t0 = settings.file_t0_ns if settings.file_t0_ns is not None else 0
            return ReplaySource("sumo-instant", items, problems, file_t0_ns=t0, **common)
        if settings.kind == "sim" and path is not None:
            if not path.is_dir():
                raise SourceError(f"{path}: not a sim run directory")
            t0 = settings.file_t0_ns if settings.file_t0_ns is not None else sim_run_t0_ns(path)
            items, problems = read_actuations_jsonl(path / settings.sim_actuations_file)
            return ReplaySource("sim", items, problems, file_t0_ns=t0, **common)
        if settings.kind == "traci" and settings.traci_port is not None:
            return TraciSource(settings.traci_host, settings.traci_port, owned_loops, rsu_id=rsu_id,
                               realtime=settings.realtime, epoch_ns=settings.epoch_ns,
                               lead_ns=lead_ns, speed_trap=settings.speed_trap)
    except DetectorFileError as exc:
        raise SourceError(str(exc)) from None
    raise SourceError(f"source kind {settings.kind!r}: missing path or port")  # settings validation prevents it
