"""What every detector source of the RSU daemon shares (:mod:`rsu.sources`): the interface, its event, its error,
and the validated construction of an actuation from computed values."""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import zenoh
from pydantic import ValidationError

from protocol.detector import LoopActuation
from protocol.envelope import INT64_MAX
from protocol.errors import ProtocolError
from protocol.validation import from_validation_error
from rsu.detector_files import InputProblem

__all__ = ["DetectorSource", "SourceError", "SourceEvent", "checked_actuation"]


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


def checked_actuation(**fields: Any) -> LoopActuation:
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
