"""The OBU daemon's calibration subscriptions on zenoh (wiring only: which sections is :mod:`obu.subscriptions`).

``cvis/v1/calibration/{section}/*`` for the sections around the matched one, re-declared when the reported section
changes -- new subscribers first, then the old ones undeclared, so there is no gap -- or, without a section to
start from, every calibration (``cvis/v1/calibration/**``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import zenoh

from obu.settings import SubscriptionSettings
from obu.subscriptions import initial_sections, sections_to_subscribe
from protocol.keys import calibration_all_selector, calibration_section_selector
from road_db.index import RoadIndex

__all__ = ["CalibrationSubscriptions"]

log = logging.getLogger(__name__)


def _undeclare(entity: Any) -> None:
    """Undeclare a zenoh entity (its stub is untyped)."""
    entity.undeclare()


class CalibrationSubscriptions:
    """The calibration subscribers of one OBU on ``session``; each delivers to ``callback`` (a zenoh callback: it
    must not block or call zenoh). ``counters["subscription_changes"]`` counts the changes."""

    def __init__(self, session: zenoh.Session, index: RoadIndex, settings: SubscriptionSettings,
                 callback: Callable[[zenoh.Sample], None], counters: dict[str, int], vehicle_id: str) -> None:
        self.session = session
        self.index = index
        self.settings = settings
        self._callback = callback
        self.counters = counters
        counters.setdefault("subscription_changes", 0)
        self.vehicle_id = vehicle_id
        self._subscribers: dict[str, zenoh.Subscriber[None]] = {}
        self.section_id: str | None = None
        """The section the subscriptions were last placed around (None before the first)."""

    def start(self, start_section_id: str | None) -> None:
        """The first subscriptions: the start hint's section and those downstream, or every calibration."""
        sub = self.settings
        first = initial_sections(self.index, start_section_id, max_depth=sub.depth, max_distance_m=sub.max_distance_m)
        self.listen(None if first is None else {calibration_section_selector(x) for x in first})

    def follow(self, section_id: str) -> None:
        """The vehicle is on ``section_id`` now: listen around it (nothing changes if it did not move)."""
        if section_id == self.section_id:
            return
        sub = self.settings
        previous = self.section_id if sub.keep_previous else None
        sections = sections_to_subscribe(self.index, section_id, previous=previous, max_depth=sub.depth,
                                         max_distance_m=sub.max_distance_m)
        self.section_id = section_id
        self.listen({calibration_section_selector(x) for x in sections})

    def listen(self, selectors: set[str] | None) -> None:
        """Listen to exactly ``selectors`` (None: every calibration); new ones are declared before old ones go."""
        wanted = {calibration_all_selector()} if selectors is None else selectors
        if wanted == set(self._subscribers):
            return
        for sel in sorted(wanted - set(self._subscribers)):
            self._subscribers[sel] = self.session.declare_subscriber(sel, self._callback)
        for sel in sorted(set(self._subscribers) - wanted):
            _undeclare(self._subscribers.pop(sel))
        self.counters["subscription_changes"] += 1
        log.info("obu %s listens to %s", self.vehicle_id, ", ".join(sorted(wanted)))

    @property
    def selectors(self) -> tuple[str, ...]:
        """The calibration selectors listened to now (sorted)."""
        return tuple(sorted(self._subscribers))

    @property
    def listening_all(self) -> bool:
        """Listening to every calibration (no section to start from yet)."""
        return calibration_all_selector() in self._subscribers

    def undeclare_all(self) -> None:
        for sub in self._subscribers.values():
            _undeclare(sub)
        self._subscribers.clear()
