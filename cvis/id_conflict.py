"""Two daemons answering for one ID: found by asking the daemon's own status key now and then.

A daemon's ID is its name on the network: an RSU's is the sender of its calibrations, an OBU's the chunk of its
position key. Two daemons started with one ID (a copied configuration file, an old instance left running) both
publish under it and nothing on the wire tells them apart: every calibration of those loops goes out twice, two
cars' positions interleave under one key. Liveliness tokens do not show it (zenoh merges the tokens of one key, as
measured with zenoh 1.10: a third session's query counts one), a status query does: every daemon answers on its own
status key, so a query there with consolidation off, to other sessions only, gets one reply per other daemon
holding the ID, each with its session's zenoh id.

:class:`IdConflictWatch` is the bookkeeping (pure, no I/O, time passed in): when to ask, what a reply means, when
a conflict is over. :class:`IdConflictCheck` adds the query (its replies handed to a callback on zenoh's thread,
which only appends to a deque: no zenoh call and no blocking there) and the log lines.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

import zenoh

__all__ = ["IdConflictCheck", "IdConflictWatch"]

log = logging.getLogger(__name__)

FLAG = "id_conflict"
COUNTER = "id_conflict_replies"
"""Replies from another session holding this daemon's ID, since start."""
_REPLY_TIMEOUT_S = 2.0


@dataclass
class IdConflictWatch:
    """When to ask and what the answers mean, for the daemon ``role`` / ``daemon_id``.

    ``period_ns`` between questions (0: never ask); the first is asked at the first :meth:`due` call. A conflict
    with a session lasts from its first reply until no reply of it came for ``2.5 * period_ns`` (two rounds missed:
    one lost reply does not end it). ``replies`` counts every reply of another session.
    """

    role: str
    daemon_id: str
    period_ns: int
    replies: int = 0
    _next_ns: int | None = None
    _last_heard_ns: dict[str, int] = field(default_factory=dict)

    def due(self, now_ns: int) -> bool:
        """Whether to ask now; if so, the next question is due one period later."""
        if self.period_ns <= 0 or (self._next_ns is not None and now_ns < self._next_ns):
            return False
        self._next_ns = now_ns + self.period_ns
        return True

    def heard(self, zid: str, now_ns: int) -> str | None:
        """A reply of session ``zid``: the message to log if a conflict with it begins, else None."""
        self.replies += 1
        new = zid not in self._last_heard_ns
        self._last_heard_ns[zid] = now_ns
        if not new:
            return None
        return (f"another daemon answers as {self.role} {self.daemon_id!r} (zenoh session {zid}): both publish "
                f"under this ID, so receivers cannot tell them apart; give each {self.role} its own ID "
                f"(flag {FLAG!r} while it lasts)")

    def expire(self, now_ns: int) -> list[str]:
        """Conflicts that are over (no reply for two and a half periods): a message for each."""
        gone = [z for z, t in self._last_heard_ns.items() if now_ns - t > 2.5 * self.period_ns]
        for z in gone:
            del self._last_heard_ns[z]
        return [f"the other daemon answering as {self.role} {self.daemon_id!r} (zenoh session {z}) is gone"
                for z in gone]

    @property
    def conflicting(self) -> tuple[str, ...]:
        """The zenoh ids of the other sessions that answered for this ID lately, sorted."""
        return tuple(sorted(self._last_heard_ns))


class IdConflictCheck:
    """What a daemon's loop calls once a turn: :class:`IdConflictWatch` with its query and the replies' deque.

    :meth:`turn` asks when due, takes the replies heard since the last turn, logs the start of a conflict as an
    error and its end as a warning. ``errors`` counts the queries that could not be sent (asked again next round).
    """

    def __init__(self, role: str, daemon_id: str, period_s: float, status_key: str) -> None:
        self.watch = IdConflictWatch(role, daemon_id, round(period_s * 1e9))
        self.status_key = status_key
        self.errors = 0
        self._replies: deque[str] = deque()

    def turn(self, session: zenoh.Session, now_ns: int) -> None:
        """One turn at ``now_ns`` (a monotonic clock: a wall clock step must not stop or hurry the checks)."""
        if self.watch.due(now_ns):
            self._ask(session)
        while self._replies:
            message = self.watch.heard(self._replies.popleft(), now_ns)
            if message is not None:
                log.error("%s", message)
        for message in self.watch.expire(now_ns):
            log.warning("%s", message)

    @property
    def conflict(self) -> bool:
        """Another daemon answered for this ID lately."""
        return bool(self.watch.conflicting)

    def _ask(self, session: zenoh.Session) -> None:
        """Query the status key on every other session (consolidation off); each replier's zenoh id is appended
        to the deque from zenoh's thread (nothing else is done there)."""
        replies = self._replies

        def _on_reply(rep: zenoh.Reply) -> None:
            try:
                rid = rep.replier_id
                if rep.ok is not None and rid is not None:
                    replies.append(str(rid.zid))
            except Exception:  # a callback must never raise into zenoh's thread
                log.debug("id conflict reply not read", exc_info=True)

        try:
            session.get(self.status_key, _on_reply, target=zenoh.QueryTarget.ALL,
                        consolidation=zenoh.ConsolidationMode.NONE, allowed_destination=zenoh.Locality.REMOTE,
                        timeout=_REPLY_TIMEOUT_S)
        except zenoh.ZError as exc:
            self.errors += 1
            if self.errors <= 3:
                log.warning("asking whether another daemon holds the ID %r: %s", self.watch.daemon_id, exc)
