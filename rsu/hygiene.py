"""Detector hygiene: which actuations become calibrations, and which loops look faulty (pure: time passed in).

:class:`Hygiene` sees every actuation the RSU receives (:meth:`Hygiene.admit`) with the RSU's clock at receipt
(``now_ns``, UTC ns) and answers with a :class:`Verdict`; :meth:`Hygiene.check` is called periodically with the
clock to find silent loops. Rules, checked in this order, each with its counter and a log-ready message:

1. ``wrong_rsu`` -- the actuation names another RSU;
2. ``foreign_loop`` -- the loop is not one this RSU owns (not in the road database for it, or not in its subset);
3. ``time_skew`` -- ``|on_time_ns - now_ns| > max_skew_ns`` (a detector clock off, or a stale message); for an
   *off update* (the loop's open actuation again, now with the ``off_time_ns`` the first report did not have: a
   feed that reports on and off separately) ``|off_time_ns - now_ns|``, since its on time may be long past (a car
   waiting on the loop at a red light);
4. ``duplicate`` -- same loop, same ``on_time_ns`` as an actuation already seen (except an off update: it
   completes the occupancy, counted as ``off_updates``, and gives no new calibration);
5. ``out_of_order`` -- an ``on_time_ns`` earlier than the loop's newest seen one;
6. ``chatter`` -- an on within ``debounce_ns`` after the loop's previous actuation (its off time if known, else its
   on time): the same vehicle (an on-off-on bounce), merged into it -- counted ``merged_chatter``, no calibration.

Faults (per loop, set and cleared on transitions, each transition a counted ``detector_faults`` event):

* ``stuck_on`` -- an occupancy (``occupancy_s`` or off - on) longer than ``stuck_on_ns``, or the feed itself says
  ``stuck_on``, or (found by :meth:`Hygiene.check`) an open occupancy older than ``stuck_on_ns`` on a loop whose
  feed has reported off times before (a feed that never reports them leaves every occupancy open); cleared by the
  next actuation with a normal (or unknown) occupancy;
* ``silent`` -- no actuation for ``silent_ns`` while another owned loop had one within ``silent_ns`` (a dead loop
  among live ones), or for ``silent_abs_ns`` whatever the others do (when set); the daemon's start counts as
  activity. Cleared by the loop's next actuation;
* ``chattering`` -- ``chatter_fault_count`` or more bounces merged (rule 6) within ``chatter_window_ns``: a loop
  that flickers (a loose lead, crosstalk from a neighbouring loop) rather than a trailer's occasional bounce; its
  flicker may also pass the debounce and give calibrations of no vehicle. Cleared (by :meth:`Hygiene.check`) once
  the last window holds fewer than half as many (hysteresis: a rate near the limit does not flap).

Faults never reject an actuation: a stuck or silent loop's next actuation is still a vehicle.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Final

from protocol.detector import LoopActuation, LoopFault
from protocol.ids import FLAG_PATTERN

__all__ = ["Fault", "FaultChange", "Hygiene", "HygieneConfig", "Reason", "Verdict"]

_FLAG = re.compile(FLAG_PATTERN)


class Reason(StrEnum):
    """Why an actuation gives no calibration (the counter is ``rejected_<reason>``, ``merged_chatter`` for chatter)."""

    WRONG_RSU = "wrong_rsu"
    FOREIGN_LOOP = "foreign_loop"
    TIME_SKEW = "time_skew"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"
    CHATTER = "chatter"
    OFF_UPDATE = "off_update"


class Fault(StrEnum):
    STUCK_ON = "stuck_on"
    SILENT = "silent"
    CHATTERING = "chattering"


@dataclass(frozen=True, slots=True)
class HygieneConfig:
    """Thresholds, ns. ``silent_abs_ns`` None: no absolute silence limit. ``chatter_fault_count`` 0: no
    ``chattering`` fault."""

    debounce_ns: int = 20_000_000
    stuck_on_ns: int = 120_000_000_000
    silent_ns: int = 600_000_000_000
    silent_abs_ns: int | None = None
    max_skew_ns: int = 2_000_000_000
    chatter_fault_count: int = 10
    chatter_window_ns: int = 60_000_000_000

    def __post_init__(self) -> None:
        for name in ("debounce_ns", "stuck_on_ns", "silent_ns", "max_skew_ns", "chatter_fault_count",
                     "chatter_window_ns"):
            if getattr(self, name) < 0:
                raise ValueError(f"HygieneConfig.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class Verdict:
    """``accepted``: build and send its calibration. Else ``reason`` and a one-line ``message`` for the log."""

    accepted: bool
    reason: Reason | None = None
    message: str = ""
    faults: tuple[FaultChange, ...] = ()


@dataclass(frozen=True, slots=True)
class FaultChange:
    """A fault of ``loop_id`` became active (``active``) or cleared, at ``t_ns``, with a one-line ``message``."""

    loop_id: str
    fault: Fault
    active: bool
    t_ns: int
    message: str


@dataclass(slots=True)
class _Loop:
    last_activity_ns: int
    last_on_ns: int | None = None
    last_off_ns: int | None = None
    """Off time of the newest actuation (merged bounces extend it), None while unknown."""
    offs_seen: bool = False
    """The feed has given this loop an off time: an actuation left without one is an open occupancy."""
    faults: set[Fault] = field(default_factory=set)
    bounces_ns: deque[int] = field(default_factory=deque)
    """On times of the merged bounces within the chatter window."""


def _occupancy_ns(act: LoopActuation) -> int | None:
    if act.off_time_ns is not None:
        return act.off_time_ns - act.on_time_ns
    if act.occupancy_s is not None:
        return round(act.occupancy_s * 1e9)
    return None


_COUNTERS: Final = (
    "actuations_accepted", "merged_chatter", "off_updates", "detector_faults", "feed_faults",
    *(f"rejected_{r.value}" for r in Reason if r not in (Reason.CHATTER, Reason.OFF_UPDATE)),
)  # fmt: skip


class Hygiene:
    """Per-loop state of one RSU's detectors. ``owned_loops``: the loop IDs it calibrates; ``start_ns``: when it
    started (counts as activity of every loop for the silence rule)."""

    def __init__(self, config: HygieneConfig, rsu_id: str, owned_loops: Iterable[str], start_ns: int) -> None:
        self.config = config
        self.rsu_id = rsu_id
        self._loops = {loop_id: _Loop(last_activity_ns=start_ns) for loop_id in owned_loops}
        self._counters = dict.fromkeys(_COUNTERS, 0)

    @property
    def counters(self) -> dict[str, int]:
        """A copy of the counters (every name present, zeros included)."""
        return dict(self._counters)

    @property
    def owned_loops(self) -> tuple[str, ...]:
        return tuple(self._loops)

    def faults(self) -> dict[str, tuple[str, ...]]:
        """The active faults of each loop that has any, sorted."""
        return {k: tuple(sorted(v.faults)) for k, v in self._loops.items() if v.faults}

    def flags(self, max_flags: int = 32) -> tuple[str, ...]:
        """Heartbeat flags: ``stuck_on`` / ``silent`` if any loop has that fault, and per loop
        ``<fault>_<loop_id>`` when that is a valid flag name (lower snake case), at most ``max_flags``."""
        general: set[str] = set()
        per_loop: list[str] = []
        for loop_id, st in sorted(self._loops.items()):
            for fault in sorted(st.faults):
                general.add(fault.value)
                name = f"{fault.value}_{loop_id}"
                if _FLAG.match(name):
                    per_loop.append(name)
        return tuple(sorted(general)) + tuple(per_loop[: max(0, max_flags - len(general))])

    def _reject(self, reason: Reason, message: str, faults: tuple[FaultChange, ...] = ()) -> Verdict:
        if reason is Reason.CHATTER:
            self._counters["merged_chatter"] += 1
        elif reason is Reason.OFF_UPDATE:
            self._counters["off_updates"] += 1
        else:
            self._counters[f"rejected_{reason.value}"] += 1
        return Verdict(False, reason, message, faults)

    def admit(self, act: LoopActuation, now_ns: int) -> Verdict:
        """Judge one actuation received at ``now_ns`` (UTC ns); updates the loop's state and the counters."""
        where = f"actuation of loop {act.loop_id!r} at {act.on_time_ns}"
        if act.rsu_id != self.rsu_id:
            return self._reject(Reason.WRONG_RSU, f"{where}: for RSU {act.rsu_id!r}, this is {self.rsu_id!r}")
        st = self._loops.get(act.loop_id)
        if st is None:
            return self._reject(Reason.FOREIGN_LOOP, f"{where}: not a loop of RSU {self.rsu_id!r}")
        limit_ns = self.config.max_skew_ns
        if (st.last_on_ns is not None and act.on_time_ns == st.last_on_ns and st.last_off_ns is None
                and act.off_time_ns is not None):  # the off update of the open occupancy: judged by its off time
            skew_ns = act.off_time_ns - now_ns
            if abs(skew_ns) > limit_ns:
                return self._reject(Reason.TIME_SKEW, f"{where}: off time {skew_ns / 1e9:+.3f} s from the RSU "
                                    f"clock (limit {limit_ns / 1e9:g} s)")
            st.last_off_ns = act.off_time_ns
            st.offs_seen = True
            changes = self._occupancy_faults(act, st)
            return self._reject(Reason.OFF_UPDATE, f"{where}: off time {act.off_time_ns}", changes)
        skew_ns = act.on_time_ns - now_ns
        if abs(skew_ns) > limit_ns:
            return self._reject(Reason.TIME_SKEW, f"{where}: {skew_ns / 1e9:+.3f} s from the RSU clock "
                                f"(limit {limit_ns / 1e9:g} s)")
        if st.last_on_ns is not None and act.on_time_ns == st.last_on_ns:
            return self._reject(Reason.DUPLICATE, f"{where}: already seen")
        if st.last_on_ns is not None and act.on_time_ns < st.last_on_ns:
            return self._reject(Reason.OUT_OF_ORDER, f"{where}: older than the loop's newest ({st.last_on_ns})")
        changes = self._activity(act, st)
        ref_ns = st.last_off_ns if st.last_off_ns is not None else st.last_on_ns
        if ref_ns is not None and 0 <= act.on_time_ns - ref_ns <= self.config.debounce_ns:
            st.last_on_ns = act.on_time_ns
            st.last_off_ns = max(st.last_off_ns or ref_ns, act.off_time_ns or act.on_time_ns)
            changes += self._bounce(act, st)
            return self._reject(Reason.CHATTER, f"{where}: {(act.on_time_ns - ref_ns) / 1e6:.1f} ms after the "
                                f"previous one (debounce {self.config.debounce_ns / 1e6:g} ms): merged", changes)
        st.last_on_ns = act.on_time_ns
        st.last_off_ns = act.off_time_ns
        st.offs_seen = st.offs_seen or act.off_time_ns is not None
        changes += self._occupancy_faults(act, st)
        self._counters["actuations_accepted"] += 1
        return Verdict(True, None, "", changes)

    def _set(self, st: _Loop, loop_id: str, fault: Fault, active: bool, t_ns: int, why: str) -> FaultChange | None:
        if (fault in st.faults) == active:
            return None
        if active:
            st.faults.add(fault)
            self._counters["detector_faults"] += 1
        else:
            st.faults.discard(fault)
        state = "fault" if active else "cleared"
        return FaultChange(loop_id, fault, active, t_ns, f"loop {loop_id!r} {fault.value} {state}: {why}")

    def _activity(self, act: LoopActuation, st: _Loop) -> tuple[FaultChange, ...]:
        st.last_activity_ns = max(st.last_activity_ns, act.on_time_ns)
        if act.faults:
            self._counters["feed_faults"] += 1
        change = self._set(st, act.loop_id, Fault.SILENT, False, act.on_time_ns, "actuated again")
        return (change,) if change is not None else ()

    def _bounce(self, act: LoopActuation, st: _Loop) -> tuple[FaultChange, ...]:
        cfg = self.config
        if cfg.chatter_fault_count <= 0:
            return ()
        st.bounces_ns.append(act.on_time_ns)
        while st.bounces_ns and act.on_time_ns - st.bounces_ns[0] > cfg.chatter_window_ns:
            st.bounces_ns.popleft()
        if len(st.bounces_ns) < cfg.chatter_fault_count:
            return ()
        change = self._set(st, act.loop_id, Fault.CHATTERING, True, act.on_time_ns,
                           f"{len(st.bounces_ns)} bounces merged within {cfg.chatter_window_ns / 1e9:g} s "
                           f"(limit {cfg.chatter_fault_count})")
        return (change,) if change is not None else ()

    def _occupancy_faults(self, act: LoopActuation, st: _Loop) -> tuple[FaultChange, ...]:
        occ_ns = _occupancy_ns(act)
        feed_says = LoopFault.STUCK_ON.value in act.faults
        if feed_says or (occ_ns is not None and occ_ns > self.config.stuck_on_ns):
            why = "the feed reports stuck_on" if feed_says else (
                f"occupied {occ_ns / 1e9 if occ_ns is not None else 0:.1f} s "
                f"(limit {self.config.stuck_on_ns / 1e9:g} s)")
            change = self._set(st, act.loop_id, Fault.STUCK_ON, True, act.on_time_ns, why)
        else:
            change = self._set(st, act.loop_id, Fault.STUCK_ON, False, act.on_time_ns, "a normal occupancy")
        return (change,) if change is not None else ()

    def check(self, now_ns: int) -> list[FaultChange]:
        """Find loops that went silent, or stay occupied with no off time, or stopped chattering, by ``now_ns`` (UTC
        ns); returns the fault changes (to log)."""
        cfg = self.config
        out: list[FaultChange] = []
        for loop_id, st in self._loops.items():
            while st.bounces_ns and now_ns - st.bounces_ns[0] > cfg.chatter_window_ns:
                st.bounces_ns.popleft()
            if Fault.CHATTERING in st.faults and 2 * len(st.bounces_ns) < cfg.chatter_fault_count:
                change = self._set(st, loop_id, Fault.CHATTERING, False, now_ns,
                                   f"{len(st.bounces_ns)} bounce(s) in the last {cfg.chatter_window_ns / 1e9:g} s")
                if change is not None:
                    out.append(change)
            if (st.offs_seen and st.last_on_ns is not None and st.last_off_ns is None
                    and now_ns - st.last_on_ns > cfg.stuck_on_ns):
                change = self._set(st, loop_id, Fault.STUCK_ON, True, now_ns,
                                   f"occupied for {(now_ns - st.last_on_ns) / 1e9:.0f} s with no off time "
                                   f"(limit {cfg.stuck_on_ns / 1e9:g} s)")
                if change is not None:
                    out.append(change)
            idle_ns = now_ns - st.last_activity_ns
            others_active = any(
                other is not st and other.last_on_ns is not None and now_ns - other.last_activity_ns <= cfg.silent_ns
                for other in self._loops.values()
            ) if idle_ns > cfg.silent_ns else False
            absolute = cfg.silent_abs_ns is not None and idle_ns > cfg.silent_abs_ns
            if (idle_ns > cfg.silent_ns and others_active) or absolute:
                why = f"no actuation for {idle_ns / 1e9:.0f} s" + (
                    " while other loops are active" if others_active else "")
                change = self._set(st, loop_id, Fault.SILENT, True, now_ns, why)
                if change is not None:
                    out.append(change)
        return out
