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
* :class:`TraciSource` (``traci``) -- a running SUMO, stepped by this client, its induction loops read with
  ``traci.inductionloop.getVehicleData`` after every step; SUMO time 0 is the epoch. A vehicle whose times map
  onto no valid UTC ns time is a problem event (code ``bad_time``) too.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from pydantic import ValidationError

from protocol.codec import decode_loop_actuation
from protocol.detector import LoopActuation
from protocol.envelope import INT64_MAX
from protocol.errors import ProtocolError
from protocol.keys import detector_rsu_selector, parse_detector_key
from protocol.validation import from_validation_error
from rsu.detector_files import (
    DetectorFileError,
    InputProblem,
    SourcedActuation,
    read_actuations_jsonl,
    read_sumo_instant,
)
from rsu.settings import SourceSettings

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


class SourceError(ValueError):
    """A source that cannot start (unreadable file, no SUMO); the message says what and where."""


@dataclass(frozen=True, slots=True)
class SourceEvent:
    """One input: ``actuation`` (or ``problem`` for an input that is not one), received at ``received_at_ns``
    (UTC ns on the RSU clock -- the clock the hygiene rules judge it by), from ``where`` (a key expression,
    ``file:line``, ``traci:<detector>``)."""

    received_at_ns: int
    where: str
    actuation: LoopActuation | None = None
    problem: InputProblem | None = None
    wall_ns: int | None = None
    """The wall clock at arrival when ``received_at_ns`` is a virtual clock (as-fast-as-possible replays)."""


class DetectorSource(ABC):
    """The interface of every detector source."""

    kind: str = ""

    def __init__(self) -> None:
        self.counters: dict[str, int] = {}
        self.wake: threading.Event | None = None
        """Set by the daemon; a live source sets it when data arrives, to wake the main loop at once."""

    def _count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def start(self, session: zenoh.Session | None, now_ns: int) -> None:  # noqa: B027 - optional hook
        """Start (subscribe, connect, fix the epoch) at ``now_ns``."""

    @abstractmethod
    def poll(self, now_ns: int, max_events: int = 1000) -> list[SourceEvent]:
        """The events available or due by ``now_ns``, at most ``max_events``; never blocks."""

    def next_due_ns(self) -> int | None:
        """When the next event is due (UTC ns), if known (replays); None for live feeds."""
        return None

    @property
    def done(self) -> bool:
        """A finite source that has emitted everything."""
        return False

    def close(self) -> None:  # noqa: B027 - optional hook
        """Stop: undeclare, disconnect. Idempotent."""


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


def _checked_actuation(**fields: Any) -> LoopActuation:
    """A :class:`LoopActuation` from computed values, validated; :class:`ProtocolError` (one line naming the field)
    when a value is out of range (a rewritten time before 1970 or beyond int64 ns)."""
    for name in ("on_time_ns", "off_time_ns"):  # named first: sent_at_ns (= on time) would be reported before them
        t = fields.get(name)
        if isinstance(t, int) and not 0 <= t <= INT64_MAX:
            raise ProtocolError("LoopActuation", name, f"{t} is not a UTC ns time (0 to {INT64_MAX})")
    try:
        return LoopActuation.model_validate(fields)
    except ValidationError as exc:
        raise from_validation_error("LoopActuation", exc) from None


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
        return _checked_actuation(**{**act.model_dump(), "on_time_ns": on, "off_time_ns": off, "occupancy_s": occ,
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


# --- TraCI -----------------------------------------------------------------------------------------------------


def import_traci() -> Any:
    """The ``traci`` module: installed, or the one eclipse-sumo ships under ``SUMO_HOME/tools``."""
    try:
        import traci
    except ImportError:
        try:
            import sumo
        except ImportError:
            raise SourceError("source kind 'traci' needs SUMO: install the eclipse-sumo extra") from None
        tools = str(Path(sumo.SUMO_HOME) / "tools")
        if tools not in sys.path:
            sys.path.append(tools)
        try:
            import traci
        except ImportError as exc:
            raise SourceError(f"no traci module under {tools}: {exc}") from None
    return traci


class TraciSource(DetectorSource):
    """Induction loops of a running SUMO (``sumo --remote-port``): this client steps the simulation, in real time
    (step k due at ``epoch + k * step``) or as fast as possible, and reads ``getVehicleData`` of each detector
    that maps to one of its loops (:func:`road_db.formats.sumo_xml.sumo_id`). The step length is SUMO's own
    (``simulation.getDeltaT``); step k (sim time ``begin + k * step``) is due at ``epoch + begin + k * step``. Each
    vehicle entering a detector is one actuation: ``on_time_ns = epoch_ns + entry_time - step`` (SUMO reports the
    entry one step late), reported after the step in which it entered (latency <= one step); when its exit becomes
    known, the same actuation again with its off time (an off update, see :mod:`rsu.hygiene`)."""

    kind = "traci"

    def __init__(
        self, host: str, port: int, loop_ids: Sequence[str], *, rsu_id: str,
        realtime: bool = True, epoch_ns: int | None = None, lead_ns: int = 1_000_000_000, speed_trap: bool = False,
    ) -> None:
        super().__init__()
        from road_db.formats.sumo_xml import sumo_id

        self.host, self.port, self.rsu_id = host, port, rsu_id
        self._detectors = {sumo_id(loop_id): loop_id for loop_id in loop_ids}
        self.step_ns = 0
        self.begin_ns = 0
        self.realtime = realtime
        self.epoch_ns = epoch_ns
        self.lead_ns = lead_ns
        self.speed_trap = speed_trap
        self._conn: Any = None
        self._steps = 0
        self._seen: dict[tuple[str, str, float], str] = {}
        """(detector, vehicle, entry time) -> "on" (reported, exit unknown) or "off" (off time reported too)."""
        self._done = False
        self._seq = 0

    def start(self, session: zenoh.Session | None, now_ns: int) -> None:
        traci = import_traci()
        try:
            self._conn = traci.connect(port=self.port, host=self.host, numRetries=50, label=f"rsu-{id(self)}")
        except Exception as exc:  # traci raises FatalTraCIError / OSError
            raise SourceError(f"cannot connect to SUMO at {self.host}:{self.port}: {exc}") from None
        known = set(self._conn.inductionloop.getIDList())
        missing = sorted(set(self._detectors) - known)
        if missing:
            log.warning("SUMO has no induction loop %s of this RSU", ", ".join(missing))
        self._detectors = {d: loop for d, loop in self._detectors.items() if d in known}
        self.step_ns = round(float(self._conn.simulation.getDeltaT()) * 1e9)
        self.begin_ns = round(float(self._conn.simulation.getTime()) * 1e9)
        if self.epoch_ns is None:
            self.epoch_ns = now_ns + self.lead_ns if self.realtime else now_ns

    def next_due_ns(self) -> int | None:
        if self._done or self.epoch_ns is None:
            return None
        return self.epoch_ns + self.begin_ns + (self._steps + 1) * self.step_ns if self.realtime else 0

    @property
    def done(self) -> bool:
        return self._done

    def poll(self, now_ns: int, max_events: int = 1000) -> list[SourceEvent]:
        out: list[SourceEvent] = []
        due = self.next_due_ns()
        while not self._done and due is not None and due <= now_ns and len(out) < max_events:
            out.extend(self._step(now_ns))
            due = self.next_due_ns()
            if not self.realtime:
                break
        return out

    def _step(self, now_ns: int) -> list[SourceEvent]:
        conn = self._conn
        try:
            if conn.simulation.getMinExpectedNumber() <= 0:
                self._done = True
                return []
            conn.simulationStep()
            self._steps += 1
            data = {d: conn.inductionloop.getVehicleData(d) for d in self._detectors}
        except Exception as exc:  # SUMO went away: the source ends, the daemon keeps running
            log.warning("TraCI: SUMO connection lost: %s", exc)
            self._count("source_errors")
            self._done = True
            return []
        assert self.epoch_ns is not None
        out: list[SourceEvent] = []
        for det, vehicles in data.items():
            for veh_id, length_m, entry_s, exit_s, _vtype in vehicles:
                if entry_s < 0:
                    continue
                key = (det, veh_id, entry_s)
                state = self._seen.get(key)
                if state is None or (state == "on" and exit_s >= entry_s):
                    event = self._event(det, length_m, entry_s, exit_s, now_ns)
                    out.append(event)
                    # a vehicle that cannot be an actuation is one problem (not again with its off update)
                    self._seen[key] = "off" if exit_s >= entry_s or event.problem is not None else "on"
        if len(self._seen) > 100_000:
            self._seen = {k: v for k, v in self._seen.items() if v == "on"}  # bounded memory
        return out

    def _event(self, det: str, length_m: float, entry_s: float, exit_s: float, now_ns: int) -> SourceEvent:
        """One actuation (or, with the exit now known, its off update: same on time, with the off time)."""
        assert self.epoch_ns is not None
        # SUMO 1.28 reports entry and exit times one step after the front bumper's crossing (measured against
        # its FCD and instantInductionLoop output): take the step off.
        on = self.epoch_ns + round(entry_s * 1e9) - self.step_ns
        off = max(on, self.epoch_ns + round(exit_s * 1e9) - self.step_ns) if exit_s >= entry_s else None
        where = f"traci:{det}"
        try:
            act = _checked_actuation(
                sender_id=f"traci-{self.rsu_id}"[:64], seq=self._seq, sent_at_ns=on, rsu_id=self.rsu_id,
                loop_id=self._detectors[det], on_time_ns=on, off_time_ns=off,
                occupancy_s=None if off is None else (off - on) / 1e9,
                vehicle_length_m=length_m if self.speed_trap and 0.0 < length_m <= 50.0 else None,
            )
        except ProtocolError as exc:
            return SourceEvent(now_ns, where, problem=InputProblem(where, "bad_time", (
                f"vehicle entering at SUMO time {entry_s:g} s, on the epoch {self.epoch_ns}: {exc}")))
        self._seq += 1
        return SourceEvent(now_ns if self.realtime else on, where, actuation=act,
                           wall_ns=None if self.realtime else now_ns)

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception as exc:
                log.debug("TraCI close: %s", exc)
            self._conn = None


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
