"""How many warnings of one kind a daemon logs: the first few of every window, then a count (pure, time passed in).

A daemon that meets the same bad input over and over (a detector card sending truncated JSON every second, a
vehicle's CAN bus full of frames of the wrong length) must neither flood its log nor fall silent for the rest of
its life: its counters keep the exact figures, the log keeps telling that it goes on. :class:`LogBudget` lets the
first ``per_window`` lines of each kind through at WARNING in every ``window_ns``; the others go to DEBUG, and the
first line of a kind in a new window says how many of it went to DEBUG since its last warning.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

__all__ = ["LogBudget"]

WINDOW_NS = 600 * 1_000_000_000
PER_WINDOW = 20


@dataclass
class _Kind:
    window_start_ns: int
    in_window: int = 0
    quieted: int = 0


@dataclass
class LogBudget:
    """Per kind (``code``): ``per_window`` WARNING lines per ``window_ns`` (a monotonic clock, ns)."""

    per_window: int = PER_WINDOW
    window_ns: int = WINDOW_NS
    _kinds: dict[str, _Kind] = field(default_factory=dict)

    def line(self, code: str, message: str, now_ns: int) -> tuple[int, str]:
        """The level and text to log ``message`` of kind ``code`` with at ``now_ns``."""
        kind = self._kinds.get(code)
        note = ""
        if kind is None or now_ns - kind.window_start_ns >= self.window_ns:
            if kind is not None and kind.quieted:
                note = f" ({kind.quieted} more {code} since its last warning, logged at debug level)"
            kind = self._kinds[code] = _Kind(now_ns)
        kind.in_window += 1
        if kind.in_window > self.per_window:
            kind.quieted += 1
            return logging.DEBUG, f"{message} [{code}]"
        if kind.in_window == self.per_window:
            note += f" (further {code} logged at debug level for {self.window_ns / 60e9:g} min)"
        return logging.WARNING, f"{message} [{code}]{note}"
