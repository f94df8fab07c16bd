"""The RSU daemon (``cvis rsu run``): a detector source -> hygiene -> calibration builder -> Zenoh publishers.

Wiring only: the logic is in :mod:`rsu.hygiene` and :mod:`rsu.calibration` (pure), the inputs in :mod:`rsu.sources`.
One thread runs everything: it polls the source, judges each actuation, publishes calibrations, answers status
queries (taken off the queryable's channel, never inside a zenoh callback) and checks the loops for silence.

On the network, for RSU ``R``:

* one publisher per owned loop on ``cvis/v1/calibration/{section}/{loop}``, declared once, with
  :data:`protocol.keys.CALIBRATION_QOS` (reliable, congestion control BLOCK, express, priority REAL_TIME);
* a liveliness token on ``cvis/v1/alive/rsu/R``;
* a status queryable on ``cvis/v1/status/rsu/R`` answering with a :class:`protocol.status.Heartbeat`: counters
  (``actuations_seen``, ``messages_sent`` (calibrations published), ``rejected_<reason>`` -- ``bad_payload``,
  ``key_mismatch``, ``bad_time`` (a replay's or TraCI's time that maps onto no valid UTC ns time), ``bad_input``
  (other bad file lines), ``calibration`` (an actuation that gives no valid calibration message) and one per
  hygiene rule --, ``merged_chatter``, ``detector_faults``, ``calibrations_held`` (had to wait: no router,
  settling, nobody listening, a publish error; not a burst sent at once) / ``_expired``,
  ``queue_overflow``, ...), flags (``stuck_on``,
  ``silent``, ``chattering`` and per loop ``stuck_on_<loop>``, ``silent_<loop>``, ``chattering_<loop>``;
  ``no_router``, ``settling``, ``holding``,
  ``source_done``, ``id_conflict``) and uptime.

Two RSUs started with one ID would publish every calibration of its loops twice, under one sender: every
``id_check_s`` the daemon asks its own status key whether another session answers (:mod:`cvis.id_conflict`); while
one does, the flag ``id_conflict`` is up and the counter ``id_conflict_replies`` counts, and the start and end of the
conflict are logged as errors / warnings naming the other session's zenoh id. It goes on publishing: which of the
two is the right one, only the operator knows.

Sequence numbers: one counter for every message this RSU sends (calibrations and heartbeats, as the envelope rule
says), starting at the start time in microseconds since the Unix epoch (``time_ns() // 1000``). So ``seq`` keeps
increasing across restarts without a state file, as long as the RSU sends fewer than one message per microsecond
on average and its clock does not step back; a receiver sees a restart as a forward jump of ``seq``.

Delivery across router outages (measured with zenoh 1.10, see the tests): a ``put`` while the client has no
router returns at once and the sample is silently lost; a publisher's matching status turns false as soon as the
router link drops and true again when a subscriber is reachable. So a calibration is published only when its
loop's publisher matches a subscriber and the link is not *settling* (``reconnect_settle_s`` after the router link
came back, for the other clients to reconnect and redeclare their subscriptions); otherwise it is held, in
actuation order, and published as soon as that holds, or dropped once held for ``hold_max_age_s`` (from when the
daemon accepted the actuation; counted ``calibrations_expired``; ``calibrations_unheard`` when the link was up but
nobody listened to that loop). The session's reconnect period is capped at ``reconnect_period_max_s`` (zenoh's
default backoff waits up to 4 s; see :meth:`rsu.settings.RsuSettings.session_settings`).
Calibrations are never lost silently; what the router had in flight when it died is (zenoh does not know either).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import zenoh
from pydantic import ValidationError

from cvis.id_conflict import COUNTER as ID_CONFLICT_COUNTER
from cvis.id_conflict import FLAG as ID_CONFLICT_FLAG
from cvis.id_conflict import IdConflictCheck
from cvis.log_budget import LogBudget
from cvis.net import open_session_retrying
from cvis.pubsub import declare_publisher, is_matching, reply
from protocol.codec import encode
from protocol.detector import LoopActuation
from protocol.ids import MAX_FLAGS
from protocol.keys import CALIBRATION_QOS, alive_key, calibration_key, status_key
from protocol.status import Heartbeat
from protocol.validation import from_validation_error
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from rsu.hygiene import Hygiene, HygieneConfig, Reason
from rsu.settings import RsuSettings
from rsu.sources import DetectorSource, SourceEvent, open_source

__all__ = ["DaemonError", "RsuDaemon", "build_daemon", "owned_loops"]

log = logging.getLogger(__name__)

SOFTWARE_VERSION = "cvis-rsu/0.1"
_Queryable = zenoh.Queryable[zenoh.Handler[zenoh.Query]]


class DaemonError(RuntimeError):
    """The daemon cannot start or run: the message says what (router unreachable, RSU unknown, ...)."""


def owned_loops(index: RoadIndex, rsu_id: str, subset: list[str] | None) -> list[str]:
    """The loops the RSU calibrates: its loops in the database, or the given subset of them."""
    try:
        rsu = index.rsu(rsu_id)
    except LookupError as exc:
        raise DaemonError(f"rsu_id: {exc} in the road database") from None
    if subset is None:
        return list(rsu.loop_ids)
    foreign = [loop for loop in subset if loop not in rsu.loop_ids]
    if foreign:
        raise DaemonError(f"loops: {', '.join(map(repr, foreign))} not loops of RSU {rsu_id!r} "
                          f"(its loops: {', '.join(rsu.loop_ids)})")
    return list(dict.fromkeys(subset))


@dataclass(slots=True)
class _Held:
    actuation: LoopActuation
    held_at_ns: int
    arrived_ns: int
    """Wall clock when it reached the daemon (for the latency counters)."""
    waited: bool = False
    """Counted in ``calibrations_held``: it could not be sent on the turn it was accepted."""


class RsuDaemon:
    """One RSU. :meth:`run` blocks until ``stop`` is set (or a finished replay with ``exit_at_end``)."""

    def __init__(
        self, settings: RsuSettings, index: RoadIndex, loops: list[str], source: DetectorSource,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.settings = settings
        self.rsu_id = settings.rsu_id
        self.index = index
        self.loops = loops
        self.source = source
        self._clock_ns = clock_ns
        self._t0_mono = time.monotonic()
        start_ns = clock_ns()
        h = settings.hygiene
        self.hygiene = Hygiene(HygieneConfig(
            debounce_ns=round(h.debounce_ms * 1e6), stuck_on_ns=round(h.stuck_on_s * 1e9),
            silent_ns=round(h.silent_s * 1e9), silent_abs_ns=None if h.silent_abs_s is None else round(
                h.silent_abs_s * 1e9), max_skew_ns=round(h.max_skew_s * 1e9),
            chatter_fault_count=h.chatter_fault_count, chatter_window_ns=round(h.chatter_window_s * 1e9),
        ), self.rsu_id, loops, start_ns)
        self._seq = start_ns // 1000
        self.counters: dict[str, int] = dict.fromkeys((
            "actuations_seen", "messages_sent", "heartbeats_sent", "calibrations_held", "calibrations_expired",
            "calibrations_unheard", "publish_errors", "rejected_bad_payload", "rejected_key_mismatch",
            "rejected_bad_input", "rejected_bad_time", "rejected_calibration", "router_reconnects", "latency_us_last",
            "latency_us_max",
        ), 0)
        self._ids = IdConflictCheck("rsu", self.rsu_id, settings.id_check_s, status_key("rsu", self.rsu_id))
        self._held: dict[str, deque[_Held]] = {loop: deque() for loop in loops}
        self._log_budget = LogBudget()  # rejected inputs: the first 20 of a kind every 10 min at WARNING
        self._link_up = False
        self._settle_until_ns = 0
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._wake = threading.Event()
        source.wake = self._wake

    # --- helpers -------------------------------------------------------------------------------------------------

    def _next_seq(self) -> int:
        seq = self._seq
        self._seq += 1
        return seq

    def _warn(self, code: str, message: str) -> None:
        level, text = self._log_budget.line(code, message, time.monotonic_ns())
        log.log(level, "%s", text)

    def _count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def heartbeat(self) -> Heartbeat:
        """The status now: counters of the daemon, its hygiene and its source; flags; uptime."""
        counters = {**self.counters, **self.hygiene.counters, **self.source.counters,
                    ID_CONFLICT_COUNTER: self._ids.watch.replies, "id_check_errors": self._ids.errors}
        own: list[str] = []
        if not self._link_up:
            own.append("no_router")
        if self._clock_ns() < self._settle_until_ns:
            own.append("settling")
        if any(self._held.values()):
            own.append("holding")
        if self.source.done:
            own.append("source_done")
        if self._ids.conflict:
            own.append(ID_CONFLICT_FLAG)
        flags = tuple(own) + self.hygiene.flags(MAX_FLAGS - len(own))
        return Heartbeat(
            sender_id=self.rsu_id, seq=self._next_seq(), sent_at_ns=self._clock_ns(), role="rsu",
            uptime_s=time.monotonic() - self._t0_mono, counters=counters, flags=flags,
            software_version=SOFTWARE_VERSION,
        )

    # --- the main loop -------------------------------------------------------------------------------------------

    def run(self, stop: threading.Event, on_ready: Callable[[str], None] | None = None) -> int:
        """Open the session, declare everything, loop until ``stop``; undeclare and close. Returns 0."""
        with self._open_session(stop) as session, ExitStack() as stack:
            if session is None:
                return 0
            for loop_id in self.loops:
                loop = self.index.loop(loop_id)
                key = calibration_key(loop.section_id, loop_id)
                self._publishers[loop_id] = stack.enter_context(declare_publisher(session, key, CALIBRATION_QOS))
            stack.enter_context(session.liveliness().declare_token(alive_key("rsu", self.rsu_id)))
            queryable = stack.enter_context(session.declare_queryable(status_key("rsu", self.rsu_id)))
            stack.callback(self.source.close)
            self.source.start(session, self._clock_ns())
            self._link_up = self._has_link(session)
            if on_ready is not None:
                on_ready(str(session.zid()))
            self._loop(session, queryable, stop)
            held = sum(len(q) for q in self._held.values())
            if held:
                log.warning("stopping with %d calibrations still held (never delivered)", held)
        return 0

    def _open_session(self, stop: threading.Event) -> zenoh.Session | _NoSession:
        try:
            session = open_session_retrying(self.settings.session_settings(), stop,
                                            self.settings.delivery.startup_connect_timeout_s)
        except ConnectionError as exc:
            raise DaemonError(str(exc)) from None
        return _NoSession() if session is None else session

    @staticmethod
    def _has_link(session: zenoh.Session) -> bool:
        info = session.info
        return bool(info.routers_zid()) or bool(info.peers_zid())

    def _loop(self, session: zenoh.Session, queryable: _Queryable, stop: threading.Event) -> None:
        tick_s = self.settings.tick_ms / 1000.0
        next_check_ns = 0
        exit_at_end = self.settings.source.exit_at_end
        while not stop.is_set():
            now = self._clock_ns()
            self._update_link(session, now)
            for event in self.source.poll(now):
                self._handle(event)
            self._flush(self._clock_ns())
            self._serve(queryable)
            self._ids.turn(session, time.monotonic_ns())
            if now >= next_check_ns:
                for change in self.hygiene.check(now):
                    log.warning("%s", change.message)
                next_check_ns = now + 1_000_000_000
            if exit_at_end and self.source.done and not any(self._held.values()):
                log.info("source done and every calibration delivered or expired: stopping")
                return
            wait_s = tick_s
            due = self.source.next_due_ns()
            if due is not None:
                wait_s = min(wait_s, max(0.0, (due - self._clock_ns()) / 1e9))
            if wait_s > 0.0:
                self._wake.wait(wait_s)  # set by a live source's callback when data arrives
            self._wake.clear()

    def _update_link(self, session: zenoh.Session, now_ns: int) -> None:
        up = self._has_link(session)
        if up and not self._link_up:
            self._count("router_reconnects")
            self._settle_until_ns = now_ns + round(self.settings.delivery.reconnect_settle_s * 1e9)
            log.warning("zenoh link back; holding calibrations for %.1f s while the others reconnect",
                        self.settings.delivery.reconnect_settle_s)
        elif not up and self._link_up:
            log.warning("zenoh link lost (no router): holding calibrations up to %.1f s",
                        self.settings.delivery.hold_max_age_s)
        self._link_up = up

    def _serve(self, queryable: _Queryable) -> None:
        while (query := queryable.try_recv()) is not None:
            with query:
                reply(query, status_key("rsu", self.rsu_id), encode(self.heartbeat()))
            self._count("heartbeats_sent")

    def _handle(self, event: SourceEvent) -> None:
        if event.problem is not None:
            code = event.problem.code
            name = f"rejected_{code}" if code in ("bad_payload", "key_mismatch", "bad_time") else "rejected_bad_input"
            self._count(name)
            self._warn(code, str(event.problem))
            return
        act = event.actuation
        if act is None:
            return
        self._count("actuations_seen")
        verdict = self.hygiene.admit(act, event.received_at_ns)
        for change in verdict.faults:
            log.warning("%s", change.message)
        if not verdict.accepted:
            if verdict.reason is Reason.OFF_UPDATE:
                log.debug("%s: %s", event.where, verdict.message)
            else:
                self._warn(verdict.reason.value if verdict.reason else "rejected", f"{event.where}: {verdict.message}")
            return
        held = self._held[act.loop_id]
        now = self._clock_ns()
        held.append(_Held(act, now, event.wall_ns if event.wall_ns is not None else now))

    def _can_send(self, loop_id: str, now_ns: int) -> bool:
        return self._link_up and now_ns >= self._settle_until_ns and is_matching(self._publishers[loop_id])

    def _flush(self, now_ns: int) -> None:
        max_age_ns = round(self.settings.delivery.hold_max_age_s * 1e9)
        for loop_id, held in self._held.items():
            if not held:
                continue
            sendable = self._can_send(loop_id, now_ns)
            if not sendable:
                self._count_waiting(held)
            while held:
                item = held[0]
                if not sendable:
                    if now_ns - item.held_at_ns <= max_age_ns:
                        break
                    held.popleft()
                    name = "calibrations_unheard" if self._link_up else "calibrations_expired"
                    self._count(name)
                    self._warn(name, f"calibration of loop {loop_id!r} for the actuation at "
                               f"{item.actuation.on_time_ns} dropped after {max_age_ns / 1e9:g} s: "
                               + ("no subscriber" if self._link_up else "no router"))
                    continue
                if not self._publish(item):
                    sendable = False  # a publish error: retry next tick, until it expires
                    self._count_waiting(held)
                    continue
                held.popleft()

    def _count_waiting(self, held: deque[_Held]) -> None:
        """Count in ``calibrations_held`` the calibrations of ``held`` that wait for the first time (the newest:
        the ones counted before are a prefix of the queue). A burst sent at once is not held."""
        for item in reversed(held):
            if item.waited:
                break
            item.waited = True
            self._count("calibrations_held")

    def _publish(self, item: _Held) -> bool:
        act = item.actuation
        sent_at = self._clock_ns()
        try:
            msg = build_calibration(self.index, act, sender_id=self.rsu_id, seq=self._seq, sent_at_ns=sent_at)
        except ValueError as exc:
            # CalibrationError: hygiene only lets owned loops through, so the database disagrees; ValidationError:
            # a value no calibration message can carry (the sources validate, so this is a last line of defence).
            # Either way this one actuation is dropped, counted and logged: the daemon goes on with the others.
            reason = from_validation_error("CalibrationMessage", exc) if isinstance(exc, ValidationError) else exc
            self._count("rejected_calibration")
            self._warn("rejected_calibration",
                       f"actuation of loop {act.loop_id!r} at {act.on_time_ns}: no calibration: {reason}")
            return True
        try:
            self._publishers[act.loop_id].put(encode(msg))
        except zenoh.ZError as exc:
            self._count("publish_errors")
            self._warn("publish_error", f"publishing the calibration of loop {act.loop_id!r}: {exc}")
            return False
        self._seq += 1
        self._count("messages_sent")
        latency_us = max(0, (sent_at - item.arrived_ns) // 1000)
        self.counters["latency_us_last"] = latency_us
        self.counters["latency_us_max"] = max(self.counters["latency_us_max"], latency_us)
        return True


class _NoSession:
    """Stands for the session when stopped before the network was joined."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def build_daemon(settings: RsuSettings, clock_ns: Callable[[], int] = time.time_ns) -> RsuDaemon:
    """Load the road database, check the RSU and its loops, open the source (reads files): a daemon ready to run.

    Raises :class:`DaemonError` (RSU or loops not in the database) or :class:`rsu.sources.SourceError`.
    """
    db_path = settings.road_db if settings.road_db is not None else default_db_path()
    index = RoadIndex.build(load_road_db(Path(db_path)))
    loops = owned_loops(index, settings.rsu_id, settings.loops)
    loop_rsu = {loop.id: loop.rsu_id for loop in index.db.loops}
    source = open_source(settings.source, rsu_id=settings.rsu_id, loop_rsu=loop_rsu, owned_loops=loops,
                         queue_size=settings.queue_size)
    return RsuDaemon(settings, index, loops, source, clock_ns=clock_ns)
