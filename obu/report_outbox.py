"""The OBU's position-report publication: one zenoh publisher per key, and an outbox that puts a step's reports
together. Wiring only (no clock, no tracker).

Why an outbox: zenoh batches messages into one link frame only when they are queued faster than its TX task sends
them. One put at a time, spread over a worker's turn (every OBU of the worker publishes between the others' work),
makes one TCP write per report and wakes the router, and then each subscriber, once per report. Put together at the
end of a turn they leave in a few batches. Measured with the load test's traffic (``python -m bench
report_batching``: four client sessions of 50 keys, 2,000 reports a second of ~1 kB through one router to one
subscriber; this machine): the router at 8.1 % and the subscriber at 7.4 % of a core with the puts spread over each
20 ms turn, 3.1 % and 3.2 % with each turn's puts together. A report then leaves at most one step later than it
was made (a few ms in a 50-OBU worker's turn; an OBU alone on its computer flushes at the end of every step,
microseconds later).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import zenoh

from cvis.pubsub import declare_publisher
from protocol.keys import POSITION_QOS, position_key_for
from protocol.position import PositionReport

__all__ = ["ReportOutbox"]

log = logging.getLogger(__name__)


class ReportOutbox:
    """Reports waiting to be put on ``cvis/v1/position/{section}/{vehicle}`` (:data:`protocol.keys.POSITION_QOS`).

    :meth:`add` queues one (encoded) report; :meth:`flush` puts every queued one in order, declaring each key's
    publisher on first use and keeping it. ``counters`` (shared with the daemon) gets ``reports_published``,
    ``last_report_seq`` (a gauge: the envelope seq of the newest report put, so a subscriber can tell which of the
    published reports it should have had by a status query) and ``publish_errors``; ``warn(code, message)`` is
    called for a failed put (the report is dropped: the stream only ever needs the newest). At most
    ``max_pending`` reports wait (older ones are dropped, counted in ``reports_dropped_unflushed``), so a host that
    never flushes cannot grow memory without bound.
    """

    def __init__(self, session: zenoh.Session, counters: dict[str, int], warn: Callable[[str, str], None],
                 max_pending: int = 1000) -> None:
        self.session = session
        self.counters = counters
        for name in ("reports_published", "publish_errors", "reports_dropped_unflushed", "last_report_seq"):
            counters.setdefault(name, 0)
        self._warn = warn
        self._max_pending = max_pending
        self._keys: dict[str | None, str] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._pending: list[tuple[str, bytes, int]] = []

    def add(self, report: PositionReport, data: bytes) -> None:
        """Queue ``data`` (the encoded ``report``) for the next :meth:`flush`."""
        key = self._keys.get(report.section_id)
        if key is None:
            key = self._keys[report.section_id] = position_key_for(report)
        pending = self._pending
        if len(pending) >= self._max_pending:
            del pending[0]
            self.counters["reports_dropped_unflushed"] += 1
        pending.append((key, data, report.seq))

    @property
    def pending(self) -> int:
        """Reports queued and not yet put."""
        return len(self._pending)

    def flush(self) -> int:
        """Put every queued report (in the order queued); returns how many were put."""
        if not self._pending:
            return 0
        pending, self._pending = self._pending, []
        put = 0
        last_seq = self.counters["last_report_seq"]
        for key, data, seq in pending:
            try:
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self._publishers[key] = declare_publisher(self.session, key, POSITION_QOS)
                pub.put(data)
            except zenoh.ZError as exc:
                self.counters["publish_errors"] += 1
                self._warn("publish_error", f"publishing on {key}: {exc}")
            else:
                put += 1
                last_seq = max(last_seq, seq)
        self.counters["reports_published"] += put
        self.counters["last_report_seq"] = last_seq
        return put

    def undeclare_all(self) -> None:
        """Undeclare every publisher (the queued reports are dropped: flush first to send them)."""
        self._pending = []
        for pub in self._publishers.values():
            _undeclare(pub)
        self._publishers.clear()


def _undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except zenoh.ZError as exc:
        log.debug("undeclaring a publisher: %s", exc)
