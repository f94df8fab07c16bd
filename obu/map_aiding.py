"""Map aiding between loops: the lane geometry as a measurement (pure: no I/O, no clock; time is passed in).

Beyond the paper. Between two loops the reckoned pose drifts (steering offset, understeer, gyro bias, slip), and
nothing but the next loop corrects it. Yet a vehicle that keeps its lane is, most of the time, near the centre of
that lane and parallel to it: the road database is a measurement. :class:`MapAider` turns that into
**lane-keeping pseudo-measurements** applied through :meth:`obu.reckoning.ekf.Reckoner.update_pose`:

* lateral: the front bumper centre lies on the matched lane's centre line, ``N(0, sigma_lat^2)``;
* heading: the body is parallel to the lane, ``N(lane heading, sigma_heading^2)``; the lane heading is taken at
  the middle of the body (``lever / 2`` behind the bumper: on a curve the body is a chord, not the tangent at the
  bumper).

Through the filter's correlations these also observe the steering offset, the understeer gradient and the gyro
bias between loops (a heading that keeps drifting against the lane is a parameter error).

Assumptions (stated, each a :class:`MapAidConfig` value)
--------------------------------------------------------
* **Lane-keeping driver**: outside manoeuvres the lateral position in the lane has a standard deviation of
  ``lane_keeping_sigma_m`` (drivers' SDLP is 0.2-0.35 m; 0.3 m) and the body heading deviates from the lane by the
  weaving's lateral speed ``weaving_speed_sigma_mps`` (~0.2 m/s) over the speed.
* **Weaving is correlated in time**: in-lane position wanders slowly (dominant frequencies below 0.1-0.2 Hz), a
  correlation time ``weaving_corr_s`` ~2 s for the position (``heading_corr_s`` ~1 s for the heading). Successive
  pseudo-measurements ``dt`` apart therefore are not independent: treated as AR(1) with
  ``rho = exp(-dt / tau)``, N of them carry the information of ``N (1 - rho) / (1 + rho)`` independent ones, so
  each one's variance is inflated by ``(1 + rho) / (1 - rho)``. The rate (``update_period_s`` 0.5 s, 2 Hz) then
  only sets how promptly drift is corrected, not how much the filter believes the map: at 2 Hz with tau = 2 s each
  lateral measurement has sigma 0.85 m, i.e. one 0.3 m measurement's worth every ~4 s. (Applying 0.3 m at 2 Hz as
  if independent would make the filter 8 times overconfident.) No update is made unless the vehicle moved at
  least ``min_distance_m`` since the last one and drives faster than ``min_speed_mps`` (at a standstill the
  weaving does not change: repeated measurements would be the same sample).
* **Or the offset as a filter state** (``lane_model="gauss_markov"``): the driver's offset in the lane is the
  reckoner's Gauss-Markov state (:meth:`obu.reckoning.ekf.Reckoner.update_lane_keeping`: stationary sigma
  ``hypot(lane_keeping_sigma_m, map_sigma_m)``, correlation time ``weaving_corr_s``, white part
  ``lane_white_sigma_m``), restarted whenever the previous check did not apply a measurement (a manoeuvre, a
  suspension, off the lanes, a rejection, a loop fix). The exact treatment of correlated measurement noise rather
  than its white approximation; measured on the paper's lane-change and turning rows (``cvis eval paper``, seeds
  0-2) it is no better than the inflation (lane-change MAE y 0.117 / 0.116 m against 0.102 / 0.108 m with perfect
  / realistic sensors): what limits both is the driver's wander itself (the aiding cannot tell where in the lane
  the car is better than the SDLP, and the reckoner's own noise model, made for real roads, trusts the map over
  its 100 m drift). So the inflation stays the default.
* **Map accuracy**: the lane centre lines are known to ``map_sigma_m`` (0.1 m, relative accuracy of a surveyed
  lane-level map) and their headings to ``map_heading_sigma_rad``; added to each measurement's variance (not
  inflated: a survey error is even more correlated, but 0.1 m is well below the weaving).
* **Where it applies**: on a section only (inside an intersection box the path is a driver's choice, not a lane:
  suspended), with the lane resolved (matcher confidence >= ``min_lane_confidence`` and the 1-sigma across the
  road <= ``max_sigma_across_m``, so that the constraint does not lock onto a neighbour lane), and gated
  (Mahalanobis distance <= ``gate_mahalanobis``; a rejected measurement suspends the aiding like a manoeuvre).

Lane changes (and other manoeuvres) must not be pulled back to the old lane. Every ``check_period_s`` the aider
compares the reckoned pose with the matched lane: a **manoeuvre** is a heading against the lane that departs from
the lane-keeping reference by more than ``manoeuvre_heading_rad`` (a 3.5 m change over 3-6 s reaches 0.05-0.15 rad;
lane keeping stays within ~0.01 rad), a yaw rate against the road beyond ``manoeuvre_yaw_rate_rps``, or the matcher
switching lanes. The lane-keeping reference is a slow average (``heading_ref_s``) of the heading against the lane
outside manoeuvres; after a loop fix it starts at zero (the fix set the body parallel to the lane), never at the
first heading seen (which may be that of a lane change in progress: every later check would then differ from it and
the manoeuvre would never end). The aiding is suspended until ``settle_s`` after the last check that saw a
manoeuvre (one episode, however often it re-triggers while settling): the change is reckoned from the steering
alone (accurate over seconds), and the constraint resumes on the nearest lane, whichever the vehicle ends in.

A manoeuvre also ends when it has the signature of a **completed lane change**, told from heading drift by the
lateral displacement against the lane rather than by the heading alone: moved at least ``lane_change_fraction`` of
a lane width across since the episode began, yaw rate back within lane keeping, heading against the lane steady
(range <= ``steady_heading_rad`` over ``steady_s``). The heading left against the lane is then the reckoning's own
error (a fix made during the change, an unlearned steering offset): the reference is re-based on it and the
lateral measurement corrects it. A manoeuvre lasting beyond ``max_manoeuvre_s`` is drift, not a manoeuvre, and is
treated the same way.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from obu.matching import MapMatcher
from obu.reckoning.ekf import Reckoner
from obu.reckoning.types import wrap_angle_rad
from obu.vehicle import VehicleGeometry
from road_db.index import RoadIndex

__all__ = ["AidOutcome", "MapAidConfig", "MapAider"]


class MapAidConfig(BaseModel):
    """Map-aiding assumptions and thresholds (SI units, 1-sigma values; see the module docstring)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = True
    lane_model: Literal["gauss_markov", "inflated"] = Field(
        default="inflated", description="the driver's offset in the lane: inflated white noise, or a filter state")
    lane_white_sigma_m: float = Field(default=0.05, gt=0.0, le=1.0,
                                      description="gauss_markov: white part of each lateral measurement")
    check_period_s: float = Field(default=0.1, gt=0.0, le=10.0, description="manoeuvre checks this often")
    update_period_s: float = Field(default=0.5, gt=0.0, le=60.0, description="pseudo-measurements this often")
    min_distance_m: float = Field(default=2.0, ge=0.0, description="and at least this far apart")
    min_speed_mps: float = Field(default=2.0, ge=0.0)
    lane_keeping_sigma_m: float = Field(default=0.25, gt=0.0, le=2.0, description="lateral position in the lane")
    weaving_corr_s: float = Field(default=5.0, gt=0.0, le=60.0, description="its correlation time")
    weaving_speed_sigma_mps: float = Field(default=0.15, gt=0.0, le=2.0, description="lateral speed of weaving")
    heading_corr_s: float = Field(default=1.0, gt=0.0, le=60.0, description="correlation time of its heading")
    min_heading_sigma_rad: float = Field(default=0.005, gt=0.0, le=0.5)
    max_heading_sigma_rad: float = Field(default=0.1, gt=0.0, le=1.0)
    map_sigma_m: float = Field(default=0.1, ge=0.0, le=2.0, description="lane centre line accuracy")
    map_heading_sigma_rad: float = Field(default=0.003, ge=0.0, le=0.5)
    min_lane_probability: float = Field(default=0.9, ge=0.0, le=1.0, description="matcher's lane posterior")
    max_sigma_across_m: float = Field(default=3.5, gt=0.0, description="lane not resolved beyond: no aiding")
    gate_mahalanobis: float = Field(default=3.0, gt=0.0)
    reject_inflation_m: float = Field(default=0.3, ge=0.0, le=10.0, description="pose sigma added on a rejection")
    reject_inflation_rad: float = Field(default=0.02, ge=0.0, le=1.0, description="heading sigma added on one")
    manoeuvre_heading_rad: float = Field(default=0.035, gt=0.0, le=1.0, description="heading change vs the lane")
    manoeuvre_yaw_rate_rps: float = Field(default=0.15, gt=0.0, le=2.0, description="yaw rate against the road")
    use_heading: bool = Field(default=False, description="also measure the heading (else the lateral offset only)")
    heading_ref_s: float = Field(default=6.0, gt=0.0, description="time constant of the lane-keeping heading")
    settle_s: float = Field(default=1.0, ge=0.0, le=60.0, description="suspended this long after a manoeuvre")
    max_manoeuvre_s: float = Field(default=8.0, gt=0.0, description="longer: drift, not a manoeuvre (resume)")
    lane_change_fraction: float = Field(default=0.85, gt=0.0, le=2.0,
                                        description="moved this many lane widths across: a lane change")
    steady_s: float = Field(default=1.0, gt=0.0, le=10.0, description="heading steady this long: manoeuvre over")
    steady_heading_rad: float = Field(default=0.02, gt=0.0, le=0.5, description="range of a steady heading")


@dataclass(frozen=True, slots=True)
class AidOutcome:
    """What one check did: ``kind`` is ``applied``, ``rejected`` (gate), ``manoeuvre``, ``suspended``,
    ``unavailable`` (off a section, lane not resolved), ``slow`` or ``waiting`` (not due yet); the innovations
    (measured minus predicted, NaN when not computed) are the lateral offset (m) and heading (rad)."""

    t_ns: int
    kind: str
    innovation_across_m: float = math.nan
    innovation_heading_rad: float = math.nan


def _inflation(dt_s: float, corr_s: float) -> float:
    """Variance factor (1 + rho) / (1 - rho) of AR(1) samples dt apart, rho = exp(-dt / tau)."""
    rho = math.exp(-max(dt_s, 1e-3) / corr_s)
    return (1.0 + rho) / (1.0 - rho)


class MapAider:
    """Lane-keeping pseudo-measurements for one vehicle's reckoner (see the module docstring)."""

    def __init__(self, index: RoadIndex, geometry: VehicleGeometry, config: MapAidConfig | None = None) -> None:
        self.index = index
        self.geometry = geometry
        self.config = cfg = config if config is not None else MapAidConfig()
        self._lever = geometry.wheelbase_m + geometry.front_overhang_m
        self._check_ns = round(cfg.check_period_s * 1e9)
        self._update_ns = round(cfg.update_period_s * 1e9)
        self._settle_ns = round(cfg.settle_s * 1e9)
        self._next_check_ns = -1
        self._last_check_ns = -1
        self._last_update_ns: int | None = None
        self._last_update_dist_m = -math.inf
        self._suspended_until_ns = -1
        self._last_lane: tuple[str, str] | None = None
        self._dh_ref: float | None = None
        self._manoeuvre_start_ns = -1
        self._manoeuvre_offset0_m = math.nan
        self._steady_ns = round(cfg.steady_s * 1e9)
        self._recent_dh: deque[tuple[int, float]] = deque()
        self._max_manoeuvre_ns = round(cfg.max_manoeuvre_s * 1e9)
        self._lane_kept = False  # gauss_markov: the last check applied a measurement (the offset state is current)
        self.counters: dict[str, int] = dict.fromkeys(
            ("aid_checks", "aid_applied", "aid_rejected", "aid_manoeuvres", "aid_unavailable", "aid_drift_resumes",
             "aid_lane_changes"), 0)

    def reset(self) -> None:
        """Forget the timing and manoeuvre state (e.g. after a loop fix moved the pose)."""
        self._last_lane = None
        # the fix set the body parallel to the lane: lane keeping is a zero heading against the lane (taking the
        # first heading seen instead would take a lane change in progress for lane keeping)
        self._dh_ref = 0.0
        self._suspended_until_ns = -1
        self._manoeuvre_start_ns = -1
        self._recent_dh.clear()
        self._lane_kept = False

    @property
    def suspended(self) -> bool:
        """True while a manoeuvre (or a rejected measurement) holds the aiding off (as of the last check)."""
        return self._last_check_ns < self._suspended_until_ns

    def _lane_change_complete(self, t_ns: int, offset_m: float, lane_id: str, abs_yaw_rate_rps: float) -> bool:
        """True when the manoeuvre under way has the signature of a completed lane change: the bumper moved at
        least ``lane_change_fraction`` of the lane width across the road since the manoeuvre began, the yaw rate
        against the road is back within lane keeping, and the heading against the lane has stayed within
        ``steady_heading_rad`` for ``steady_s`` (a heading still swinging back is a change not yet finished)."""
        cfg = self.config
        if self._manoeuvre_start_ns < 0 or not math.isfinite(self._manoeuvre_offset0_m):
            return False
        if abs_yaw_rate_rps > 0.5 * cfg.manoeuvre_yaw_rate_rps:
            return False
        width_m = self.index.lane(lane_id).width_m
        if abs(offset_m - self._manoeuvre_offset0_m) < cfg.lane_change_fraction * width_m:
            return False
        recent = self._recent_dh
        if not recent or t_ns - recent[0][0] < self._steady_ns - self._check_ns // 2:
            return False
        values = [v for _, v in recent]
        return max(values) - min(values) <= cfg.steady_heading_rad

    def step(self, reckoner: Reckoner, matcher: MapMatcher) -> AidOutcome | None:
        """Check (every ``check_period_s`` of reckoner time) and apply a pseudo-measurement when due. Call after
        each sample; returns None between checks."""
        t = reckoner.t_ns
        if t < self._next_check_ns or not reckoner.initialised:
            return None
        st = reckoner.state()
        if st is None:
            return None
        dt_check_s = (t - self._last_check_ns) * 1e-9 if self._last_check_ns >= 0 else 0.0
        self._next_check_ns = t + self._check_ns
        self._last_check_ns = t
        cfg = self.config
        self.counters["aid_checks"] += 1
        speed = abs(st.speed_mps)
        if speed < cfg.min_speed_mps:
            return AidOutcome(t, "slow")
        m = matcher.match(st, self.geometry)
        if (m.off_map or m.in_intersection or m.section_id is None or m.s_m is None or m.lane_id is None
                or m.lateral_offset_m is None or m.road_heading_rad is None):
            self.counters["aid_unavailable"] += 1
            self._last_lane = None
            self._dh_ref = None
            self._recent_dh.clear()
            self._lane_kept = False
            return AidOutcome(t, "unavailable")
        line = self.index.polyline(m.section_id)
        s_body = min(max(m.s_m - 0.5 * self._lever, 0.0), line.length_m)
        body_h = line.heading_at(s_body)
        dh = wrap_angle_rad(body_h - st.heading_rad)
        off = m.lateral_offset_m
        # manoeuvre: turning against the lane (yaw rate beyond the road's), a heading change against the lane
        # since lane keeping was last seen, or the matcher moving to another lane of the same section
        # (the smaller of the yaw rates against the road at the body's middle and at the bumper: where the
        # curvature changes, e.g. at a curve's start, the body turns somewhere between the two)
        r_body = st.yaw_rate_rps - st.speed_mps * line.curvature_at(s_body)
        r_front = st.yaw_rate_rps - st.speed_mps * line.curvature_at(min(max(m.s_m, 0.0), line.length_m))
        r_rel = r_body if abs(r_body) < abs(r_front) else r_front
        lane_key = (m.section_id, m.lane_id)
        switched = self._last_lane is not None and self._last_lane[0] == m.section_id and self._last_lane != lane_key
        self._last_lane = lane_key
        if self._dh_ref is None:
            self._dh_ref = dh
        manoeuvre = (abs(dh - self._dh_ref) > cfg.manoeuvre_heading_rad or abs(r_rel) > cfg.manoeuvre_yaw_rate_rps
                     or switched)
        self._recent_dh.append((t, dh))
        while self._recent_dh and self._recent_dh[0][0] < t - self._steady_ns:
            self._recent_dh.popleft()
        offset_m = m.offset_m if m.offset_m is not None else off
        if manoeuvre and self._manoeuvre_start_ns < 0:  # a new episode (not one still settling)
            self._manoeuvre_start_ns = t
            self._manoeuvre_offset0_m = offset_m
        if manoeuvre and not switched and self._lane_change_complete(t, offset_m, m.lane_id, abs(r_rel)):
            # moved about a lane width across and now steady again: the lane change is over, the vehicle is in
            # SOME lane (the nearest one). A heading against the lane that remains is the reckoning's heading error
            # (e.g. a fix made during the change, an unlearned steering offset): re-baseline and aid again
            self.counters["aid_lane_changes"] += 1
            self._dh_ref = dh
            self._suspended_until_ns = min(self._suspended_until_ns, t)
            manoeuvre = False
        if manoeuvre and t - self._manoeuvre_start_ns > self._max_manoeuvre_ns:
            # no lane change lasts this long: what looks like one is the reckoning drifting against the lane (e.g.
            # a steering offset learned wrong), which is what the map measurement is for: re-baseline and apply
            self.counters["aid_drift_resumes"] += 1
            self._dh_ref = dh
            self._suspended_until_ns = -1
            manoeuvre = False
        if manoeuvre:
            self.counters["aid_manoeuvres"] += 1
            self._suspended_until_ns = t + self._settle_ns
            self._lane_kept = False
            return AidOutcome(t, "manoeuvre", -off, dh)
        if t < self._suspended_until_ns:
            self._lane_kept = False
            return AidOutcome(t, "suspended", -off, dh)
        self._manoeuvre_start_ns = -1  # settled: the episode is over
        self._dh_ref += (dh - self._dh_ref) * min(1.0, dt_check_s / cfg.heading_ref_s)
        probability = dict(m.lane_probabilities).get(m.lane_id, 0.0)
        if m.sigma_across_m > cfg.max_sigma_across_m or probability < cfg.min_lane_probability:
            self.counters["aid_unavailable"] += 1
            self._lane_kept = False
            return AidOutcome(t, "unavailable", -off, dh)
        last = self._last_update_ns
        if last is not None and (t - last < self._update_ns or st.distance_m - self._last_update_dist_m
                                 < cfg.min_distance_m):
            return AidOutcome(t, "waiting", -off, dh)
        dt_s = 60.0 if last is None else (t - last) * 1e-9
        sig_lat = math.sqrt(cfg.lane_keeping_sigma_m**2 * _inflation(dt_s, cfg.weaving_corr_s) + cfg.map_sigma_m**2)
        sig_hw = min(max(cfg.weaving_speed_sigma_mps / speed, cfg.min_heading_sigma_rad), cfg.max_heading_sigma_rad)
        sig_head = math.sqrt(sig_hw**2 * _inflation(dt_s, cfg.heading_corr_s) + cfg.map_heading_sigma_rad**2)
        road_h = m.road_heading_rad
        bx, by = st.front_bumper_xy(self.geometry)
        # the lane centre point nearest the bumper: back across the road by the lateral offset
        cx, cy = bx + off * math.sin(road_h), by - off * math.cos(road_h)
        if cfg.lane_model == "gauss_markov" and not cfg.use_heading:
            # the driver's offset in the lane is the filter's Gauss-Markov state: lane keeping + map error as its
            # stationary sigma, correlation weaving_corr_s; started afresh unless the last check applied one
            res = reckoner.update_lane_keeping(
                t, cx, cy, road_h, sigma_m=cfg.lane_white_sigma_m,
                offset_sigma_m=math.hypot(cfg.lane_keeping_sigma_m, cfg.map_sigma_m),
                offset_corr_s=cfg.weaving_corr_s, restart=not self._lane_kept, gate_mahalanobis=cfg.gate_mahalanobis)
        else:
            res = reckoner.update_pose(t, cx, cy, road_h, sigma_across_m=sig_lat,
                                       heading_rad=body_h if cfg.use_heading else None,
                                       sigma_heading_rad=sig_head if cfg.use_heading else None,
                                       gate_mahalanobis=cfg.gate_mahalanobis)
        if not res.applied:
            # the reckoning contradicts a lane-keeping driver: a manoeuvre the checks missed, or a covariance too
            # small for the real error (e.g. a loop passed while still turning, against the fix's parallel-heading
            # assumption). Suspend for a while and widen the pose covariance, so that if the lane keeping goes on,
            # the next measurement can pull the pose back.
            self.counters["aid_rejected"] += 1
            self._suspended_until_ns = t + self._settle_ns
            reckoner.add_pose_noise(sigma_xy_m=cfg.reject_inflation_m, sigma_heading_rad=cfg.reject_inflation_rad)
            self._lane_kept = False
            return AidOutcome(t, "rejected", res.innovation_across_m, res.innovation_heading_rad)
        self.counters["aid_applied"] += 1
        self._lane_kept = True
        self._last_update_ns = t
        self._last_update_dist_m = st.distance_m
        return AidOutcome(t, "applied", res.innovation_across_m, res.innovation_heading_rad)
