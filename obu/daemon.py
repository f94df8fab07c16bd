"""The OBU daemon (``cvis obu run``): CAN bus + calibration messages -> :class:`obu.tracker.Tracker` -> Zenoh.

Wiring only: the logic is the tracker (pure), :mod:`obu.subscriptions` (pure) and :mod:`obu.state_file`; the
daemon's parts are its inbox (:mod:`obu.daemon_inbox`), calibration subscriptions (:mod:`obu.daemon_subscriptions`)
and report outbox (:mod:`obu.report_outbox`). :class:`ObuDaemon` is one vehicle; it is given an open zenoh session,
so a process can host several (load tests).

Threads
-------
* python-can's ``Notifier`` thread runs :class:`obu.can.listener.SampleListener` (decode, never stops on a bad
  frame), whose callback puts each :class:`obu.sample.MotionSample` in the daemon's inbox (with ``poll_can`` there is
  no Notifier: :meth:`ObuDaemon.step` reads the bus itself, for a host stepping many OBUs in one thread);
* zenoh's threads run the calibration subscribers' callbacks, which only decode the payload, stamp its arrival
  time and put it (or a "bad payload" note) on the same queue -- they never call zenoh or block;
* the replay feed (:mod:`obu.can_feed`), when the CAN source is a log (``feed_opener``: a load-test host passes
  its :class:`obu.can_feed.FeedHub`'s, which sends every hosted OBU's frames from the host's thread) -- or no feed
  at all with ``can.replay_via = "bus"``: the bus is then the log itself (:class:`obu.can.replay_bus.ReplayBus`);
* the main loop (:meth:`ObuDaemon.run`, or :meth:`ObuDaemon.step` driven by a host), the only thread touching the
  tracker: it drains the queue, feeds samples and calibrations in time order, publishes reports, answers the
  queryables (taken off their channels, never inside a callback) and moves the subscriptions.

Time
----
One clock: CAN frame times (the bus receive time; for a replay the log time shifted onto the common epoch) and the
calibrations' actuation times (the RSUs' clock) are UTC ns, assumed synchronised. A calibration's arrival time is
the daemon's clock (``clock_ns``) in the zenoh callback. Samples and calibrations are fed in time order (sample
time, arrival time; a sample first on a tie): a calibration that arrives before the CAN samples of its arrival time
(CAN read late: a busy host) waits for them, at most ``_MAX_CAL_WAIT_NS`` (2 s, daemon clock) or until CAN is silent
for ``can_silence_s`` (before the first sample it is not held). Reports are made on the grid of multiples of
``1 / report_rate_hz`` on the CAN time base: when a sample later than the next grid time arrives, the report for
that grid time is made (after every input before it) and published, so report times are CAN sample times. When no
sample came for ``can_silence_s`` (monotonic clock), reports go on from the clock, at the grid time now (the tracker
flags ``can_timeout`` and degrades then loses the status). A CAN time line that steps back (the receive clock set
back by more than the profile's jump limit, :mod:`obu.can.decoder`) restarts the tracker's time line from its pose
(:meth:`obu.tracker.Tracker.restart_time_line`) and the report grid; the calibrations of a batch are split
between the lines by their arrival time (half the jump limit after the new line's first sample), those of the
old line that its samples did not take are dropped (``calibrations_dropped_time_line``).

On the network, for vehicle ``V``
---------------------------------
* ``cvis/v1/position/{section}/V`` -- each PositionReport, one publisher per key declared on first use and kept
  (:data:`protocol.keys.POSITION_QOS`), put at the end of the step that made it (:mod:`obu.report_outbox`); its
  envelope ``seq`` is the daemon's one counter for everything ``V``
  sends (reports and heartbeats), starting at the start time in microseconds (``time_ns() // 1000``) like the RSU's;
* ``cvis/v1/latest/V`` -- queryable answering with the last report's bytes (an error reply before the first);
* ``cvis/v1/alive/obu/V`` -- liveliness token;
* ``cvis/v1/status/obu/V`` -- queryable answering with a :class:`protocol.status.Heartbeat`: counters (``frames``,
  ``samples``, ``calibrations_received`` / ``_accepted`` / ``_rejected`` / ``_ambiguous``, ``reports_published``
  (and the gauge ``last_report_seq``, the seq of the newest report put),
  ``bad_messages`` (bad payloads + key mismatches + messages the tracker found inconsistent with the database),
  ``queue_high_water``, ``queue_overflow``, the decisions by reason ``decision_<decision>_<reason>``, the CAN
  decoder's ``can_*``, the feed's ``feed_*``, the state file's ``state_*``); flags ``status_<status>``,
  ``no_router``, ``can_silent``, ``replay_done``, ``listening_all``, ``can_log_damaged`` (a replayed log's bad lines
  skipped: ``feed_bad_lines``, ``feed_read_errors``), ``can_time_outliers`` (frames far ahead of the time line),
  ``can_time_stepped_back`` (the time line restarted), ``internal_errors`` (the tracker raised -- a defect of ours --
  and was restarted afresh: ``internal_errors``, logged with the traceback; the daemon goes on), ``id_conflict``
  (another daemon answers for ``V``, so two cars' positions interleave under one key: asked every ``id_check_s``
  by :mod:`cvis.id_conflict`, counter ``id_conflict_replies``, logged as an error naming its zenoh session);
* calibration subscriptions ``cvis/v1/calibration/{section}/*`` for the sections of
  :func:`obu.subscriptions.sections_to_subscribe` around the matched section, re-declared (new ones first, so there
  is no gap) when the reported section changes. Before the first matched section: the start hint's section and
  those downstream (:func:`obu.subscriptions.initial_sections`), or, without a hint, every calibration
  (``cvis/v1/calibration/**``, flag ``listening_all``). While a report has no section (off the map) the
  subscriptions stay as they were.

Lifecycle: :meth:`ObuDaemon.run` until ``stop`` is set (the CLI sets it on SIGINT/SIGTERM): then the feed and the
Notifier stop, the bus is shut down, the state file written, everything undeclared; the CLI closes the session.
A router restart is zenoh's business: the client session reconnects (retry period capped at
``reconnect_period_max_s``) and redeclares subscribers, queryables and the token; reports published meanwhile are
lost (the position stream only ever needs the newest).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack

import can
import zenoh

from cvis.id_conflict import COUNTER as ID_CONFLICT_COUNTER
from cvis.id_conflict import IdConflictCheck
from cvis.log_budget import LogBudget
from cvis.net import open_session_retrying
from cvis.pubsub import reply
from obu.association import AcquireMode
from obu.can.decoder import FrameDecoder
from obu.can.listener import SampleListener
from obu.can.source import can_filters_for
from obu.can_feed import FeedOpener, LogFeed, open_log_feed
from obu.daemon_can import DaemonError, open_can
from obu.daemon_inbox import BadInput, Inbox, InboxItem, QueuedCalibration
from obu.daemon_status import gather_counters, heartbeat_flags
from obu.daemon_subscriptions import CalibrationSubscriptions
from obu.profile import VehicleProfile
from obu.report_outbox import ReportOutbox
from obu.sample import FLAG_TIME_STEP, MotionSample
from obu.settings import ObuSettings, apply_start_pose, tracker_config
from obu.state_file import StateKeeper
from obu.tracker import Method, Tracker
from protocol.codec import encode
from protocol.keys import alive_key, latest_key, status_key
from protocol.position import PositionReport
from protocol.status import Heartbeat
from road_db.index import RoadIndex

__all__ = ["DaemonError", "ObuDaemon", "open_session"]

log = logging.getLogger(__name__)

SOFTWARE_VERSION = "cvis-obu/0.1"
_Queryable = zenoh.Queryable[zenoh.Handler[zenoh.Query]]
_LOG_FIRST = 20
_MAX_BATCH = 10_000
_MAX_POLL = 10_000
_MAX_CAL_WAIT_NS = 2_000_000_000


class ObuDaemon:
    """One vehicle's OBU on an open zenoh ``session`` (module docstring).

    :meth:`run` does everything; a host running several OBUs in one thread can instead call :meth:`start`, then
    :meth:`step` repeatedly, then :meth:`close`.
    """

    def __init__(
        self,
        settings: ObuSettings,
        session: zenoh.Session,
        index: RoadIndex,
        profile: VehicleProfile,
        *,
        clock_ns: Callable[[], int] = time.time_ns,
        monotonic_s: Callable[[], float] = time.monotonic,
        feed_opener: FeedOpener = open_log_feed,
        poll_can: bool = False,
    ) -> None:
        """``feed_opener`` makes the replay feed of ``can.log_file``; ``poll_can``: no Notifier thread, :meth:`step`
        reads the bus (at most 10 000 frames a step)."""
        self.settings = settings
        self.vehicle_id = settings.vehicle_id
        self.session = session
        self.index = index
        self.profile = profile
        self._clock_ns = clock_ns
        self._mono = monotonic_s
        self._t0_mono = monotonic_s()
        self._seq = clock_ns() // 1000
        self.counters: dict[str, int] = dict.fromkeys((
            "reports_published", "reports_from_clock", "reports_skipped", "publish_errors", "heartbeats_sent",
            "latest_queries", "bad_payloads", "key_mismatches", "queue_high_water", "queue_overflow",
            "subscription_changes", "router_reconnects", "calibrations_dropped_time_line", "internal_errors",
        ), 0)
        self._log_budget = LogBudget()  # rejected inputs: the first 20 of a kind every 10 min at WARNING
        self._ids = IdConflictCheck("obu", self.vehicle_id, settings.id_check_s, status_key("obu", self.vehicle_id))
        self._inbox = Inbox(settings.queue_size, clock_ns, max_batch=_MAX_BATCH)
        self.state: StateKeeper | None = None
        params = None
        if settings.state.path is not None:
            self.state = StateKeeper(settings.state.path, vehicle_id=self.vehicle_id, profile=profile.name,
                                     min_interval_s=settings.state.min_interval_s)
            params = self.state.load()
        self.tracker = Tracker(index, profile, method=settings.method, vehicle_id=self.vehicle_id,
                               config=tracker_config(settings), params=params)
        apply_start_pose(self.tracker, settings.start, index, clock_ns())  # [start] pose, if any
        self._period_ns = max(round(1e9 / settings.report_rate_hz), 1)
        self._silence_s = settings.can_silence_s
        self._next_report_ns: int | None = None
        self._last_sample_mono = self._t0_mono
        self._next_state_check = 0.0
        self.latest: PositionReport | None = None
        self._latest_bytes: bytes | None = None
        self._outbox = ReportOutbox(session, self.counters, self._warn)
        self._subs = CalibrationSubscriptions(session, index, settings.subscriptions, self._inbox.on_calibration,
                                              self.counters, self.vehicle_id)
        self._link_up = False
        self._stack = ExitStack()
        self._status_q: _Queryable | None = None
        self._latest_q: _Queryable | None = None
        self._decoder = FrameDecoder(profile)
        if settings.can.timestamps == "clock":
            self._listener = SampleListener(self._decoder, self._inbox.put_sample, time_ns=lambda _msg: clock_ns())
        else:
            self._listener = SampleListener(self._decoder, self._inbox.put_sample)
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self.feed: LogFeed | None = None
        self._feed_opener = feed_opener
        self._poll_can = poll_can
        self._held: list[QueuedCalibration] = []
        self._any_sample = False
        self._started = False
        self._closed = False

    # --- lifecycle -----------------------------------------------------------------------------------------------

    def start(self) -> None:
        """Declare the token, queryables and first subscriptions; open the bus; start the Notifier and the feed."""
        if self._started:
            raise RuntimeError("ObuDaemon.start called twice")
        self._started = True
        s = self.session
        st = self._stack
        st.enter_context(s.liveliness().declare_token(alive_key("obu", self.vehicle_id)))
        self._status_q = st.enter_context(s.declare_queryable(status_key("obu", self.vehicle_id)))
        self._latest_q = st.enter_context(s.declare_queryable(latest_key(self.vehicle_id)))
        st.callback(self._undeclare_all)
        self._subs.start(self.settings.start.section_id)
        self._open_can()
        self._link_up = self._has_link()
        log.info("obu %s started: profile %s, method %s, %s", self.vehicle_id, self.profile.name,
                 self.tracker.method.value, ", ".join(self._subs.selectors))
        if self.settings.start.mode is AcquireMode.FIRST and self.settings.start.acquire is None:
            log.warning("obu %s: no start section, lane or pose: it takes the first lone crossing it hears "
                        "(acquire 'first'), which among other equipped vehicles may be another's; give [start] "
                        "section_id / lane_id, a pose, or acquire = \"first\" to say so", self.vehicle_id)

    def _open_can(self) -> None:
        self._bus, self.feed = open_can(self.settings, can_filters_for(self._decoder), self._clock_ns,
                                        self._feed_opener)
        if not self._poll_can:
            self._notifier = can.Notifier(self._bus, [self._listener], timeout=0.1)
        if self.feed is not None:
            self.feed.start()

    def close(self) -> None:
        """Stop the CAN side, write the state file, undeclare everything (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self.feed is not None:
            self.feed.stop()
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
        if self._bus is not None:
            self._bus.shutdown()
        for cal in self._held:  # calibrations still waiting for their samples
            self.tracker.on_calibration(cal.msg, cal.received_at_ns)
        self._held = []
        self._outbox.flush()  # reports a host did not flush yet
        self._save_state(final=True)
        self.tracker.drain_outcomes()
        try:
            self._stack.close()
        except zenoh.ZError as exc:
            log.warning("undeclaring: %s", exc)

    def run(self, stop: threading.Event, on_ready: Callable[[ObuDaemon], None] | None = None) -> int:
        """Start, loop until ``stop`` (or the end of a replay with ``can.exit_at_end``), close. Returns 0."""
        try:
            self.start()
            if on_ready is not None:
                on_ready(self)
            while not stop.is_set():
                if not self.step(0.02):
                    log.info("replay done and processed: stopping")
                    break
        finally:
            self.close()
        return 0

    # --- the main loop -------------------------------------------------------------------------------------------

    def step(self, timeout_s: float, *, poll_bus: bool = True, frames: int | None = None, flush: bool = True) -> bool:
        """One main-loop turn: wait up to ``timeout_s`` for input, process it, publish the reports made, serve
        queries, keep up the subscriptions and the state file. Returns False once a replay with ``exit_at_end`` is
        over. With ``poll_can`` the host may say what waits on the bus: ``poll_bus=False``, nothing (it is not read
        this turn); ``frames``, that many frames (read exactly those, not once more to find it empty).
        ``flush=False``: the reports made wait for :meth:`flush_reports` (a host stepping many OBUs puts all of a
        turn's reports together, which zenoh batches: :mod:`obu.report_outbox`)."""
        if self._poll_can and poll_bus:
            self._poll_bus(_MAX_POLL if frames is None else min(frames, _MAX_POLL), frames is None)
        items = self._inbox.drain(timeout_s)
        if items or self._held:
            self._process(items)
        self._clock_report()
        if flush:
            self._outbox.flush()
        self._serve()
        now = self._mono()
        if now >= self._next_state_check:
            self._next_state_check = now + 1.0
            self._update_link()
            self._save_state(final=False)
            self._ids.turn(self.session, round(now * 1e9))
        feed = self.feed
        if feed is not None and feed.done and self.settings.can.exit_at_end and self._inbox.empty() \
                and now - self._last_sample_mono > self._silence_s:
            self.tracker.flush(self._clock_ns())
            self._log_outcomes()
            self._outbox.flush()
            return False
        return True

    @property
    def calibration_rx_latencies_ns(self) -> list[int]:
        """Arrival minus actuation time of the newest calibrations this OBU heard (ns; :mod:`obu.daemon_inbox`)."""
        return self._inbox.rx_latencies_ns

    def flush_reports(self) -> int:
        """Put the reports made by steps with ``flush=False``; returns how many were put."""
        return self._outbox.flush()

    def _poll_bus(self, limit: int, until_empty: bool) -> None:
        """``poll_can``: hand up to ``limit`` frames waiting on the bus to the listener (which never raises); with
        ``until_empty`` one more read may find the bus empty."""
        bus = self._bus
        if bus is None:
            return
        on_message = self._listener.on_message_received
        self._inbox.begin_poll()
        try:
            for _ in range(limit):
                msg = bus.recv(0.0)
                if msg is None:
                    return
                on_message(msg)
            if until_empty and (msg := bus.recv(0.0)) is not None:  # more than the limit waited: one more now
                on_message(msg)
        except (can.CanError, OSError, ValueError) as exc:
            self._listener.record_bus_error(exc)  # the main loop paces itself: no pause

    def _process(self, items: list[InboxItem]) -> None:
        samples: list[MotionSample] = []
        cals, self._held = self._held, []
        for item in items:
            if isinstance(item, MotionSample):
                samples.append(item)
            elif isinstance(item, QueuedCalibration):
                cals.append(item)
            else:
                self._bad(item)
        cals.sort(key=lambda c: c.received_at_ns)
        start = 0
        for j in [j for j, s in enumerate(samples) if s.flags & FLAG_TIME_STEP]:  # the clock was set back
            # the step is at least the decoder's jump limit: calibrations received more than half of it after the
            # new line's first sample are the old line's, fed with its samples (those left over are dropped)
            split_ns = samples[j].t_ns + self._decoder.jump_limit_ns // 2
            left = self._feed(samples[start:j], [c for c in cals if c.received_at_ns > split_ns])
            cals = [c for c in cals if c.received_at_ns <= split_ns]
            self.counters["calibrations_dropped_time_line"] += len(left)
            self._restart_time_line(samples[j].t_ns)
            start = j
        left = self._feed(samples[start:], cals)
        if samples:
            self._last_sample_mono = self._mono()
            self._any_sample = True
        if left:  # arrived after the last sample: wait for the samples of their time, within bounds
            hold_after = self._clock_ns() - _MAX_CAL_WAIT_NS
            silent = self._mono() - self._last_sample_mono >= self._silence_s
            for cal in left:
                if self._any_sample and not silent and cal.received_at_ns > hold_after \
                        and len(self._held) < _MAX_BATCH:
                    self._held.append(cal)
                else:
                    try:
                        self.tracker.on_calibration(cal.msg, cal.received_at_ns)
                    except Exception as exc:  # a defect of ours, never the daemon's end
                        self._internal_error(exc)
        self._log_outcomes()

    def _feed(self, samples: list[MotionSample], cals: list[QueuedCalibration]) -> list[QueuedCalibration]:
        """Feed ``samples`` (one time line) to the tracker, each after the calibrations received before it (``cals``
        in arrival order), and the reports due; returns the calibrations received after the last sample."""
        ci = 0
        for sample in samples:
            try:
                while ci < len(cals) and cals[ci].received_at_ns < sample.t_ns:
                    ci += 1
                    self.tracker.on_calibration(cals[ci - 1].msg, cals[ci - 1].received_at_ns)
                self._report_until(sample.t_ns)
                self.tracker.on_sample(sample)
            except Exception as exc:  # a defect of ours, never the daemon's end
                self._internal_error(exc)
        return cals[ci:]

    def _internal_error(self, exc: Exception) -> None:
        """The tracker raised (a defect: inputs are checked before they get there). Its state may be half updated,
        so it starts afresh (learned parameters kept if they can be read; acquiring until the next crossing), the
        report grid too; counted ``internal_errors`` (heartbeat flag ``internal_errors``), the first few logged
        with the traceback. The daemon goes on: one bad moment must not end a vehicle's positioning."""
        self.counters["internal_errors"] += 1
        n = self.counters["internal_errors"]
        if n <= _LOG_FIRST:
            log.error("internal error (%d): %s: %s -- the tracker restarts", n, type(exc).__name__, exc,
                      exc_info=exc)
        old = self.tracker
        try:
            params = old.learned() if old.method is Method.OURS else None
        except Exception:  # the state that raised may not give them either
            params = None
        self.tracker = Tracker(self.index, self.profile, method=old.method, vehicle_id=self.vehicle_id,
                               config=old.config, params=params)
        for name, value in old.counters.items():  # the counters go on
            self.tracker.counters[name] = value
        self._next_report_ns = None

    def _restart_time_line(self, t_ns: int) -> None:
        """The CAN time line stepped back to ``t_ns`` (:meth:`obu.tracker.Tracker.restart_time_line`): the tracker
        and the report grid restart (the old line's calibrations were split off by :meth:`_process`)."""
        self._log_outcomes()
        self.tracker.restart_time_line(t_ns)
        self._next_report_ns = None
        log.warning("CAN time stepped back (the receive clock was set back): time line restarted at %d, pose "
                    "kept, acquiring until the next crossing", t_ns)

    def _bad(self, item: BadInput) -> None:
        name = "key_mismatches" if item.code == "key_mismatch" else "bad_payloads"
        self.counters[name] += 1
        self._warn(item.code, f"calibration on {item.key}: {item.reason}")

    def _warn(self, code: str, message: str) -> None:
        level, text = self._log_budget.line(code, message, round(self._mono() * 1e9))
        log.log(level, "%s", text)

    def _log_outcomes(self) -> None:
        for out in self.tracker.drain_outcomes():
            log.info("calibration %s/%s at %d: %s (%s)", out.rsu_id, out.loop_id, out.actuate_time_ns,
                     out.decision.value, out.reason)

    # --- reports -------------------------------------------------------------------------------------------------

    def _report_until(self, t_ns: int) -> None:
        """Publish the reports of the grid times before ``t_ns`` (a long gap: only the last one)."""
        period = self._period_ns
        nxt = self._next_report_ns
        if nxt is None:
            self._next_report_ns = -(-t_ns // period) * period
            return
        last_grid = (t_ns - 1) // period * period
        if nxt < last_grid and (last_grid - nxt) * 1e-9 > self._silence_s:
            self.counters["reports_skipped"] += (last_grid - nxt) // period
            nxt = last_grid
        while nxt < t_ns:
            self._publish_report(nxt)
            nxt += period
        self._next_report_ns = nxt

    def _clock_report(self) -> None:
        if self._mono() - self._last_sample_mono < self._silence_s:
            return
        grid = self._clock_ns() // self._period_ns * self._period_ns
        if self._next_report_ns is not None and grid < self._next_report_ns:
            return
        self._publish_report(grid)
        self.counters["reports_from_clock"] += 1
        self._next_report_ns = grid + self._period_ns
        self._log_outcomes()

    def _next_seq(self) -> int:
        seq = self._seq
        self._seq += 1
        return seq

    def _publish_report(self, t_ns: int) -> None:
        rep = self.tracker.report(t_ns, seq=self._seq)  # built with our seq: no model_copy
        self._next_seq()  # after the report, as before: a report that raises uses no seq
        data = encode(rep)
        self.latest = rep
        self._latest_bytes = data
        self._outbox.add(rep, data)  # put at the end of the step (or by the host's flush_reports)
        if rep.section_id is not None:
            self._subs.follow(rep.section_id)

    # --- subscriptions -------------------------------------------------------------------------------------------

    def _undeclare_all(self) -> None:
        self._subs.undeclare_all()
        self._outbox.undeclare_all()

    @property
    def subscriptions(self) -> tuple[str, ...]:
        """The calibration selectors listened to now."""
        return self._subs.selectors

    # --- status, queries, state ----------------------------------------------------------------------------------

    def _has_link(self) -> bool:
        info = self.session.info
        return bool(info.routers_zid()) or bool(info.peers_zid())

    def _update_link(self) -> None:
        up = self._has_link()
        if up and not self._link_up:
            self.counters["router_reconnects"] += 1
            log.warning("zenoh link back")
        elif not up and self._link_up:
            log.warning("zenoh link lost (no router): reports are not delivered until it returns")
        self._link_up = up

    def all_counters(self) -> dict[str, int]:
        """Every counter of the daemon, its tracker, CAN listener and decoder, feed and state file."""
        self.counters["queue_overflow"] = self._inbox.overflow
        self.counters["queue_high_water"] = self._inbox.high_water
        self.counters[ID_CONFLICT_COUNTER] = self._ids.watch.replies
        self.counters["id_check_errors"] = self._ids.errors
        return gather_counters(daemon=self.counters, listener=self._listener.counters(), tracker=self.tracker.counters,
                               feed=None if self.feed is None else self.feed.counters,
                               state=None if self.state is None else self.state.counters)

    def heartbeat(self) -> Heartbeat:
        """The status now (see the module docstring for the counters and flags)."""
        counters = self.all_counters()
        flags = heartbeat_flags(counters, status=None if self.latest is None else self.latest.status.value,
                                link_up=self._link_up,
                                can_silent=self._mono() - self._last_sample_mono >= self._silence_s,
                                replay_done=self.feed is not None and self.feed.done,
                                listening_all=self._subs.listening_all, id_conflict=self._ids.conflict)
        return Heartbeat(
            sender_id=self.vehicle_id, seq=self._next_seq(), sent_at_ns=self._clock_ns(), role="obu",
            uptime_s=max(self._mono() - self._t0_mono, 0.0), counters=counters, flags=flags,
            software_version=SOFTWARE_VERSION,
        )

    def _serve(self) -> None:
        if self._status_q is not None:
            while (query := self._status_q.try_recv()) is not None:
                with query:
                    reply(query, status_key("obu", self.vehicle_id), encode(self.heartbeat()))
                self.counters["heartbeats_sent"] += 1
        if self._latest_q is not None:
            while (query := self._latest_q.try_recv()) is not None:
                with query:
                    data = self._latest_bytes
                    if data is None:
                        query.reply_err(b"no position report yet")
                    else:
                        reply(query, latest_key(self.vehicle_id), data)
                self.counters["latest_queries"] += 1

    def _save_state(self, *, final: bool) -> None:
        """Offer the learned parameters to the state file (``final``: at close). Nothing is written before the
        first CAN sample was processed: until then nothing was learned, and a daemon that failed to start (a bus
        that does not open) must not replace the file with the defaults. A file that is another vehicle's (or
        unreadable, of another version) is never replaced either (:class:`obu.state_file.StateKeeper`)."""
        if self.state is None or self.tracker.method is Method.PAPER:
            return  # the paper's method learns nothing: keep the file of the last 'ours' trip
        if not self._any_sample:
            return
        params = self.tracker.learned()
        if final:
            self.state.close(params, self._mono(), self._clock_ns())
        else:
            self.state.offer(params, self._mono(), self._clock_ns())


def open_session(settings: ObuSettings, stop: threading.Event) -> zenoh.Session | None:
    """Open the zenoh session, retrying up to ``startup_connect_timeout_s`` while the router is unreachable.

    Returns None when ``stop`` was set meanwhile; raises :class:`DaemonError` at the deadline."""
    zs = settings.zenoh.model_copy(update={"reconnect_period_max_s": settings.reconnect_period_max_s})
    try:
        return open_session_retrying(zs, stop, settings.startup_connect_timeout_s)
    except ConnectionError as exc:
        raise DaemonError(str(exc)) from None
