"""The OBU's calibration queue: messages wait for their rivals, are decided together, and the accepted one is
applied (pure: no I/O, no clock; every input carries its time). :class:`obu.tracker.Tracker` owns one.

* :meth:`AssociationQueue.offer` checks a message against the road database (:mod:`obu.fixes`), drops duplicates
  (same RSU, loop and actuation time: a re-sent message) and queues it with its **rival window**
  (:func:`obu.association.group_window_ns`: the time the vehicle takes to cover the along-road width of its gate,
  narrowed by the odometry-time signature when that applies; ``capped`` when longer than ``max_rival_window_s``:
  then an acceptance would be a guess and an in-gate crossing is ambiguous).
* :meth:`AssociationQueue.process` decides the messages whose time has come: ``decision_delay_s`` and their window
  after arrival, and the samples have reached the actuation time. A ready message is gated together with every
  queued message chained to it within their windows, once the samples have reached all their actuation times, but
  only the ready ones are decided (the others wait for their own rivals). A message the samples have not reached
  ``max_wait_s`` after its arrival (CAN late or silent) is rejected ``samples_late``, with its chain: no decision is
  taken on a pose extrapolated into the future; a candidate that would be accepted is ambiguous instead when a rival
  decided earlier lies within its window (the strong/in-gate rule of :func:`obu.association.decide`).
* Each candidate is gated (:func:`obu.association.gate`) on the reckoned state at its actuation time and, once the
  vehicle has an own fix at a loop A, on the **odometry-time signature** (:class:`obu.association.OdometryCheck`):
  the odometer distance since A's actuation time against the database's driving distances from A to the
  candidate's loop (:func:`obu.association_paths.loop_paths`, memoised per database), with the scale-error bound
  from the reckoner's learned scale posterior (:func:`obu.association.odometry_scale_error`).
* An accepted crossing is applied to the reckoner **at its actuation time** (method ``ours``; ``paper``: decided and
  applied at once), its fix widened in heading when the vehicle still turns at the loop; the tracker's
  ``on_applied`` callback does the rest (provenance, map matcher hint, map aider reset).
* Own fixes (:meth:`AssociationQueue.offer_own`, evaluation only) skip checks and association, applied with the
  timing of an accepted crossing.

Outcomes are collected (:meth:`AssociationQueue.drain`); counters are the tracker's dict (``calibrations_<decision>``
and ``<decision>.<reason>`` for every decision).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from obu.association import (
    Candidate,
    Decision,
    GateResult,
    OdometryCheck,
    decide,
    gate,
    group_window_ns,
    odometry_scale_error,
    rival_window_s,
)
from obu.association_paths import loop_paths
from obu.fixes import FixError, HeadingEvidence, build_fix, check_message, heading_evidence, yaw_bias_sigma_rps
from obu.reckoning.ekf import Reckoner
from obu.reckoning.paper import PaperReckoner
from obu.reckoning.types import FixResult, LoopFix, ReckonedState, wrap_angle_rad
from obu.vehicle import VehicleGeometry
from protocol.calibration import CalibrationMessage
from road_db.index import RoadIndex

if TYPE_CHECKING:
    from obu.tracker import TrackerConfig

__all__ = ["AppliedFix", "AssociationQueue", "CalibrationOutcome", "extrapolate"]

_RECENT_NS = 10_000_000_000  # decided candidates remembered this long (rivals of later ones)


@dataclass(frozen=True, slots=True)
class CalibrationOutcome:
    """What became of one calibration message (``gate`` and ``fix_result`` when it got that far)."""

    rsu_id: str
    loop_id: str
    actuate_time_ns: int
    received_at_ns: int
    decision: Decision
    reason: str
    gate: GateResult | None = None
    fix_result: FixResult | None = None


@dataclass(frozen=True, slots=True)
class AppliedFix:
    """A crossing (or own fix) the reckoner applied: where (section, ``s_m`` m, lane), when, and the odometer
    (m, :attr:`ReckonedState.distance_m`) at its time."""

    rsu_id: str
    loop_id: str
    t_ns: int
    section_id: str
    s_m: float
    lane_id: str | None
    odometer_m: float


@dataclass(slots=True)
class _Pending:
    msg: CalibrationMessage
    received_at_ns: int
    window_ns: int
    capped: bool = False
    """The rival window the gate needs is longer than the longest wait: an acceptance would be a guess."""


@dataclass(frozen=True, slots=True)
class _OwnFix:
    fix: LoopFix
    received_at_ns: int
    section_id: str
    s_m: float
    lane_id: str | None
    source_id: str
    loop_id: str


def extrapolate(st: ReckonedState, dt_s: float) -> ReckonedState:
    """The state moved by ``dt_s`` (may be negative) along its arc: constant speed and yaw rate; the odometer moves
    with it (signed, as the reckoner's)."""
    if dt_s == 0.0:
        return st
    dist = st.speed_mps * dt_s
    dh = st.yaw_rate_rps * dt_s
    h_mid = st.heading_rad + 0.5 * dh
    return ReckonedState(
        t_ns=st.t_ns + round(dt_s * 1e9),
        x_m=st.x_m + dist * math.cos(h_mid),
        y_m=st.y_m + dist * math.sin(h_mid),
        heading_rad=wrap_angle_rad(st.heading_rad + dh),
        speed_mps=st.speed_mps,
        yaw_rate_rps=st.yaw_rate_rps,
        distance_m=st.distance_m + dist,
        cov_xy_h=st.cov_xy_h,
    )


class AssociationQueue:
    """Calibration messages in, decisions and applied fixes out (module docstring). ``paper``: decide at once."""

    def __init__(self, index: RoadIndex, geometry: VehicleGeometry, reckoner: Reckoner | PaperReckoner,
                 config: TrackerConfig, counters: dict[str, int], *, paper: bool,
                 on_applied: Callable[[AppliedFix], None], on_not_accepted: Callable[[], None]) -> None:
        self.index = index
        self.geometry = geometry
        self.reckoner = reckoner
        self.config = config
        self.counters = counters
        self.paper = paper
        self._on_applied = on_applied
        self._on_not_accepted = on_not_accepted
        assoc = config.association
        self._delay_ns = 0 if paper else round(assoc.decision_delay_s * 1e9)
        self._wait_ns = round(assoc.max_wait_s * 1e9)
        self._window_ns = round(assoc.group_window_s * 1e9)
        self._pending: list[_Pending] = []
        self._own: list[_OwnFix] = []
        # in-gate candidates decided: (when, actuation time, window, strong)
        self._recent: deque[tuple[int, int, int, bool]] = deque()
        self._outcomes: list[CalibrationOutcome] = []
        self._seen: set[tuple[str, str, int]] = set()
        self._seen_order: deque[tuple[str, str, int]] = deque()
        self.last_fix_ns = -1
        self._last_loop: tuple[str, float] | None = None  # (loop of the last applied fix, odometer then)
        self._now_ns = -1
        self._last_sample_ns: int | None = None

    # -- inputs --------------------------------------------------------------------------------------------------
    def offer(self, msg: CalibrationMessage, received_at_ns: int) -> CalibrationOutcome | None:
        """Take a message (time must have been advanced to ``received_at_ns``); its outcome when decided at once
        (bad, duplicate, stale), else None (queued)."""
        key = (msg.rsu_id, msg.loop_id, msg.actuate_time_ns)
        if key in self._seen:
            self.counters["duplicates"] += 1
            return self._finish(msg, received_at_ns, Decision.REJECTED, "duplicate", count=False)
        try:
            check_message(self.index, msg, self.config.fixes)
        except FixError as exc:
            self.counters["bad_messages"] += 1
            return self._finish(msg, received_at_ns, Decision.REJECTED, exc.code)
        self._remember(key)
        if msg.actuate_time_ns <= self.last_fix_ns:
            return self._finish(msg, received_at_ns, Decision.REJECTED, "older_than_last_fix")
        if msg.actuate_time_ns > received_at_ns + self._wait_ns:
            return self._finish(msg, received_at_ns, Decision.REJECTED, "actuation_in_future")
        assoc = self.config.association
        capped = False
        if self.reckoner.initialised:
            state = self.reckoner.state()
            odometry = self._odometry(msg, state)
            window = max(self._window_ns, group_window_ns(assoc, state, self.geometry, odometry))
            capped = rival_window_s(assoc, state, self.geometry, odometry) > assoc.max_rival_window_s
        else:
            window = max(self._window_ns, round(assoc.acquire_window_s * 1e9))
        self._pending.append(_Pending(msg, received_at_ns, window, capped))
        if len(self._pending) > self.config.max_pending:
            old = self._pending.pop(0)
            self.counters["pending_dropped"] += 1
            self._finish(old.msg, old.received_at_ns, Decision.REJECTED, "queue_full")
        return None

    def offer_own(self, fix: LoopFix, received_at_ns: int, *, section_id: str, s_m: float, lane_id: str | None,
                  source_id: str, loop_id: str) -> None:
        """Queue a fix known to be this vehicle's own (see :meth:`obu.tracker.Tracker.on_own_fix`)."""
        self._own.append(_OwnFix(fix, received_at_ns, section_id, s_m, lane_id, source_id, loop_id))

    def start_pose_set(self) -> None:
        """A start pose replaced the pose: no loop fix to measure the odometry from until the next one."""
        self._last_loop = None

    def drain(self) -> list[CalibrationOutcome]:
        out, self._outcomes = self._outcomes, []
        return out

    def take_outcome(self, msg: CalibrationMessage, since: int) -> CalibrationOutcome | None:
        """The outcome of ``msg`` among those decided after the first ``since`` (None: still queued)."""
        for out in self._outcomes[since:]:
            if out.rsu_id == msg.rsu_id and out.loop_id == msg.loop_id and out.actuate_time_ns == msg.actuate_time_ns:
                return out
        return None

    @property
    def decided(self) -> int:
        """Outcomes collected and not drained yet."""
        return len(self._outcomes)

    @property
    def pending(self) -> int:
        return len(self._pending)

    @property
    def busy(self) -> bool:
        return bool(self._pending or self._own)

    # -- decisions -----------------------------------------------------------------------------------------------
    def process(self, now_ns: int, last_sample_ns: int | None) -> None:
        """Decide the messages whose time has come. Each ready message competes with every queued message chained
        to it within their windows; only the ready ones are decided now (an unready one's rivals may still be on
        their way: it stays queued, and meets the decided ones as rivals later). Own fixes first, in order."""
        self._now_ns = now_ns
        self._last_sample_ns = last_sample_ns
        while self._own and self._own_ready(self._own[0]):
            self._apply_own(self._own.pop(0))
        self._expire()
        waiting: set[int] = set()  # groups with a member the samples have not reached yet: decided later
        for _ in range(len(self._pending) + 1):
            ready = next((p for p in self._pending if id(p) not in waiting and self._ready(p)), None)
            if ready is None:
                return
            group = self._closure(ready)
            if not self.paper and not all(self._reached(p) for p in group):
                waiting.update(id(p) for p in group)
                continue
            unsettled = {id(p) for p in group if not self._ready(p)}
            for p in group:
                if id(p) not in unsettled:
                    self._pending.remove(p)
            self._decide(group, unsettled)

    def _expire(self) -> None:
        """A message whose actuation the samples have not reached ``max_wait_s`` after its arrival (CAN late or
        silent) is rejected ``samples_late`` with every message chained to it: nothing is decided on a pose
        extrapolated over the gap (under a host's lag, such guesses took the crossings of the car ahead)."""
        if self.paper:
            return
        for _ in range(len(self._pending)):
            late = next((p for p in self._pending if not self._reached(p)
                         and self._now_ns >= p.received_at_ns + self._wait_ns), None)
            if late is None:
                return
            for p in self._closure(late):
                self._pending.remove(p)
                self._finish(p.msg, p.received_at_ns, Decision.REJECTED, "samples_late")

    def flush(self, now_ns: int, last_sample_ns: int | None) -> None:
        """Decide everything queued now (end of a replay). A group whose rival window reaches past the last motion
        sample is rejected as ``undecided_at_end``."""
        self._now_ns = now_ns
        self._last_sample_ns = last_sample_ns
        while self._own:
            self._apply_own(self._own.pop(0))
        last_ns = last_sample_ns if last_sample_ns is not None else -1
        while self._pending:
            group = self._closure(self._pending[0])
            for p in group:
                self._pending.remove(p)
            if any(p.msg.actuate_time_ns + p.window_ns > last_ns for p in group):
                # the data ends before the rivals' window closes: a crossing decided now could be another
                # vehicle's whose own message never came (a cut replay); undecided is the safe answer
                for p in group:
                    self._finish(p.msg, p.received_at_ns, Decision.REJECTED, "undecided_at_end")
                continue
            self._decide(group, set())

    def _remember(self, key: tuple[str, str, int]) -> None:
        self._seen.add(key)
        self._seen_order.append(key)
        while len(self._seen_order) > self.config.duplicate_memory:
            self._seen.discard(self._seen_order.popleft())

    def _finish(self, msg: CalibrationMessage, received_at_ns: int, decision: Decision, reason: str, *,
                gate_result: GateResult | None = None, fix_result: FixResult | None = None,
                count: bool = True) -> CalibrationOutcome:
        out = CalibrationOutcome(msg.rsu_id, msg.loop_id, msg.actuate_time_ns, received_at_ns, decision, reason,
                                 gate_result, fix_result)
        if count:
            self.counters[f"calibrations_{decision.value}"] += 1
            key = f"{decision.value}.{reason}"
            self.counters[key] = self.counters.get(key, 0) + 1
            if decision is not Decision.ACCEPTED:
                self._on_not_accepted()
        self._outcomes.append(out)
        return out

    def _reached(self, p: _Pending) -> bool:
        """The motion samples have reached the message's actuation time."""
        return self._last_sample_ns is not None and self._last_sample_ns >= p.msg.actuate_time_ns

    def _ready(self, p: _Pending) -> bool:
        if self.paper:
            return True
        return self._now_ns >= p.received_at_ns + max(self._delay_ns, p.window_ns) and self._reached(p)

    def _own_ready(self, own: _OwnFix) -> bool:
        if self.paper:
            return True
        reached = self._last_sample_ns is not None and self._last_sample_ns >= own.fix.t_ns
        return reached or self._now_ns >= own.received_at_ns + self._wait_ns

    def _apply_own(self, own: _OwnFix) -> None:
        fix = own.fix
        out = CalibrationOutcome(own.source_id, own.loop_id, fix.t_ns, own.received_at_ns, Decision.REJECTED,
                                 "older_than_last_fix")
        if fix.t_ns > self.last_fix_ns:
            predicted = self._predict(fix.t_ns)
            result = self.reckoner.apply_fix(fix)
            if result.applied:
                odometer = predicted.distance_m if predicted is not None else 0.0
                self._applied(AppliedFix(own.source_id, own.loop_id, fix.t_ns, own.section_id, own.s_m, own.lane_id,
                                         odometer))
                out = replace(out, decision=Decision.ACCEPTED, reason="own_fix", fix_result=result)
            else:
                self.counters["fixes_rejected_by_reckoner"] += 1
                out = replace(out, reason=f"reckoner_{result.status.value}", fix_result=result)
        if out.decision is not Decision.ACCEPTED:
            key = f"own_fixes_rejected.{out.reason}"
            self.counters[key] = self.counters.get(key, 0) + 1
            self._on_not_accepted()
        self._outcomes.append(out)

    def _applied(self, fix: AppliedFix) -> None:
        self.last_fix_ns = fix.t_ns
        if self.paper:
            cur = self.reckoner.state()
            fix = replace(fix, odometer_m=cur.distance_m if cur is not None else fix.odometer_m)
        known_loop = True
        try:
            self.index.loop(fix.loop_id)
        except LookupError:
            known_loop = False  # an own fix at a point that is no loop of the database
        self._last_loop = (fix.loop_id, fix.odometer_m) if known_loop else None
        self._on_applied(fix)

    def _closure(self, seed: _Pending) -> list[_Pending]:
        """The queued messages chained to ``seed``: each within the window of another member (time order)."""
        group = [seed]
        rest = [p for p in self._pending if p is not seed]
        grown = True
        while grown and rest:
            grown = False
            for q in list(rest):
                t_q = q.msg.actuate_time_ns
                if any(abs(t_q - m.msg.actuate_time_ns) <= max(q.window_ns, m.window_ns) for m in group):
                    group.append(q)
                    rest.remove(q)
                    grown = True
        return sorted(group, key=lambda p: p.msg.actuate_time_ns)

    def _predict(self, t_ns: int) -> ReckonedState | None:
        st = self.reckoner.state_at(t_ns)
        if st is not None:
            return st
        cur = self.reckoner.state()
        if cur is None:
            return None
        dt_s = (t_ns - cur.t_ns) * 1e-9
        if abs(dt_s) > self.config.association.max_extrapolation_s:
            return None
        return extrapolate(cur, dt_s)

    def _scale_error(self) -> float:
        return odometry_scale_error(self.config.association, self.reckoner.learned().sigma_speed_scale)

    def _odometry(self, msg: CalibrationMessage, state: ReckonedState | None,
                  scale_error: float | None = None) -> OdometryCheck | None:
        """The candidate's odometry-time signature since the last own loop fix, None when it does not apply
        (``scale_error``: the bound, when already known)."""
        assoc = self.config.association
        if not assoc.odometry_check or self._last_loop is None or state is None:
            return None
        loop_id, odometer_m = self._last_loop
        travelled = state.distance_m - odometer_m
        if travelled > assoc.odometry_max_distance_m:
            return None
        horizon = (assoc.odometry_max_distance_m * (1.0 + assoc.odometry_scale_error_max)
                   + assoc.odometry_slack_m + assoc.odometry_slack_m_per_rad * 2.0 * math.pi)
        paths = loop_paths(self.index, loop_id, horizon)  # memoised per database
        found = paths.to(msg.loop_id)
        if not found and not paths.complete:
            return None  # the search was cut short: unreachable is not proven
        return OdometryCheck(loop_id, travelled, found, self._scale_error() if scale_error is None else scale_error)

    def _candidate(self, msg: CalibrationMessage, fix: LoopFix, predicted: ReckonedState | None,
                   odometry: OdometryCheck | None) -> Candidate:
        lane = self.index.lane(msg.lane_id)
        others = tuple(
            (la.centre_offset_m - la.width_m / 2 - lane.centre_offset_m, la.centre_offset_m + la.width_m / 2
             - lane.centre_offset_m)
            for la in self.index.lanes_at(msg.section_id, msg.zone.start_s_m) if la.id != lane.id
        )
        return Candidate(msg, fix, predicted, lane.width_m, others, odometry)

    def _heading_evidence(self, msg: CalibrationMessage, speed: float | None) -> HeadingEvidence | None:
        """Before the first fix: evidence from the reckoned heading's recent history that the car is not parallel
        to the lane at the loop (a lane change in progress: :func:`obu.fixes.heading_evidence`), else None."""
        rk = self.reckoner
        if not isinstance(rk, Reckoner) or rk.initialised or speed is None or speed <= 0.5:
            return None
        lp = rk.learned()
        lever_m = self.geometry.wheelbase_m + self.geometry.front_overhang_m
        bias = yaw_bias_sigma_rps(rk.config.yaw_source, speed, self.geometry.wheelbase_m,
                                  lp.sigma_steering_offset_rad, lp.sigma_yaw_rate_bias_rps)
        return heading_evidence(rk.state_at, msg.actuate_time_ns, bias, self.config.fixes,
                                on_section_s=(msg.zone.start_s_m - lever_m) / speed)

    def _decide(self, group: list[_Pending], unsettled: set[int]) -> None:
        cfg = self.config
        acquiring = not self.reckoner.initialised
        scale_error = self._scale_error() if not acquiring and self._last_loop is not None else None
        cands: list[Candidate] = []
        for p in group:
            predicted = self._predict(p.msg.actuate_time_ns)
            speed = None if predicted is None else abs(predicted.speed_mps)
            fix = build_fix(self.index, p.msg, self.geometry, speed_mps=speed, config=cfg.fixes,
                            evidence=self._heading_evidence(p.msg, speed))
            if predicted is not None and abs(predicted.yaw_rate_rps) > cfg.turning_yaw_rate_rps:
                # still turning at the loop (e.g. just out of an intersection): the fix's "parallel to the lane"
                # assumption does not hold, its heading says little
                fix = replace(fix, sigma_heading_rad=max(fix.sigma_heading_rad, cfg.turning_heading_sigma_rad))
            odometry = None if acquiring else self._odometry(p.msg, predicted, scale_error)
            cands.append(self._candidate(p.msg, fix, predicted, odometry))
        gates = [gate(c, self.geometry, cfg.association, acquiring=acquiring) for c in cands]
        recent = self._recent
        while recent and recent[0][0] < self._now_ns - _RECENT_NS:
            recent.popleft()
        decisions = decide(gates)
        for k, (p, g) in enumerate(zip(group, gates, strict=True)):
            if decisions[k][0] is Decision.ACCEPTED and p.capped:
                decisions[k] = (Decision.AMBIGUOUS, "rival_window_too_long")
                continue
            t_p = p.msg.actuate_time_ns
            # the same rule as decide(): a strong candidate competes with strong ones, a weak one with any in the gate
            if decisions[k][0] is Decision.ACCEPTED and any(
                    abs(t_p - t_r) <= max(p.window_ns, w_r) and (strong or not g.strong)
                    for _, t_r, w_r, strong in recent):
                decisions[k] = (Decision.AMBIGUOUS, "rival_decided_before")
        for p, g in zip(group, gates, strict=True):
            if g.in_gate and id(p) not in unsettled:
                recent.append((self._now_ns, p.msg.actuate_time_ns, p.window_ns, g.strong))
        for p, cand, g, (decision, reason) in zip(group, cands, gates, decisions, strict=True):
            if id(p) in unsettled:  # decided later, with what is known then
                continue
            if decision is not Decision.ACCEPTED:
                self._finish(p.msg, p.received_at_ns, decision, reason, gate_result=g)
                continue
            if cand.msg.actuate_time_ns <= self.last_fix_ns:
                self._finish(p.msg, p.received_at_ns, Decision.REJECTED, "older_than_last_fix", gate_result=g)
                continue
            result = self.reckoner.apply_fix(cand.fix)
            if not result.applied:
                self.counters["fixes_rejected_by_reckoner"] += 1
                self._finish(p.msg, p.received_at_ns, Decision.REJECTED, f"reckoner_{result.status.value}",
                             gate_result=g, fix_result=result)
                continue
            odometer = cand.predicted.distance_m if cand.predicted is not None else 0.0
            self._applied(AppliedFix(cand.msg.rsu_id, cand.msg.loop_id, cand.msg.actuate_time_ns, cand.msg.section_id,
                                     cand.msg.zone.start_s_m, cand.msg.lane_id, odometer))
            self._finish(p.msg, p.received_at_ns, Decision.ACCEPTED, reason, gate_result=g, fix_result=result)
