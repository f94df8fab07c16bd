"""The OBU's pure core: motion samples and calibration messages in, lane-level position reports out.

No I/O, no clock: every input carries its time (``MotionSample.t_ns``, the ``received_at_ns`` of a calibration,
the ``t_ns`` of a report), all on the OBU's one time base (ns, shared with the RSUs). The daemon and the offline
replay wire the same :class:`Tracker` to their sources.

Flow
----
* :meth:`Tracker.on_sample` feeds the reckoner (``ours``: :class:`obu.reckoning.ekf.Reckoner`; ``paper``:
  :class:`obu.reckoning.paper.PaperReckoner`).
* :meth:`Tracker.on_calibration` hands a message to the association queue (:mod:`obu.association_queue`): checked
  against the road database, duplicates dropped, queued until its rivals' window has passed and the samples have
  reached its actuation time, then decided (:mod:`obu.association`: position gate, lane, heading, and the
  odometry-time signature since the last own fix). Method ``ours`` applies an accepted crossing **at its actuation
  time** (the reckoner replays the samples since then); method ``paper`` decides at once and applies it **at
  arrival** (the paper's calibration steps 1-4), its association gate using the current state extrapolated back to
  the actuation time. Decided outcomes are collected; :meth:`Tracker.drain_outcomes` returns them.
* Method ``ours`` also uses the map between loops (:mod:`obu.map_aiding`): after each sample the
  :class:`~obu.map_aiding.MapAider` may apply a lane-keeping pseudo-measurement (suspended during lane changes and
  in intersections). A fix taken while the vehicle still turns (reckoned yaw rate above ``turning_yaw_rate_rps``)
  gets a wide heading sigma: the "parallel to the lane at a loop" assumption does not hold there.
* :meth:`Tracker.set_start_pose` gives the OBU a start pose (association ``acquire = "pose"``).
* :meth:`Tracker.on_own_fix` (evaluation only, never called by the daemon): a :class:`LoopFix` known to be this
  vehicle's own and already built, e.g. a driving simulator's virtual calibration point (the vehicle's exact pose).
  It skips the message checks, the association and the turning-heading widening, and is applied with the timing of
  an accepted crossing (``ours``: at its time once the samples reach it; ``paper``: at once).
* :meth:`Tracker.report` map-matches the front bumper (:mod:`obu.matching`) and builds a
  :class:`protocol.position.PositionReport` (envelope: ``sender_id`` = the vehicle ID, ``seq`` +1 per report,
  ``sent_at_ns`` = the ``t_ns`` passed in). The state is extrapolated from the last sample to ``t_ns`` along its
  arc (at most ``stale_after_s``).

Status rules (:class:`TrackerConfig` holds the thresholds)
----------------------------------------------------------
* ``acquiring`` until the first accepted crossing (no map position: the reckoned pose is in an odometry frame);
* ``lost`` when no sample came for more than ``lost_after_s``, or the position is off the map, or the 1-sigma
  across the road exceeds ``lost_sigma_across_m`` or along it ``lost_sigma_along_m``: the report then claims no map
  position (section, lane, ``s``, stop line, lateral offset and lane confidence null: it goes out on the off-map
  key), only the reckoned ``x``/``y`` with their sigmas;
* ``degraded`` when the 1-sigma across the road is ``tracking_sigma_across_m`` or more (no longer lane-level), or
  inputs are stale (no sample for more than ``stale_after_s``, or the last sample flagged a stale steering angle or
  a gap);
* ``tracking`` otherwise.

With no sample for more than ``stale_after_s`` the position is held (not extrapolated further) and the motion is
unknown: ``speed_mps`` and ``yaw_rate_rps`` are null (flag ``can_timeout``); ``provenance.time_since_s`` counts to
the report's time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

from obu.association import AssociationConfig, Decision
from obu.association_queue import AppliedFix, AssociationQueue, CalibrationOutcome, extrapolate
from obu.fixes import FixConfig
from obu.map_aiding import MapAidConfig, MapAider
from obu.matching import MapMatcher, MatchConfig, front_bumper_cov, sigma_across_m, sigma_along_m
from obu.profile import VehicleProfile
from obu.reckoning.ekf import Reckoner
from obu.reckoning.paper import PaperReckoner
from obu.reckoning.types import LearnedParams, LoopFix, ReckonedState, ReckonerConfig
from obu.sample import FLAG_GAP, FLAG_STALE_STEERING, MotionSample
from protocol.calibration import CalibrationMessage
from protocol.position import ErrorEllipse, PositionFlag, PositionReport, PositionStatus, Provenance
from road_db.index import RoadIndex

__all__ = ["CalibrationOutcome", "Method", "Tracker", "TrackerConfig"]


class Method(StrEnum):
    OURS = "ours"
    PAPER = "paper"


class TrackerConfig(BaseModel):
    """Everything the OBU core is tuned by (SI units). Status thresholds: see the module docstring."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    fixes: FixConfig = FixConfig()
    association: AssociationConfig = AssociationConfig()
    matching: MatchConfig = MatchConfig()
    reckoner: ReckonerConfig = ReckonerConfig()
    map_aid: MapAidConfig = MapAidConfig()
    tracking_sigma_across_m: float = Field(default=0.5, gt=0.0, description="lane-level: below this across")
    lost_sigma_across_m: float = Field(default=3.0, gt=0.0)
    lost_sigma_along_m: float = Field(default=50.0, gt=0.0)
    stale_after_s: float = Field(default=0.5, gt=0.0, description="no sample for longer: degraded (and no more "
                                 "extrapolation)")
    lost_after_s: float = Field(default=3.0, gt=0.0, description="no sample for longer: lost")
    ambiguous_lane_below: float = Field(default=0.6, ge=0.0, le=1.0, description="flag ambiguous_lane below")
    duplicate_memory: int = Field(default=1024, ge=1, description="recent crossings remembered to drop re-sends")
    max_pending: int = Field(default=64, ge=1, description="queued calibrations; older ones are dropped beyond")
    turning_yaw_rate_rps: float = Field(default=0.05, gt=0.0, description="turning faster at a loop: the fix's "
                                        "heading is widened to turning_heading_sigma_rad")
    turning_heading_sigma_rad: float = Field(default=0.15, gt=0.0, le=1.0)


@dataclass(frozen=True, slots=True)
class _Provenance:
    rsu_id: str
    loop_id: str
    actuate_time_ns: int
    odometer_m: float


def _ellipse(cov: tuple[float, float, float]) -> ErrorEllipse:
    xx, xy, yy = cov
    mean = 0.5 * (xx + yy)
    r = math.hypot(0.5 * (xx - yy), xy)
    major = math.sqrt(max(mean + r, 0.0))
    minor = min(math.sqrt(max(mean - r, 0.0)), major)
    orient = 0.5 * math.atan2(2.0 * xy, xx - yy) % math.pi
    return ErrorEllipse(semi_major_m=major, semi_minor_m=minor, orientation_rad=orient if orient < math.pi else 0.0)


class Tracker:
    """One vehicle's OBU core (see the module docstring). Not thread-safe: feed it from one thread."""

    def __init__(
        self,
        index: RoadIndex,
        profile: VehicleProfile,
        method: Method | str = Method.OURS,
        vehicle_id: str = "vehicle",
        config: TrackerConfig | None = None,
        params: LearnedParams | None = None,
    ) -> None:
        self.index = index
        self.profile = profile
        self.geometry = profile.geometry
        self.method = Method(method)
        self.vehicle_id = vehicle_id
        self.config = config if config is not None else TrackerConfig()
        self.counters: dict[str, int] = dict.fromkeys(
            ("samples", "samples_stale_steering", "samples_gap", "calibrations_received", "calibrations_accepted",
             "calibrations_rejected", "calibrations_ambiguous", "bad_messages", "duplicates", "fixes_applied",
             "fixes_rejected_by_reckoner", "pending_dropped", "reports", "own_fixes", "time_line_restarts"), 0)
        self._seq = 0
        self._carried_outcomes: list[CalibrationOutcome] = []  # decided before a time-line restart, not drained
        self._build_core(params)

    def _build_core(self, params: LearnedParams | None) -> None:
        """The reckoner, matcher, map aiding and association queue, and the time-line state, all new (the counters
        and the report numbering are kept)."""
        cfg = self.config
        self._reckoner: Reckoner | PaperReckoner
        if self.method is Method.OURS:
            self._reckoner = Reckoner(self.geometry, cfg.reckoner, params)
        else:
            self._reckoner = PaperReckoner(self.geometry)
        self._matcher = MapMatcher(self.index, cfg.matching)
        self._aider: MapAider | None = None
        if self.method is Method.OURS and cfg.map_aid.enabled:
            self._aider = MapAider(self.index, self.geometry, cfg.map_aid)
        self._calibrated = False
        self._now_ns = -1
        self._last_sample_ns: int | None = None
        self._last_flags = 0
        self._provenance: _Provenance | None = None
        self._report_flags: set[str] = set()
        self._queue = AssociationQueue(self.index, self.geometry, self._reckoner, cfg, self.counters,
                                       paper=self.method is Method.PAPER, on_applied=self._applied,
                                       on_not_accepted=self._flag_not_accepted)

    # -- inputs --------------------------------------------------------------------------------------------------
    def on_sample(self, sample: MotionSample) -> None:
        """Feed one motion sample (time order)."""
        self._reckoner.step(sample)
        if self._aider is not None and isinstance(self._reckoner, Reckoner):
            self._aider.step(self._reckoner, self._matcher)
        self.counters["samples"] += 1
        if sample.flags & FLAG_STALE_STEERING:
            self.counters["samples_stale_steering"] += 1
        if sample.flags & FLAG_GAP:
            self.counters["samples_gap"] += 1
        if self._last_sample_ns is None or sample.t_ns > self._last_sample_ns:
            self._last_sample_ns = sample.t_ns
            self._last_flags = sample.flags
        self._advance_time(sample.t_ns)

    def on_calibration(self, msg: CalibrationMessage, received_at_ns: int) -> CalibrationOutcome:
        """Take a calibration message received at ``received_at_ns``. Returns its outcome: ``pending`` while it
        waits (the final one then comes from :meth:`drain_outcomes`), else the decision."""
        self.counters["calibrations_received"] += 1
        self._advance_time(received_at_ns, process=False)
        queue = self._queue
        done = queue.offer(msg, received_at_ns)
        if done is not None:
            return done
        before = queue.decided
        self._process()
        out = queue.take_outcome(msg, before)
        if out is not None:
            return out
        return CalibrationOutcome(msg.rsu_id, msg.loop_id, msg.actuate_time_ns, received_at_ns, Decision.PENDING,
                                  "waiting")

    def on_own_fix(self, fix: LoopFix, received_at_ns: int, *, section_id: str, s_m: float, lane_id: str | None,
                   source_id: str, loop_id: str) -> None:
        """Take a fix known to be this vehicle's own, received at ``received_at_ns`` (evaluation entry point: the
        daemon and the replay never call it; they take :class:`CalibrationMessage` s through :meth:`on_calibration`).

        ``fix`` is used as given: front bumper centre ``(x_m, y_m)`` in the local frame at ``fix.t_ns``, with
        ``road_heading_rad`` the vehicle heading there, and its sigmas. A driving simulator's virtual calibration
        point gives the vehicle's exact pose with the simulator's resolution as sigmas; method ``paper`` then
        applies its calibration steps 2-3 (x = v * t_latency, y = 0, omega = 0) in the frame of that pose. No
        message check, no association, no turning-heading widening. Timing as an accepted crossing: ``ours``
        applies it at ``fix.t_ns`` once the samples have reached that time (or ``max_wait_s`` after arrival),
        ``paper`` at once. ``section_id``, ``s_m`` (m) and ``lane_id`` seed the map matcher as a crossing's loop
        does. Its outcome comes from :meth:`drain_outcomes` (``rsu_id`` = ``source_id``, ``loop_id``,
        ``actuate_time_ns`` = ``fix.t_ns``): ``accepted`` (reason ``own_fix``) or ``rejected``."""
        try:
            self.index.section(section_id)
            if lane_id is not None:
                self.index.lane(lane_id)
        except LookupError as exc:
            raise ValueError(f"Tracker.on_own_fix: {exc} (fix at t_ns={fix.t_ns}, loop {loop_id!r})") from None
        if not math.isfinite(s_m):
            raise ValueError(f"Tracker.on_own_fix: s_m must be finite, got {s_m!r} (fix at t_ns={fix.t_ns})")
        self.counters["own_fixes"] += 1
        self._advance_time(received_at_ns, process=False)
        self._queue.offer_own(fix, received_at_ns, section_id=section_id, s_m=s_m, lane_id=lane_id,
                              source_id=source_id, loop_id=loop_id)
        self._process()

    def restart_time_line(self, t_ns: int) -> None:
        """The time line stepped back to ``t_ns`` (the receive clock was set back: the sample flag
        :data:`obu.sample.FLAG_TIME_STEP`); call it before that sample. Every time held so far is on the old line,
        so the core starts afresh on the new one; method ``ours`` keeps its learned parameters and its pose as a
        start pose (rear-axle centre, heading, sigmas from its covariance, along the heading widened by the speed
        times the profile's gap limit: the time between the two lines' samples is unknown), so that the next
        crossing is gated on it. Reports are ``acquiring`` until a crossing is accepted; the first carries the flag
        ``time_line_restarted``. Calibrations still queued are decided first on the old line as at the end of a
        replay (:meth:`flush`: one the old samples cannot decide is rejected ``undecided_at_end``), so every
        message still has its one outcome; the counters go on."""
        self.flush(self._now_ns)
        self._carried_outcomes += self._queue.drain()
        old = self._reckoner
        st = old.state() if isinstance(old, Reckoner) and old.initialised else None
        params = old.learned() if isinstance(old, Reckoner) else None
        aid_counters = dict(self._aider.counters) if self._aider is not None else {}
        if self._aider is not None:
            self.counters.update(aid_counters)
        self.counters["time_line_restarts"] += 1
        flags = self._report_flags  # not reported yet (the flush's rejections among them)
        self._build_core(params)
        if self._aider is not None:
            self._aider.counters.update(aid_counters)
        self._report_flags = flags | {"time_line_restarted"}
        if st is None:
            return
        c, s = math.cos(st.heading_rad), math.sin(st.heading_rad)
        xx, xy, _, _, yy, _, _, _, hh = st.cov_xy_h
        var_along = c * c * xx + 2.0 * c * s * xy + s * s * yy
        var_across = s * s * xx - 2.0 * c * s * xy + c * c * yy
        unknown_m = abs(st.speed_mps) * self.profile.limits.gap_limit_s
        self.set_start_pose(t_ns, st.x_m, st.y_m, st.heading_rad,
                            sigma_along_m=math.sqrt(max(var_along, 0.0) + unknown_m**2 + 1e-6),
                            sigma_across_m=math.sqrt(max(var_across, 0.0) + 1e-6),
                            sigma_heading_rad=math.sqrt(max(hh, 0.0) + 1e-8))

    def drain_outcomes(self) -> list[CalibrationOutcome]:
        """The outcomes decided since the last call (every message ends up here exactly once, duplicates too)."""
        if self._carried_outcomes:
            carried, self._carried_outcomes = self._carried_outcomes, []
            return carried + self._queue.drain()
        return self._queue.drain()

    def flush(self, t_ns: int) -> None:
        """Decide every queued calibration now (end of a replay): time advances to ``t_ns``, waits end. A group
        whose decision window reaches past the last motion sample is rejected as ``undecided_at_end``."""
        self._advance_time(t_ns, process=False)
        if self._aider is not None:
            self.counters.update(self._aider.counters)
        self._queue.flush(self._now_ns, self._last_sample_ns)

    @property
    def pending(self) -> int:
        """Calibration messages waiting for a decision."""
        return self._queue.pending

    @property
    def calibrated(self) -> bool:
        """True once a crossing has been accepted and applied (the pose is calibrated in the map frame)."""
        return self._calibrated

    def set_start_pose(self, t_ns: int, x_m: float, y_m: float, heading_rad: float, *, sigma_along_m: float,
                       sigma_across_m: float, sigma_heading_rad: float) -> None:
        """A start pose known from elsewhere (method ``ours`` only): rear-axle centre in the map frame, heading,
        1-sigma along / across the heading and of the heading. The reckoner starts from it, so crossings are gated
        on the reckoned position from the first one on (association ``acquire = "pose"``); reports stay
        ``acquiring`` until a crossing is accepted. ``t_ns`` is when the pose held (the reckoner takes it at its
        current time: call it before the first sample, or at a sample's time)."""
        if not isinstance(self._reckoner, Reckoner):
            raise ValueError("Tracker.set_start_pose: the paper's method has no covariance to hold a start pose")
        self._advance_time(t_ns, process=False)
        self._reckoner.set_pose(x_m, y_m, heading_rad, sigma_along_m=sigma_along_m, sigma_across_m=sigma_across_m,
                                sigma_heading_rad=sigma_heading_rad)
        self._queue.start_pose_set()

    def learned(self) -> LearnedParams:
        """The reckoner's learned parameters (persist them for the next trip)."""
        return self._reckoner.learned()

    # -- association (obu.association_queue) ---------------------------------------------------------------------
    def _flag_not_accepted(self) -> None:
        self._report_flags.add(PositionFlag.CALIBRATION_REJECTED.value)

    def _advance_time(self, t_ns: int, *, process: bool = True) -> None:
        if t_ns > self._now_ns:
            self._now_ns = t_ns
        if process and self._queue.busy:
            self._process()

    def _process(self) -> None:
        self._queue.process(self._now_ns, self._last_sample_ns)

    def _applied(self, fix: AppliedFix) -> None:
        """Bookkeeping after the reckoner applied a fix: calibrated, provenance, matcher hint, aider reset."""
        self.counters["fixes_applied"] += 1
        self._calibrated = True
        self._provenance = _Provenance(fix.rsu_id, fix.loop_id, fix.t_ns, fix.odometer_m)
        self._matcher.set_hint(fix.section_id, fix.s_m, fix.lane_id, fix.t_ns)
        if self._aider is not None:
            self._aider.reset()
        self._report_flags.add(PositionFlag.CALIBRATED.value)

    # -- output --------------------------------------------------------------------------------------------------
    def report(self, t_ns: int, *, seq: int | None = None) -> PositionReport:
        """The position report at ``t_ns`` (also decides queued calibrations whose time has come).

        ``seq`` is the envelope's ``seq`` when the caller numbers its messages itself (the daemon: one counter for
        all it sends); by default the tracker's own count of reports (which advances either way)."""
        self._advance_time(t_ns)
        if self._aider is not None:
            self.counters.update(self._aider.counters)
        cfg = self.config
        flags = self._report_flags
        self._report_flags = set()
        if seq is None:
            seq = self._seq
        self._seq += 1
        self.counters["reports"] += 1
        vid = self.vehicle_id
        st = self._reckoner.state()
        since_s = math.inf if self._last_sample_ns is None else (t_ns - self._last_sample_ns) * 1e-9
        if since_s > cfg.stale_after_s:
            flags.add(PositionFlag.CAN_TIMEOUT.value)
        if self._last_flags & FLAG_STALE_STEERING:
            flags.add(PositionFlag.STALE_STEERING.value)
        if self._last_flags & FLAG_GAP:
            flags.add(PositionFlag.GAP.value)
        if st is None:
            return PositionReport(sender_id=vid, seq=seq, sent_at_ns=t_ns, vehicle_id=vid, t_ns=t_ns,
                                   status=PositionStatus.ACQUIRING, flags=tuple(flags))
        dt_s = (t_ns - st.t_ns) * 1e-9
        st = extrapolate(st, min(max(dt_s, 0.0), cfg.stale_after_s))
        speed: float | None = None
        yaw_rate: float | None = None
        if since_s <= cfg.stale_after_s:  # else the motion is not known (the position is held where it was)
            speed = min(abs(st.speed_mps), 200.0)
            yaw_rate = min(max(st.yaw_rate_rps, -100.0), 100.0)
            if st.speed_mps < 0.0:
                flags.add(PositionFlag.REVERSING.value)
        if not self._calibrated:
            return PositionReport(sender_id=vid, seq=seq, sent_at_ns=t_ns, vehicle_id=vid, t_ns=t_ns,
                                   status=PositionStatus.ACQUIRING, speed_mps=speed, yaw_rate_rps=yaw_rate,
                                   flags=tuple(flags))
        return self._positioned(st, t_ns, seq, since_s, flags, speed, yaw_rate)

    def _positioned(self, st: ReckonedState, t_ns: int, seq: int, since_s: float, flags: set[str],
                    speed: float | None, yaw_rate: float | None) -> PositionReport:
        cfg = self.config
        # the front bumper and its covariance once, for the match (MapMatcher.match computes them so) and the report
        x_m, y_m = st.front_bumper_xy(self.geometry)
        cov = front_bumper_cov(st, self.geometry)
        m = self._matcher.match_point(st.t_ns, x_m, y_m, st.heading_rad, cov)
        road_h = m.road_heading_rad if m.road_heading_rad is not None else st.heading_rad
        sig_along, sig_across = sigma_along_m(cov, road_h), sigma_across_m(cov, road_h)
        stale = since_s > cfg.stale_after_s or bool(self._last_flags & (FLAG_STALE_STEERING | FLAG_GAP))
        if (since_s > cfg.lost_after_s or m.off_map or sig_across > cfg.lost_sigma_across_m
                or sig_along > cfg.lost_sigma_along_m):
            status = PositionStatus.LOST
        elif sig_across >= cfg.tracking_sigma_across_m or stale:
            status = PositionStatus.DEGRADED
        else:
            status = PositionStatus.TRACKING
        if m.off_map:
            flags.add(PositionFlag.OFF_MAP.value)
        lost = status is PositionStatus.LOST  # no map position claimed: published on no section
        if m.in_intersection and not lost:
            flags.add(PositionFlag.IN_INTERSECTION.value)
        if m.lane_confidence is not None and m.lane_confidence < cfg.ambiguous_lane_below and not lost:
            flags.add(PositionFlag.AMBIGUOUS_LANE.value)
        if m.lane_id is not None and m.in_lane_probability < 0.5 and not lost:
            flags.add(PositionFlag.OFF_LANE.value)
        prov = None
        if self._provenance is not None:
            p = self._provenance
            prov = Provenance(rsu_id=p.rsu_id, loop_id=p.loop_id, actuate_time_ns=p.actuate_time_ns,
                              distance_since_m=max(st.distance_m - p.odometer_m, 0.0),
                              time_since_s=max((t_ns - p.actuate_time_ns) * 1e-9, 0.0))
        geo = self.index.to_geodetic(x_m, y_m)
        lateral = None if m.lateral_offset_m is None or lost else min(max(m.lateral_offset_m, -100.0), 100.0)
        confidence = None if m.lane_confidence is None or lost else min(max(m.lane_confidence, 0.0), 1.0)
        vid = self.vehicle_id
        return PositionReport(
            sender_id=vid,
            seq=seq,
            sent_at_ns=t_ns,
            vehicle_id=vid,
            t_ns=t_ns,
            status=status,
            section_id=None if lost else m.section_id,
            lane_id=None if lost else m.lane_id,
            s_m=None if m.s_m is None or lost else max(m.s_m, 0.0),
            distance_to_stop_line_m=None if lost else m.distance_to_stop_line_m,
            lateral_offset_m=lateral,
            x_m=x_m,
            y_m=y_m,
            lat_deg=None if geo is None else geo[0],
            lon_deg=None if geo is None else geo[1],
            heading_rad=st.heading_rad,
            speed_mps=speed,
            yaw_rate_rps=yaw_rate,
            sigma_along_m=sig_along,
            sigma_across_m=sig_across,
            error_ellipse=_ellipse(cov),
            lane_confidence=confidence,
            provenance=prov,
            flags=tuple(flags),
        )
