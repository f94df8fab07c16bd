"""From a calibration message to the loop fix the reckoner applies (pure: no I/O, no clock).

A calibration message says: the front of a vehicle entered the detection zone of loop ``loop_id`` (lane ``lane_id``
of section ``section_id``) at ``actuate_time_ns``. The fix is the point of the zone's entry edge
(``msg.zone.start_s_m`` along the section's reference line) at the **lane centre**, in the road database's local
metric frame (x east, y north, metres), with the road heading there (radians, counter-clockwise from +x).

Uncertainty model (1-sigma, each a :class:`FixConfig` value):

* **along** the lane: ``hypot(speed * timing_sigma, detection_edge_sigma)``.
  ``timing_sigma = hypot(scan_period / sqrt(12), jitter)``: the detector card samples the loop every
  ``detector_scan_period_s`` (10 ms, the paper's t_latency), so the actuation time is late by a uniform
  ``[0, period)`` (its mean ``period / 2`` is removed by moving the fix point that far downstream at the vehicle's
  speed) plus the clock jitter ``detector_jitter_s``. ``detection_edge_sigma_m``: an inductive loop does not
  detect the bumper exactly at the zone's painted edge; the field reaches out past the wire and a vehicle's metal
  mass (not the bumper plastic) is what detunes it, so detection happens some tens of centimetres before or after
  the edge depending on the vehicle's underbody height and the detector's sensitivity. We assume a zero-mean error
  (``detection_edge_bias_m`` = 0 by default: positive moves the detection point downstream) with
  ``detection_edge_sigma_m`` = 0.25 m.
* **across** the lane: where the vehicle is inside its lane. Uniform over the free width
  ``lane_width - vehicle_width`` would give ``(lane_w - veh_w) / sqrt(12)`` (0.49 m for a 3.5 m lane and a 1.8 m
  car); drivers keep closer to the centre (standard deviation of lateral position ~0.2-0.3 m), so the smaller of
  that and ``lane_keeping_sigma_m`` (0.25 m) is used, never below ``min_across_sigma_m``.
* **heading**: the vehicle is near-parallel to the lane at a loop (the paper: "not steering when passing a loop"):
  ``heading_sigma_rad``. Unless there is evidence of a lane change in progress (:func:`heading_evidence`): the
  reckoner's own heading (odometry frame before the first fix; its history of the last seconds) turned by
  ``change`` over one of the ``manoeuvre_lookbacks_s`` before the actuation, more than
  ``manoeuvre_evidence_sigmas`` times what lane keeping explains there (the weave ``manoeuvre_weave_sigma_rad``
  and the unlearned yaw-rate bias times the lookback). A driver keeping a lane before that turn was parallel to it,
  so the body at the loop is at ``change`` against the lane: the fix's heading is the lane's plus ``change``, with
  a sigma that also covers half of it (the change may have begun within the lookback). The change must begin on
  this road from a steady heading: the lookback within the time the body has been on the loop's section, the
  heading steady over the ``manoeuvre_steady_s`` before it (a turn out of an intersection, or the bend of a
  junction, is no lane change: the body ends it parallel to the new lane, not at the angle it turned by). A change
  beyond ``max_lane_change_heading_rad`` is a turn: the heading stays the lane's, its sigma widened to that bound.

:func:`check_message` validates that a message's section, loop, lane, RSU and zone agree with the database; a
mismatch raises :class:`FixError` whose ``code`` the tracker counts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from obu.reckoning.types import LoopFix, ReckonedState, YawSource, wrap_angle_rad
from obu.vehicle import VehicleGeometry
from protocol.calibration import CalibrationMessage
from road_db.index import RoadIndex
from road_db.models import Loop

__all__ = ["FixConfig", "FixError", "HeadingEvidence", "build_fix", "check_message", "fix_sigmas", "heading_evidence",
           "yaw_bias_sigma_rps"]


class FixConfig(BaseModel):
    """Loop detector and lane-keeping assumptions behind a fix's sigmas (SI units, 1-sigma values)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    detector_scan_period_s: float = Field(default=0.01, ge=0.0, le=1.0, description="detector card sampling period")
    detector_jitter_s: float = Field(default=0.002, ge=0.0, le=1.0, description="actuation time-stamp jitter")
    compensate_scan_delay: bool = Field(
        default=True, description="move the fix downstream by speed * period / 2 (the mean detection delay)"
    )
    detection_edge_sigma_m: float = Field(default=0.25, gt=0.0, le=5.0, description="where the loop detects a body")
    detection_edge_bias_m: float = Field(default=0.0, ge=-5.0, le=5.0, description="mean detection point past edge")
    lane_keeping_sigma_m: float = Field(default=0.25, gt=0.0, le=5.0, description="lateral position in the lane")
    min_across_sigma_m: float = Field(default=0.05, gt=0.0, le=5.0)
    heading_sigma_rad: float = Field(default=0.01, gt=0.0, le=1.0, description="vehicle vs lane heading at a loop")
    zone_tolerance_m: float = Field(default=0.05, gt=0.0, description="message zone vs database loop s, metres")
    default_speed_mps: float = Field(default=10.0, ge=0.0, le=100.0, description="speed when none is known")
    manoeuvre_lookbacks_s: tuple[float, ...] = Field(
        default=(0.5, 1.0, 1.5, 2.0), min_length=1, description="heading change before the loop over these")
    manoeuvre_weave_sigma_rad: float = Field(default=0.012, gt=0.0, le=0.5, description="lane keeping's own")
    manoeuvre_steady_s: float = Field(default=0.5, gt=0.0, le=5.0, description="heading steady this long before")
    manoeuvre_evidence_sigmas: float = Field(default=3.0, gt=0.0, le=20.0, description="a change beyond: evidence")
    max_lane_change_heading_rad: float = Field(default=0.2, gt=0.0, le=1.0, description="beyond: a turn")


class FixError(ValueError):
    """A calibration message that disagrees with the road database. ``code`` names the problem for counters:
    ``unknown_loop``, ``section_mismatch``, ``lane_mismatch``, ``rsu_mismatch``, ``zone_mismatch``."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def check_message(index: RoadIndex, msg: CalibrationMessage, config: FixConfig | None = None) -> Loop:
    """The database loop of ``msg`` after checking that the message agrees with it; raises :class:`FixError`."""
    cfg = config if config is not None else FixConfig()
    where = f"calibration {msg.sender_id}#{msg.seq} loop {msg.loop_id!r}"
    try:
        loop = index.loop(msg.loop_id)
    except LookupError:
        raise FixError("unknown_loop", f"{where}: loop is not in the road database") from None
    if loop.section_id != msg.section_id:
        raise FixError(
            "section_mismatch", f"{where}: section {msg.section_id!r}, the database says {loop.section_id!r}"
        )
    if loop.lane_id != msg.lane_id:
        raise FixError("lane_mismatch", f"{where}: lane {msg.lane_id!r}, the database says {loop.lane_id!r}")
    if loop.rsu_id != msg.rsu_id:
        raise FixError("rsu_mismatch", f"{where}: RSU {msg.rsu_id!r}, the database says {loop.rsu_id!r}")
    if abs(msg.zone.start_s_m - loop.s_m) > cfg.zone_tolerance_m:
        raise FixError(
            "zone_mismatch",
            f"{where}: zone starts at s={msg.zone.start_s_m} m, the database says {loop.s_m} m "
            f"(tolerance {cfg.zone_tolerance_m} m)",
        )
    return loop


def timing_sigma_s(config: FixConfig) -> float:
    """1-sigma error of the actuation time, seconds: uniform scan delay (after removing its mean) and jitter."""
    return math.hypot(config.detector_scan_period_s / math.sqrt(12.0), config.detector_jitter_s)


def fix_sigmas(
    config: FixConfig, speed_mps: float, lane_width_m: float, vehicle_width_m: float
) -> tuple[float, float, float]:
    """``(sigma_along_m, sigma_across_m, sigma_heading_rad)`` of a fix (see the module docstring)."""
    along = math.hypot(abs(speed_mps) * timing_sigma_s(config), config.detection_edge_sigma_m)
    free_m = max(lane_width_m - vehicle_width_m, 0.0)
    across = max(min(free_m / math.sqrt(12.0), config.lane_keeping_sigma_m), config.min_across_sigma_m)
    return along, across, config.heading_sigma_rad


@dataclass(frozen=True, slots=True)
class HeadingEvidence:
    """How the reckoned body heading turned before a loop: ``change_rad`` (at the actuation minus ``lookback_s``
    earlier, CCW +, the heading steady before that and the body on the loop's section since: it was parallel to the
    lane then, and is at ``change_rad`` against it now), and the 1-sigma ``sigma_rad`` of such a change while
    keeping a lane."""

    change_rad: float
    sigma_rad: float
    lookback_s: float

    @property
    def significance(self) -> float:
        return abs(self.change_rad) / self.sigma_rad


def yaw_bias_sigma_rps(source: YawSource, speed_mps: float, wheelbase_m: float, sigma_steering_offset_rad: float,
                       sigma_gyro_bias_rps: float) -> float:
    """1-sigma of the reckoned yaw rate's bias, rad/s: a steering offset at the road wheel turns the heading by
    ``speed / wheelbase`` per radian, a gyro bias directly (the fused source: the better of the two)."""
    steer = abs(speed_mps) * sigma_steering_offset_rad / wheelbase_m
    if source is YawSource.STEERING:
        return steer
    return sigma_gyro_bias_rps if source is YawSource.GYRO else min(steer, sigma_gyro_bias_rps)


def heading_evidence(state_at: Callable[[int], ReckonedState | None], t_ns: int, yaw_bias_sigma: float,
                     config: FixConfig | None = None, *, on_section_s: float = math.inf) -> HeadingEvidence | None:
    """The most significant anchored heading change of the reckoning before ``t_ns`` (see the module docstring),
    from ``state_at`` (the reckoner's past states, any frame). ``yaw_bias_sigma``: the 1-sigma of its yaw-rate bias,
    rad/s (:func:`yaw_bias_sigma_rps`); ``on_section_s``: how long before ``t_ns`` the body has been on the loop's
    section (its distance from the section start over the speed): a lookback reaches at most that far back (an
    earlier heading may be that of the road before: a junction, a bend), the steady span before it may reach
    further. None without the history or any anchored lookback."""
    cfg = config if config is not None else FixConfig()
    now = state_at(t_ns)
    if now is None:
        return None

    def sigma(span_s: float) -> float:
        return math.hypot(cfg.manoeuvre_weave_sigma_rad, yaw_bias_sigma * span_s)

    best: HeadingEvidence | None = None
    for lookback_s in cfg.manoeuvre_lookbacks_s:
        if lookback_s > on_section_s:
            continue
        t0 = t_ns - round(lookback_s * 1e9)
        before, prior = state_at(t0), state_at(t0 - round(cfg.manoeuvre_steady_s * 1e9))
        if before is None or prior is None:
            continue
        if abs(wrap_angle_rad(before.heading_rad - prior.heading_rad)) > (
                cfg.manoeuvre_evidence_sigmas * sigma(cfg.manoeuvre_steady_s)):
            continue  # not steady before: the end of a turn, not a change from lane keeping
        ev = HeadingEvidence(wrap_angle_rad(now.heading_rad - before.heading_rad), sigma(lookback_s), lookback_s)
        if best is None or ev.significance > best.significance:
            best = ev
    return best


def build_fix(
    index: RoadIndex,
    msg: CalibrationMessage,
    geometry: VehicleGeometry,
    *,
    speed_mps: float | None = None,
    config: FixConfig | None = None,
    evidence: HeadingEvidence | None = None,
) -> LoopFix:
    """The :class:`LoopFix` of a calibration message: front bumper centre on the zone's entry edge, lane centre.

    ``speed_mps`` is the vehicle's speed at the actuation time (the reckoned one); when None the message's own
    ``speed_mps`` (a speed trap) is used, else ``config.default_speed_mps``. ``evidence``: how the reckoned heading
    turned just before (:func:`heading_evidence`): a lane change in progress sets the heading against the lane (see
    the module docstring). Raises :class:`FixError` when the message disagrees with the database.
    """
    cfg = config if config is not None else FixConfig()
    check_message(index, msg, cfg)
    lane = index.lane(msg.lane_id)
    if speed_mps is None:
        speed_mps = msg.speed_mps if msg.speed_mps is not None else cfg.default_speed_mps
    s_m = msg.zone.start_s_m + cfg.detection_edge_bias_m
    if cfg.compensate_scan_delay:
        s_m += abs(speed_mps) * 0.5 * cfg.detector_scan_period_s
    pose = index.pose_at(msg.section_id, s_m, lane.centre_offset_m)
    along, across, heading = fix_sigmas(cfg, speed_mps, lane.width_m, geometry.width_m)
    body_h = pose.heading_rad
    if evidence is not None and evidence.significance > cfg.manoeuvre_evidence_sigmas:
        change = abs(evidence.change_rad)
        if change <= cfg.max_lane_change_heading_rad:
            # a lane change in progress, begun from lane keeping on this road: the body is at that angle
            body_h = wrap_angle_rad(body_h + evidence.change_rad)
            heading = math.hypot(heading, evidence.sigma_rad, 0.5 * change)
        else:  # turning: not parallel, at an angle not known
            heading = max(heading, cfg.max_lane_change_heading_rad)
    return LoopFix(
        t_ns=msg.actuate_time_ns,
        x_m=pose.x_m,
        y_m=pose.y_m,
        road_heading_rad=body_h,
        sigma_along_m=along,
        sigma_across_m=across,
        sigma_heading_rad=heading,
    )
