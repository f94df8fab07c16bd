"""Map aiding between loops: the lane geometry as a measurement (pure: no I/O, no clock; time is passed in).

Beyond the paper. Between two loops the reckoned pose drifts (steering offset, understeer, gyro bias, slip), and
nothing but the next loop corrects it. Yet a vehicle that keeps its lane is, most of the time, near the centre of
that lane and parallel to it: the road database is a measurement. :class:`MapAider` turns that into
**lane-keeping pseudo-measurements** applied through :meth:`obu.reckoning.ekf.Reckoner.update_pose`:

* lateral: the front bumper centre lies on the matched lane's centre line, ``N(0, sigma_lat^2)``;
* heading: the body is parallel to the lane, ``N(lane heading, sigma_heading^2)``; the lane heading is taken at
  the middle of the body (``lever / 2`` behind the bumper: on a curve the body is a chord, not the tangent at the
  bumper). On a curve that heading is the lane's where the *reckoned* pose is, so an along-track error is a heading
  error of the measurement: the measurement carries the path's curvature (``heading_curvature_per_m`` of
  :meth:`obu.reckoning.ekf.Reckoner.update_pose`), and the filter shares the innovation between the heading and the
  position along the curve.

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
  ``lane_white_sigma_m``), restarted whenever the previous check did not apply a measurement. The exact treatment of
  correlated measurement noise; measured on the paper's lane-change and turning rows (``cvis eval paper``, seeds
  0-2) no better than the inflation (lane-change MAE y 0.117 / 0.116 m against 0.102 / 0.108 m with perfect /
  realistic sensors): what limits both is the driver's wander itself. So the inflation stays the default.
* **Map accuracy**: the lane centre lines are known to ``map_sigma_m`` (0.1 m, relative accuracy of a surveyed
  lane-level map) and their headings to ``map_heading_sigma_rad``; added to each measurement's variance (not
  inflated: a survey error is even more correlated, but 0.1 m is well below the weaving).
* **Where it applies**: on a section only (inside an intersection box the path is a driver's choice, not a lane:
  suspended), gated (Mahalanobis distance <= ``gate_mahalanobis``; a rejection suspends the aiding like a manoeuvre
  and widens the pose covariance), and the lateral measurement only on a **resolved** lane: matcher posterior >=
  ``min_lane_probability``, 1-sigma across <= ``max_sigma_across_m``, and the honest lane-keeping posterior
  (:func:`lane_keeping_posterior`: the reckoned offset with the full sigma across, not the matcher's capped one)
  >= ``lane_resolve_probability``. A lateral measurement on the wrong lane is worse than none (the filter becomes
  confident in it and learns a wrong steering offset). Unresolved, the aider measures **the heading only**
  (``heading_when_unresolved``: parallel to the lanes, true of every lane), which keeps learning the steering offset
  and says nothing about which lane.

Lane changes (and other manoeuvres) must not be pulled back to the old lane. Every ``check_period_s`` the aider
compares the reckoned pose with the matched lane: a **manoeuvre** is a heading against the lane that departs from
the lane-keeping reference by more than ``manoeuvre_heading_rad`` (a 3.5 m change over 3-6 s reaches 0.05-0.15 rad;
lane keeping stays within ~0.01 rad), a yaw rate against the road beyond ``manoeuvre_yaw_rate_rps``, or the matcher
switching lanes. The reference is a slow average (``heading_ref_s``) of the heading against the lane outside
manoeuvres; after a loop fix it is zero (lane keeping is parallel to the lane), never the first heading seen (which
may be that of a lane change in progress).

How a manoeuvre **ends** depends on whether that reference can be trusted over it. The reckoned heading drifts at
the unlearned yaw-rate bias, whose 1-sigma the reckoner knows (:meth:`obu.reckoning.ekf.Reckoner.learned`): since
the last confirmation (applied measurement or fix) it may have moved the heading by ``bias_drift_sigmas`` sigma.
**Trusted** (that drift below ``manoeuvre_heading_rad``, the heading 1-sigma at the confirmation below
``trusted_heading_sigma_rad``): suspended until ``settle_s`` after the last check that saw a manoeuvre (the change
is reckoned from the steering, accurate over seconds). **Not trusted** (just after the first fix, before lane
keeping has taught the steering offset; or a fix with a widened heading, taken turning or changing lanes, which
starts an episode at once): the heading no longer tells a change from drift (a change may look over while under
way, a finished one under way forever). The episode ends only on evidence of lane keeping: ``min_lane_change_s``
since it began, ``settle_s`` since the last yaw-rate or lane-switch trigger, the yaw rate against the road
**quiet** over ``steady_s`` (within ``quiet_yaw_rate_rps`` of its mean, the mean within
``quiet_mean_yaw_rate_rps``: a bias is constant, a change turns). What is left against the lane is the reckoning's
error: the reference is re-based and the next update **re-estimates the heading** (parallel to the lane). A gate
rejection of that means the filter was overconfident: its heading covariance is widened to cover the innovation,
its position covariance by half that heading error times the distance since the last confirmation (a drift grown
from zero), and it is applied; through the filter's correlations it also corrects the position across. The lane is
then resolved (or not) as above. Beyond ``max_manoeuvre_s`` a manoeuvre is drift, and ends the same way, once the
yaw rate against the road is quiet (lane changes back to back make one long episode, and re-basing in the middle
of one would take a turning car's heading for lane keeping); beyond twice that, whatever the yaw rate. Known limit:
on a first trip a slow S-curve (two 5 s changes back to back at 12 m/s) can end the episode at the top of the
second change, where the yaw rate passes through zero slowly enough to look quiet
(``tests/obu/test_map_aiding_lane_change.py``, a strict xfail).

Back on a section after an intersection the episode that starts (still turning out of the box) needs no
``min_lane_change_s``; while it lasts, a lane the map resolves by itself (e.g. the only one) gets one lateral
measurement with the band's spread (``width / sqrt(12)``): the bumper is in it, not yet on its centre.
"""

from __future__ import annotations

import math
from collections import deque

from obu.map_aiding_model import AidOutcome, MapAidConfig, lane_keeping_posterior
from obu.map_aiding_model import inflation as _inflation  # its former name here (tests import it)
from obu.matching import MapMatcher, MatchResult
from obu.reckoning.ekf import Reckoner
from obu.reckoning.types import FixResult, ReckonedState, YawSource, wrap_angle_rad
from obu.vehicle import VehicleGeometry
from road_db.index import RoadIndex

__all__ = ["AidOutcome", "MapAidConfig", "MapAider", "lane_keeping_posterior"]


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
        self._steady_ns = round(cfg.steady_s * 1e9)
        self._min_lc_ns = round(cfg.min_lane_change_s * 1e9)
        self._max_manoeuvre_ns = round(cfg.max_manoeuvre_s * 1e9)
        self._spread_m = math.hypot(cfg.lane_keeping_sigma_m, cfg.map_sigma_m)
        self._next_check_ns = self._last_check_ns = -1
        self._last_update_ns: int | None = None
        self._last_update_dist_m = -math.inf
        self._suspended_until_ns = -1
        self._last_lane: tuple[str, str] | None = None
        self._dh_ref: float | None = None
        self._episode_ns = -1  # start of the manoeuvre under way (-1: none)
        self._hard_ns = -1  # its last yaw-rate or lane-switch trigger
        self._calm_ns = -1  # settle_s after its last trigger
        self._exit = False  # back on a section after an intersection (or off the map), heading not yet confirmed
        self._exit_episode = False  # the episode under way began there (turning out of the intersection)
        self._band_done = False  # the lane band measurement of that exit was made
        self._ref_ns = -1  # when the heading reference was last confirmed (a measurement applied, a fix)
        self._ref_dist_m = 0.0
        self._ref_heading_sigma_rad = 0.0
        self._reestimate = False  # the next update measures the heading (after an untrusted manoeuvre)
        self._recent_yaw: deque[tuple[int, float]] = deque()
        self._lane_kept = False  # gauss_markov: the last check applied a measurement (the offset state is current)
        self.counters: dict[str, int] = dict.fromkeys(
            ("aid_checks", "aid_applied", "aid_rejected", "aid_manoeuvres", "aid_unavailable", "aid_drift_resumes",
             "aid_lane_changes", "aid_heading_only", "aid_unresolved", "aid_reestimate_widened", "aid_band"), 0)

    def reset(self) -> None:
        """Forget the timing and manoeuvre state (e.g. after a loop fix moved the pose)."""
        self._last_lane = None
        # the fix set the body parallel to the lane: lane keeping is a zero heading against the lane (taking the
        # first heading seen instead would take a lane change in progress for lane keeping)
        self._dh_ref = 0.0
        self._suspended_until_ns = -1
        self._episode_ns = -1
        self._ref_ns = -1  # confirmed at the next check (the fix's time is not known here: now is later)
        self._reestimate = False
        self._recent_yaw.clear()
        self._lane_kept = False

    @property
    def suspended(self) -> bool:
        """True while a manoeuvre (or a rejected measurement) holds the aiding off (as of the last check)."""
        return self._last_check_ns < self._suspended_until_ns or self._episode_ns >= 0

    # -- manoeuvres ------------------------------------------------------------------------------------------------
    def _bias_bounds(self, reckoner: Reckoner, st: ReckonedState) -> tuple[float, float]:
        """``bias_drift_sigmas`` sigma of what the unlearned yaw-rate bias does to the heading: how far it may have
        moved it since the reference was last confirmed (rad) and how fast it moves it now (rad/s). A steering
        offset acts per metre driven, a gyro bias per second; the fused source: the smaller of the two."""
        lp = reckoner.learned()
        steer_per_m = lp.sigma_steering_offset_rad / self.geometry.wheelbase_m
        gyro_rps = lp.sigma_yaw_rate_bias_rps
        steer = (steer_per_m * max(st.distance_m - self._ref_dist_m, 0.0), steer_per_m * abs(st.speed_mps))
        gyro = (gyro_rps * max(st.t_ns - self._ref_ns, 0) * 1e-9, gyro_rps)
        source = reckoner.config.yaw_source
        k = self.config.bias_drift_sigmas
        if source is YawSource.STEERING:
            return k * steer[0], k * steer[1]
        if source is YawSource.GYRO:
            return k * gyro[0], k * gyro[1]
        return k * min(steer[0], gyro[0]), k * min(steer[1], gyro[1])

    def _quiet(self, t_ns: int, bias_rate_rps: float = math.inf) -> bool:
        """The yaw rate against the road has been steady and small over the last ``steady_s``: its mean within
        what the unlearned bias explains (``bias_rate_rps`` + ``quiet_mean_floor_rps``, at most
        ``quiet_mean_yaw_rate_rps``)."""
        cfg, recent = self.config, self._recent_yaw
        if not recent or t_ns - recent[0][0] < self._steady_ns - self._check_ns // 2:
            return False
        values = [v for _, v in recent]
        mean = sum(values) / len(values)
        mean_limit = min(cfg.quiet_mean_yaw_rate_rps, bias_rate_rps + cfg.quiet_mean_floor_rps)
        return abs(mean) <= mean_limit and max(abs(v - mean) for v in values) <= cfg.quiet_yaw_rate_rps

    def _episode(self, reckoner: Reckoner, st: ReckonedState, dh: float, triggered: bool, hard: bool) -> bool:
        """Advance the manoeuvre episode at the current check; True while it holds the aiding off."""
        t = st.t_ns
        cfg = self.config
        if self._episode_ns < 0:
            if not triggered:
                return False
            self._episode_ns = self._hard_ns = t
            self._exit_episode = self._exit
        if hard:
            self._hard_ns = t
        if triggered:  # suspended until settle_s after the last check that saw a manoeuvre
            self._calm_ns = t + self._settle_ns
        calm = not triggered and t >= self._calm_ns
        bias_drift_rad, bias_rate_rps = self._bias_bounds(reckoner, st)
        # beyond max_manoeuvre_s a heading still off the lane is drift, not a manoeuvre -- once the car has stopped
        # turning against the road (two lane changes back to back make one long episode: re-based in the middle of
        # the second, the heading would be set parallel while the car still turns, a wrong heading taken for lane
        # keeping); beyond twice that, whatever the yaw rate
        long_ns = t - self._episode_ns
        drift = long_ns > self._max_manoeuvre_ns and (
            long_ns > 2 * self._max_manoeuvre_ns
            or (t - self._hard_ns >= self._settle_ns and self._quiet(t, bias_rate_rps)))
        if (not drift and self._ref_heading_sigma_rad <= cfg.trusted_heading_sigma_rad
                and bias_drift_rad <= cfg.manoeuvre_heading_rad):
            if not calm:  # trusted reference: the episode is over once calm
                self._suspended_until_ns = max(self._suspended_until_ns, self._calm_ns)
                return True
            self._episode_ns = -1
            return False
        # (turning out of an intersection is no lane change: it is over when the yaw rate is)
        min_ns = 0 if self._exit_episode else self._min_lc_ns
        # over: quiet for steady_s, long enough, and the heading against the lane back within what the unlearned
        # bias explains (at the top of a lane change the yaw rate is quiet for a moment, the heading is not back)
        back = self._dh_ref is None or abs(wrap_angle_rad(dh - self._dh_ref)) <= max(bias_drift_rad,
                                                                                   cfg.manoeuvre_heading_rad)
        over = (back and self._quiet(t, bias_rate_rps) and t - self._episode_ns >= min_ns
                and t - self._hard_ns >= self._settle_ns)
        if not (over or drift):
            return True
        # back to lane keeping (or drifting, not manoeuvring): what is left against the lane is the reckoning's
        # own error. Re-base the reference on it and measure the heading at the next update
        self.counters["aid_drift_resumes" if drift and not over else "aid_lane_changes"] += 1
        self._dh_ref, self._reestimate = dh, True
        self._episode_ns = self._suspended_until_ns = -1
        return False

    # -- measurements ------------------------------------------------------------------------------------------------
    def _heading_update(self, reckoner: Reckoner, st: ReckonedState,
                        at: tuple[float, float, float, float, float], sigma_rad: float, widen: bool) -> FixResult:
        """"The body is parallel to the lane" (heading only); ``widen``: on a gate rejection widen the covariance to
        cover the innovation and apply (see the module docstring)."""
        cx, cy, road_h, body_h, body_kappa = at
        gate = self.config.gate_mahalanobis
        res = reckoner.update_pose(st.t_ns, cx, cy, road_h, heading_rad=body_h, sigma_heading_rad=sigma_rad,
                                   gate_mahalanobis=gate, heading_curvature_per_m=body_kappa)
        if res.applied or not widen or not math.isfinite(res.innovation_heading_rad):
            return res
        self.counters["aid_reestimate_widened"] += 1
        nu = abs(res.innovation_heading_rad)
        add_h2 = (nu / (0.8 * gate)) ** 2 - st.cov_xy_h[8] - sigma_rad**2
        dist_m = max(st.distance_m - self._ref_dist_m, 0.0)
        reckoner.add_pose_noise(sigma_xy_m=0.5 * nu * dist_m, sigma_heading_rad=math.sqrt(max(add_h2, 0.0)))
        return reckoner.update_pose(st.t_ns, cx, cy, road_h, heading_rad=body_h, sigma_heading_rad=sigma_rad,
                                    gate_mahalanobis=gate, heading_curvature_per_m=body_kappa)

    def _band_update(self, reckoner: Reckoner, st: ReckonedState, m: MatchResult) -> None:
        """Turning out of an intersection into a lane the map resolves by itself (e.g. the only lane): the bumper
        is somewhere in that lane, not yet on its centre. One measurement with the band's own spread, uniform over
        the lane width (``width / sqrt(12)``), so that the across uncertainty grown in the box does not wait for
        the turn to end."""
        if m.lane_id is None or m.lateral_offset_m is None or m.road_heading_rad is None:
            return
        width_m = self.index.lane(m.lane_id).width_m
        band_m = math.hypot(width_m / math.sqrt(12.0), self.config.map_sigma_m)
        lane, posterior = lane_keeping_posterior(self.index, m, band_m)
        if lane != m.lane_id or posterior < self.config.lane_resolve_probability or m.sigma_across_m <= band_m:
            return
        self._band_done = True
        off, road_h = m.lateral_offset_m, m.road_heading_rad
        bx, by = st.front_bumper_xy(self.geometry)
        res = reckoner.update_pose(st.t_ns, bx + off * math.sin(road_h), by - off * math.cos(road_h), road_h,
                                   sigma_across_m=band_m, gate_mahalanobis=self.config.gate_mahalanobis)
        if res.applied:
            self.counters["aid_band"] += 1

    def _confirmed(self, st: ReckonedState) -> None:
        self._ref_ns = st.t_ns
        self._ref_dist_m = st.distance_m
        self._ref_heading_sigma_rad = math.sqrt(max(st.cov_xy_h[8], 0.0))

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
        if self._ref_ns < 0:  # the first check after a fix
            self._confirmed(st)
            if self._ref_heading_sigma_rad > self.config.trusted_heading_sigma_rad:
                # taken turning or changing lanes (the fix's heading widened): a manoeuvre under way
                self._episode_ns = self._hard_ns = t
        cfg = self.config
        self.counters["aid_checks"] += 1
        speed = abs(st.speed_mps)
        if speed < cfg.min_speed_mps:
            return AidOutcome(t, "slow")
        m = matcher.match(st, self.geometry)
        if (m.off_map or m.in_intersection or m.section_id is None or m.s_m is None or m.lane_id is None
                or m.lateral_offset_m is None or m.road_heading_rad is None):
            self.counters["aid_unavailable"] += 1
            self._last_lane, self._dh_ref, self._episode_ns = None, None, -1
            self._exit, self._band_done = True, False
            self._recent_yaw.clear()
            self._lane_kept = False
            return AidOutcome(t, "unavailable")
        line = self.index.polyline(m.section_id)
        s_body = min(max(m.s_m - 0.5 * self._lever, 0.0), line.length_m)
        body_h = line.heading_at(s_body)
        # the lane heading there turns with the position along the road (on a curve an along-track error is a
        # heading error of the measurement): curvature of the path at the vehicle's offset from the reference line
        kappa = line.curvature_at(s_body)
        body_kappa = kappa / max(1.0 - kappa * (m.offset_m or 0.0), 0.1)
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
        self._recent_yaw.append((t, r_rel))
        while self._recent_yaw and self._recent_yaw[0][0] < t - self._steady_ns - self._check_ns:
            self._recent_yaw.popleft()
        hard = abs(r_rel) > cfg.manoeuvre_yaw_rate_rps or switched
        triggered = hard or abs(dh - self._dh_ref) > cfg.manoeuvre_heading_rad
        if self._episode(reckoner, st, dh, triggered, hard):
            self._lane_kept = False
            if self._exit_episode and not self._band_done:
                self._band_update(reckoner, st, m)
            if triggered:
                self.counters["aid_manoeuvres"] += 1
                return AidOutcome(t, "manoeuvre", -off, dh)
            return AidOutcome(t, "suspended", -off, dh)
        if t < self._suspended_until_ns:
            self._lane_kept = False
            return AidOutcome(t, "suspended", -off, dh)
        self._dh_ref += (dh - self._dh_ref) * min(1.0, dt_check_s / cfg.heading_ref_s)
        return self._update(reckoner, matcher, st, m, speed, (body_h, body_kappa), dh)

    def _resolved(self, m: MatchResult) -> bool:
        """The matched lane is resolved for a lateral measurement (see the module docstring)."""
        cfg = self.config
        probability = dict(m.lane_probabilities).get(m.lane_id or "", 0.0)
        if m.sigma_across_m > cfg.max_sigma_across_m or probability < cfg.min_lane_probability:
            return False
        lane, posterior = lane_keeping_posterior(self.index, m, self._spread_m)
        return lane == m.lane_id and posterior >= cfg.lane_resolve_probability

    def _update(self, reckoner: Reckoner, matcher: MapMatcher, st: ReckonedState, m: MatchResult, speed: float,
                body: tuple[float, float], dh: float) -> AidOutcome:
        cfg = self.config
        t = st.t_ns
        body_h, body_kappa = body
        off = m.lateral_offset_m or 0.0
        resolved = self._resolved(m)
        if not resolved:
            self.counters["aid_unresolved"] += 1
            if not (cfg.heading_when_unresolved or self._reestimate):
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
        road_h = m.road_heading_rad if m.road_heading_rad is not None else body_h
        bx, by = st.front_bumper_xy(self.geometry)
        # the lane centre point nearest the bumper: back across the road by the lateral offset
        cx, cy = bx + off * math.sin(road_h), by - off * math.cos(road_h)
        if self._reestimate or not resolved:
            widen = self._reestimate
            res = self._heading_update(reckoner, st, (cx, cy, road_h, body_h, body_kappa), sig_head, widen)
            self._lane_kept = False
            if not res.applied:
                return self._rejected(reckoner, res)
            self._reestimate = False
            self._done(reckoner, "aid_heading_only")
            new = reckoner.state()
            if new is None:
                return AidOutcome(t, "heading", math.nan, res.innovation_heading_rad)
            if widen:  # the reference follows the re-estimated heading
                self._dh_ref = wrap_angle_rad(body_h - new.heading_rad)
            # the correction may have moved the pose across into another lane: that is no lane switch of the car
            st, m = new, matcher.match(new, self.geometry)
            if m.section_id is not None and m.lane_id is not None and not m.in_intersection:
                self._last_lane = (m.section_id, m.lane_id)
            if not resolved:
                return AidOutcome(t, "heading", math.nan, res.innovation_heading_rad)
            # re-estimated on a resolved lane: is it still resolved now?
            if not self._resolved(m) or m.lateral_offset_m is None or m.road_heading_rad is None:
                return AidOutcome(t, "heading", math.nan, res.innovation_heading_rad)
            off, road_h = m.lateral_offset_m, m.road_heading_rad
            bx, by = st.front_bumper_xy(self.geometry)
            cx, cy = bx + off * math.sin(road_h), by - off * math.cos(road_h)
        if cfg.lane_model == "gauss_markov" and not cfg.use_heading:
            # the driver's offset in the lane is the filter's Gauss-Markov state: lane keeping + map error as its
            # stationary sigma, correlation weaving_corr_s; started afresh unless the last check applied one
            res = reckoner.update_lane_keeping(
                t, cx, cy, road_h, sigma_m=cfg.lane_white_sigma_m, offset_sigma_m=self._spread_m,
                offset_corr_s=cfg.weaving_corr_s, restart=not self._lane_kept, gate_mahalanobis=cfg.gate_mahalanobis)
        else:
            res = reckoner.update_pose(t, cx, cy, road_h, sigma_across_m=sig_lat,
                                       heading_rad=body_h if cfg.use_heading else None,
                                       heading_curvature_per_m=body_kappa,
                                       sigma_heading_rad=sig_head if cfg.use_heading else None,
                                       gate_mahalanobis=cfg.gate_mahalanobis)
        if not res.applied:
            return self._rejected(reckoner, res)
        self._lane_kept = True
        self._done(reckoner, "aid_applied")
        return AidOutcome(t, "applied", res.innovation_across_m, res.innovation_heading_rad)

    def _done(self, reckoner: Reckoner, counter: str) -> None:
        self.counters[counter] += 1
        self._exit = False
        st = reckoner.state()
        if st is not None:
            self._last_update_ns = st.t_ns
            self._last_update_dist_m = st.distance_m
            self._confirmed(st)

    def _rejected(self, reckoner: Reckoner, res: FixResult) -> AidOutcome:
        """The reckoning contradicts a lane-keeping driver: a manoeuvre the checks missed, or a covariance too small
        for the real error (e.g. a loop passed while still turning, against the fix's parallel-heading assumption).
        Suspend for a while and widen the pose covariance, so that if the lane keeping goes on, the next
        measurement can pull the pose back."""
        cfg = self.config
        self.counters["aid_rejected"] += 1
        self._suspended_until_ns = reckoner.t_ns + self._settle_ns
        reckoner.add_pose_noise(sigma_xy_m=cfg.reject_inflation_m, sigma_heading_rad=cfg.reject_inflation_rad)
        self._lane_kept = False
        return AidOutcome(reckoner.t_ns, "rejected", res.innovation_across_m, res.innovation_heading_rad)
