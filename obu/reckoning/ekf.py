"""Our reckoner: exact arc integration at the rear-axle centre, an EKF over pose and calibration, loop fixes as
delayed measurements replayed from a short history.

Model (local frame x east, y north; heading ccw from east; reference point the rear-axle centre):
- speed ``v = s * v_meas``, ``v_meas`` from the sample's wheel speeds (:func:`kinematics.rear_axle_speed_mps`),
  ``s`` the learned wheel-speed scale;
- curvature ``kappa = tan(delta - b) / (L + K v^2)`` with ``delta = f(gamma)`` the bicycle road-wheel angle from
  the steering map, ``b`` the learned steering offset, ``K`` the learned understeer gradient; or, per
  ``ReckonerConfig.yaw_source``, the gyro yaw rate minus its learned bias ``bg``, or (fused) a blend of both
  increments with the minimum-variance weight given the current parameter covariance, where each block's mean
  gyro minus steering-derived yaw rate is a measurement of ``bg`` (and of ``b``, ``K``, ``s``: with the speed
  varying, bg and v b / L separate), its noise correlated with the blend's heading noise (accounted for)
  (:mod:`obu.reckoning.fused`);
- per sample the inputs are the midpoint of the previous and current sample (trapezoidal rule: the signals are
  taken as piecewise linear between samples), the curvature is constant over the interval and the displacement is
  the exact chord of the arc (series for small angles);
- rear-axle side slip: in a turn the rear tyres carry the lateral force of the rear axle's share of the mass, at a
  slip angle; the rear-axle centre then moves ``K_r a_y`` rad to the outside of the heading (steady-state linear
  single-track model: ``K_r = m_rear / C_rear``, s^2/m, ``a_y = v * yaw rate``), so the chord is taken along
  ``heading - K_r v^2 kappa``. ``K_r`` is the vehicle's figure (``VehicleGeometry.rear_slip_gradient_s2pm``; 0 when
  the profile gives none: no slip) or ``ReckonerConfig.rear_slip_gradient_s2pm``. Left out, a 90 degree turn at
  3 m/s^2 ends ~0.3 m off, which the next loop would blame on the speed scale. Residual slip is process noise.
- covariance: 8 states [x, y, heading, s, b, K, bg, lane offset]; propagated in closed form once per block of N
  samples from the accumulated motion (:mod:`obu.reckoning.covariance`), noise model and priors in
  :class:`ReckonerConfig`. The lane offset (the driver's position in the lane) only matters to lane-keeping
  measurements (:mod:`obu.reckoning.pose_updates`).

Loop fixes (:class:`LoopFix`): the front bumper centre was on the loop edge at ``fix.t_ns`` (the actuation time,
usually in the past when the message arrives). The filter restores the last checkpoint (taken at every block end)
at or before ``t_ns``, re-integrates the stored samples up to ``t_ns`` (the last interval split by linear
interpolation of the inputs), applies the measurement [along, across, heading] of the front bumper in road
coordinates with the fix's sigmas, and replays the samples after ``t_ns`` (:mod:`obu.reckoning.history`). The
heading part is a pseudo-measurement: we assume the vehicle is near-parallel to the lane at a loop
(sigma_heading_rad says how near). The speed scale, steering offset and understeer gradient are learned through
their correlation with the pose built up between loops (e.g. the along-track innovation at the next loop measures
the scale over the known inter-loop distance). Assumptions: the fixes arrive in time order (a fix older than the
last applied one, or older than the history, is rejected, not re-ordered); the first fix initialises the pose
(position and heading from the loop, with the fix's sigmas; the odometry frame before it is arbitrary: the start
pose, default zero). Pose measurements between loops (a start pose, map aiding): :mod:`obu.reckoning.pose_updates`.

The history is bounded: ``history_s`` seconds and at most ``history_max_samples`` samples. No I/O, no clock.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from obu.reckoning import covariance as cv
from obu.reckoning.fused import FusedMixin
from obu.reckoning.history import I_PV, HistItem, HistoryMixin, Snapshot
from obu.reckoning.kinematics import SteeringMap, rear_axle_speed_mps
from obu.reckoning.pose_updates import PoseMeasurement, PoseMixin
from obu.reckoning.types import (
    FixResult,
    FixStatus,
    LearnedParams,
    LoopFix,
    ReckonedState,
    ReckonerConfig,
    YawSource,
    wrap_angle_rad,
)
from obu.sample import FLAG_GAP, MotionSample
from obu.vehicle import VehicleGeometry

__all__ = ["Reckoner"]

_MODE_STEERING, _MODE_FUSED, _MODE_GYRO = 0, 1, 2
_MODES = {YawSource.STEERING: _MODE_STEERING, YawSource.FUSED: _MODE_FUSED, YawSource.GYRO: _MODE_GYRO}


class Reckoner(HistoryMixin, PoseMixin, FusedMixin):
    """The default reckoning method (see the module docstring). Feed samples in time order with :meth:`step`."""

    def __init__(
        self,
        geometry: VehicleGeometry,
        config: ReckonerConfig | None = None,
        params: LearnedParams | None = None,
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        cfg = config if config is not None else ReckonerConfig()
        prm = params
        # the understeer prior: the vehicle's own figure (profile geometry) when it states one, else the config's
        k_prior, k_sigma = cfg.prior_understeer_gradient_s2pm, cfg.prior_sigma_understeer_gradient_s2pm
        if geometry.understeer_gradient_s2pm is not None and geometry.sigma_understeer_gradient_s2pm is not None:
            k_prior, k_sigma = geometry.understeer_gradient_s2pm, geometry.sigma_understeer_gradient_s2pm
        if prm is None:
            prm = LearnedParams(understeer_gradient_s2pm=k_prior)
        self.geometry = geometry
        self.config = cfg
        self._L = geometry.wheelbase_m
        self._B = geometry.track_m
        self._lever = geometry.wheelbase_m + geometry.front_overhang_m
        self._smap = SteeringMap(geometry)
        table = geometry.steering_ratio_table
        self._inv_ratio = 1.0 / table[0][1] if len(table) == 1 else 0.0
        self._mode = _MODES[cfg.yaw_source]
        # white-noise equivalents (PSD at 0) of exponentially correlated errors: 2 sigma^2 * correlation length
        self._qh_steer = 2.0 * cfg.curvature_noise_pm**2 * cfg.curvature_corr_m  # rad^2 per metre
        self._qh_gyro = 2.0 * cfg.gyro_noise_rps**2 * cfg.gyro_corr_s  # rad^2 per second
        kr = cfg.rear_slip_gradient_s2pm
        self._kr = kr if kr is not None else (geometry.rear_slip_gradient_s2pm or 0.0)
        self._max_dt_ns = int(cfg.max_dt_s * 1e9)
        self._hist_ns = int(cfg.history_s * 1e9)
        self._block_n = cfg.cov_block_samples
        self.counters: dict[str, int] = {
            "samples": 0, "out_of_order": 0, "no_speed": 0, "gaps": 0, "fixes_applied": 0, "fixes_rejected": 0,
        }  # fmt: skip
        # state
        self._t_ns = -1
        self._state_cache: tuple[tuple[float, ...], ReckonedState] | None = None
        self._x, self._y, self._h = start_pose
        self._s, self._b, self._k, self._bg = (
            prm.speed_scale,
            prm.steering_offset_rad,
            prm.understeer_gradient_s2pm,
            prm.yaw_rate_bias_rps,
        )
        self._dist = 0.0
        self._pv = self._pd = self._pg = 0.0
        self._have_inputs = False
        self._evicted_t_ns = -1
        self._hist_pruned = False
        self._speed = self._yaw_rate = 0.0
        self._initialised = False
        self._last_fix_t_ns = -1
        self._w = 1.0  # fused mode: steering weight, from the first block on the minimum-variance one
        self._wl = 0.0  # lane offset (Gauss-Markov state), its stationary sigma and correlation time (0: unused)
        self._wl_sigma = self._wl_tau = 0.0
        self._p = np.zeros((cv.N_STATE, cv.N_STATE))
        self._p[cv.IX, cv.IX] = self._p[cv.IY, cv.IY] = cfg.start_sigma_xy_m**2
        self._p[cv.IH, cv.IH] = cfg.start_sigma_heading_rad**2
        self._p[cv.IS, cv.IS] = (prm.sigma_speed_scale or cfg.prior_sigma_speed_scale) ** 2
        self._p[cv.IB, cv.IB] = (prm.sigma_steering_offset_rad or cfg.prior_sigma_steering_offset_rad) ** 2
        self._p[cv.IK, cv.IK] = (prm.sigma_understeer_gradient_s2pm or k_sigma) ** 2
        self._p[cv.IBG, cv.IBG] = (prm.sigma_yaw_rate_bias_rps or cfg.prior_sigma_yaw_rate_bias_rps) ** 2
        self._reset_block()
        self._hist: deque[HistItem] = deque()
        self._hist_max = cfg.history_max_samples
        self._ckpts: deque[Snapshot] = deque()
        self._meas: deque[PoseMeasurement] = deque()  # pose measurements in the history, re-applied on replay
        self._at_memo: dict[int, tuple[int, ReckonedState]] = {}  # state_at's memo (history.py)
        self._rewound_ck_ns = -1

    # ------------------------------------------------------------------ per-sample path
    def step(self, sample: MotionSample) -> None:
        """Integrate one sample (time order; an older or duplicate ``t_ns`` is dropped and counted)."""
        t = sample.t_ns
        if t <= self._t_ns:
            self.counters["out_of_order"] += 1
            return
        g = sample.steering_wheel_angle_rad
        if g is None:
            d = self._pd
        elif self._inv_ratio:
            d = g * self._inv_ratio
        else:
            d = self._smap.road_wheel_rad(g)
        rl, rr = sample.wheel_speed_rl_mps, sample.wheel_speed_rr_mps
        if rl is not None and rr is not None:
            v = 0.5 * (rl + rr)
        else:  # front wheels: their extra path in a turn removed with the kinematic curvature tan(delta) / L
            v_opt = rear_axle_speed_mps(sample, math.tan(d) / self._L, self._L, self._B)
            if v_opt is None:
                self.counters["no_speed"] += 1
                v = self._pv
            else:
                v = v_opt
        yr = sample.yaw_rate_rps
        flags = sample.flags
        self.counters["samples"] += 1
        self._hist.append((t, v, d, yr, flags))
        if self._t_ns < 0:
            self._t_ns, self._pv, self._pd = t, v, d
            self._pg = yr if yr is not None else 0.0
            self._have_inputs = True
            self._checkpoint()
            return
        self._advance(t, v, d, yr, flags)

    def _advance(self, t: int, v: float, d: float, yr: float | None, flags: int) -> None:
        """Mean update over (self._t_ns, t] with midpoint inputs; block accumulation; flush every N samples."""
        if not self._have_inputs:  # first sample after a fix that started the time line: hold its inputs
            self._pv, self._pd, self._pg = v, d, (yr if yr is not None else 0.0)
            self._have_inputs = True
        dt_ns = t - self._t_ns
        gap = flags & FLAG_GAP or dt_ns > self._max_dt_ns
        f = self.config.gap_noise_factor if gap else 1.0  # noise factor (its exact products by 1.0 left out below)
        dt = dt_ns * 1e-9
        vm = 0.5 * (self._pv + v)
        s = self._s
        vt = s * vm
        ds = vt * dt
        ads = abs(ds)
        mode = self._mode
        # heading variance of this interval: per metre with the steering, per second with the gyro
        if mode == _MODE_STEERING or yr is None:
            el, kvv = self._L, self._k * vt * vt
            den = el + kvv
            tn = math.tan(0.5 * (self._pd + d) - self._b)
            dth = tn / den * ds
            self._ab -= (1.0 + tn * tn) / den * ds
            self._ak -= dth * vt * vt / den
            self._as += dth * (el - kvv) / (den * s)
            self._bvh += self._qh_steer * ads * f if gap else self._qh_steer * ads
        elif mode == _MODE_GYRO:
            gm = 0.5 * (self._pg + yr)
            dth = (gm - self._bg) * dt
            self._abg -= dt
            self._pg = yr
            self._bvh += self._qh_gyro * dt * f if gap else self._qh_gyro * dt
        else:  # fused: blend of both increments (weight w on the steering), their difference accumulated
            gm = 0.5 * (self._pg + yr)
            dth_g = (gm - self._bg) * dt
            el, kvv = self._L, self._k * vt * vt
            den = el + kvv
            tn = math.tan(0.5 * (self._pd + d) - self._b)
            dth_st = tn / den * ds
            dth = dth_g + self._w * (dth_st - dth_g)
            # the blend's sensitivities (w times these, and -(1 - w) dt on the bias) and its white heading noise
            # (w^2 q_steer ds + (1 - w)^2 q_gyro dt) are summed in _block_motion: w is constant within a block
            self._gsum += gm * dt
            self._ysum += dth_st
            self._yb -= (1.0 + tn * tn) / den * ds
            self._yk -= dth_st * vt * vt / den
            self._ys += dth_st * (el - kvv) / (den * s)
            self._bdtg += dt
            self._pg = yr
            if gap:
                self._bqs += self._qh_steer * ads * f
                self._bqg += self._qh_gyro * dt * f
            else:
                self._bqs += self._qh_steer * ads
                self._bqg += self._qh_gyro * dt
        half = 0.5 * dth
        if -1e-3 < half < 1e-3:
            h2 = half * half
            chord = ds * (1.0 - h2 / 6.0 + h2 * h2 / 120.0)
        else:
            chord = ds * math.sin(half) / half
        hm = self._h + half
        if self._kr:  # rear-axle side slip: K_r * a_y to the outside
            hm -= self._kr * vt * dth / dt
        self._x += chord * math.cos(hm)
        self._y += chord * math.sin(hm)
        self._h += dth
        self._dist += ds
        self._t_ns = t
        self._pv, self._pd = v, d
        self._speed = vt
        self._yaw_rate = dth / dt
        self._n += 1
        self._bds += ds
        self._bdt += dt
        self._bdt2 += dt * dt
        if gap:
            self.counters["gaps"] += 1
            self._bdeff += ads * f
            self._bteff += dt * f
        else:
            self._bdeff += ads
            self._bteff += dt
        if self._n >= self._block_n:
            self._flush()

    # ------------------------------------------------------------------ covariance blocks and checkpoints
    def _reset_block(self) -> None:
        self._n = 0
        self._bds = self._bdt = self._bdt2 = self._bdeff = self._bteff = 0.0
        self._bx0, self._by0, self._bh0 = self._x, self._y, self._h
        self._as = self._ab = self._ak = self._abg = self._bvh = self._bqs = self._bqg = 0.0
        self._gsum = self._ysum = self._ys = self._yb = self._yk = self._bdtg = 0.0

    def _lane_decay(self) -> tuple[float, float]:
        """The lane offset's Gauss-Markov decay factor and added variance over the pending block (1, 0: unused)."""
        if self._wl_tau <= 0.0:
            return 1.0, 0.0
        decay = math.exp(-self._bdt / self._wl_tau)
        return decay, self._wl_sigma**2 * (1.0 - decay * decay)

    def _block_cov(self, lane: tuple[float, float] | None = None) -> np.ndarray:
        """P propagated over the pending block (not committed); ``lane``: :meth:`_lane_decay`'s, when known."""
        if self._n == 0:
            return self._p
        cfg = self.config
        lane_decay, lane_q = self._lane_decay() if lane is None else lane
        d_eff, t_eff = self._bdeff, self._bteff
        return cv.propagate_block(
            self._p,
            *self._block_motion(lane_decay),
            q_params=(
                cfg.speed_scale_rw_per_m * d_eff,
                cfg.steering_offset_rw_rad2pm * d_eff,
                cfg.understeer_rw_per_m * d_eff,
                cfg.yaw_rate_bias_rw_rps2ps * t_eff,
            ),
            lane_q=lane_q,
        )

    def _block_motion(self, lane_decay: float) -> tuple[float, ...]:
        """The pending block's motion and pose noise: the arguments of :func:`covariance.propagate_block_pose`
        (``dx_m`` .. ``lane_decay``, in its order)."""
        cfg = self.config
        d_eff = self._bdeff
        scale_eff = d_eff / abs(self._bds) if self._bds else 1.0
        var_along = cfg.along_noise_m2pm * d_eff + (cfg.speed_noise_mps * self._s) ** 2 * self._bdt2 * scale_eff
        w = self._w  # the fused samples' sums (all 0.0 in the other modes: the sums below add 0.0 there)
        return (
            self._x - self._bx0,
            self._y - self._by0,
            0.5 * (self._h + self._bh0),
            self._s,
            self._as + w * self._ys,
            self._ab + w * self._yb,
            self._ak + w * self._yk,
            self._abg - (1.0 - w) * self._bdtg,
            var_along,
            cfg.across_noise_m2pm * d_eff,
            self._bvh + w * w * self._bqs + (1.0 - w) * (1.0 - w) * self._bqg,
            self._bds,
            lane_decay,
        )

    def _pose_cov(self) -> tuple[float, ...]:
        """The ``[x, y, heading]`` block of :meth:`_block_cov`, row-major, without propagating the rest."""
        if self._n == 0:
            return tuple(self._p[0:3, 0:3].ravel().tolist())
        return cv.propagate_block_pose(self._p, *self._block_motion(self._lane_decay()[0]))

    def _flush(self) -> None:
        if self._n:
            lane = self._lane_decay()
            self._p = self._block_cov(lane)
            self._wl *= lane[0]
            if self._mode == _MODE_FUSED and self._bdtg > 0.0:
                self._gyro_consistency_update()
            self._reset_block()
        self._checkpoint()

    def _apply_correction(self, dx: Sequence[float] | np.ndarray) -> None:
        self._x += float(dx[cv.IX])
        self._y += float(dx[cv.IY])
        self._h += float(dx[cv.IH])
        self._s += float(dx[cv.IS])
        self._b += float(dx[cv.IB])
        self._k += float(dx[cv.IK])
        self._bg += float(dx[cv.IBG])
        self._wl += float(dx[cv.IW])

    # ------------------------------------------------------------------ loop fixes
    def apply_fix(self, fix: LoopFix) -> FixResult:
        """Treat a loop crossing as a measurement at ``fix.t_ns`` (see the module docstring)."""
        if fix.t_ns < self._last_fix_t_ns:
            self.counters["fixes_rejected"] += 1
            return FixResult(fix.t_ns, FixStatus.REJECTED_TOO_OLD, math.nan, math.nan, math.nan, math.nan)
        self._forget_past()  # the history after fix.t_ns is re-integrated (even for a rejected fix)
        now = self._snapshot()
        if self._t_ns < 0:  # no sample yet: the fix time starts the time line
            self._t_ns = fix.t_ns
        elif not self._rewind_to(fix.t_ns):
            fix_moved = self._move_to_history_start(fix)
            if fix_moved is None or not self._rewind_to(fix_moved.t_ns):
                self._restore(now)
                self.counters["fixes_rejected"] += 1
                return FixResult(fix.t_ns, FixStatus.REJECTED_TOO_OLD, math.nan, math.nan, math.nan, math.nan)
            fix = fix_moved
        self._flush()
        lever = self._lever
        hr = fix.road_heading_rad
        ux, uy = math.cos(hr), math.sin(hr)
        fx = self._x + lever * math.cos(self._h)
        fy = self._y + lever * math.sin(self._h)
        ex, ey = fix.x_m - fx, fix.y_m - fy
        nu = np.array([ux * ex + uy * ey, -uy * ex + ux * ey, wrap_angle_rad(hr - self._h)])
        r = np.diag([fix.sigma_along_m**2, fix.sigma_across_m**2, fix.sigma_heading_rad**2])
        if not self._initialised:
            self._initialise_from(fix)
            status, maha = FixStatus.INITIALISED, math.nan
        else:
            h = cv.fix_jacobian(self._h, hr, lever)
            maha = cv.mahalanobis_only(self._p, h, r, nu)
            gate = self.config.fix_gate_mahalanobis
            if gate is not None and maha > gate:
                self._replay_after(fix.t_ns)
                self.counters["fixes_rejected"] += 1
                return FixResult(fix.t_ns, FixStatus.REJECTED_GATE, float(nu[0]), float(nu[1]), float(nu[2]), maha)
            dx, self._p, maha = cv.kalman_update(self._p, h, r, nu)
            self._apply_correction(dx)
            status = FixStatus.APPLIED
        self._reset_block()
        self._last_fix_t_ns = fix.t_ns
        self._checkpoint()
        self._replay_after(fix.t_ns)
        self.counters["fixes_applied"] += 1
        return FixResult(fix.t_ns, status, float(nu[0]), float(nu[1]), float(nu[2]), maha)

    def _move_to_history_start(self, fix: LoopFix) -> LoopFix | None:
        """A fix up to ``max_dt_s`` before the oldest checkpoint, when nothing older was ever evicted (typically: the
        crossing happened just before the first sample): moved forward along the lane to the checkpoint's time by
        the speed then, its along sigma widened by the speed noise and half the move."""
        if not self._ckpts:
            return None
        snap = self._ckpts[0][0]
        t_ck = snap[0]
        gap_ns = t_ck - fix.t_ns
        if gap_ns <= 0 or gap_ns > self._max_dt_ns or self._evicted_t_ns >= 0 or self._hist_pruned:
            return None
        speed = self._s * snap[I_PV]
        move_m = speed * gap_ns * 1e-9
        hr = fix.road_heading_rad
        sigma_along = math.hypot(fix.sigma_along_m, 0.5 * move_m, self.config.speed_noise_mps * gap_ns * 1e-9)
        return LoopFix(
            t_ns=t_ck,
            x_m=fix.x_m + move_m * math.cos(hr),
            y_m=fix.y_m + move_m * math.sin(hr),
            road_heading_rad=hr,
            sigma_along_m=sigma_along,
            sigma_across_m=fix.sigma_across_m,
            sigma_heading_rad=fix.sigma_heading_rad,
        )

    def _initialise_from(self, fix: LoopFix) -> None:
        """Pose from the loop: heading = road heading, front bumper on the fix point; covariance from its sigmas."""
        hr = fix.road_heading_rad
        c, s = math.cos(hr), math.sin(hr)
        self._h = hr
        self._x = fix.x_m - self._lever * c
        self._y = fix.y_m - self._lever * s
        # rear = fix - lever * (cos h, sin h): d rear / d h = lever * (sin h, -cos h)
        j = np.array([[c, -s, self._lever * s], [s, c, -self._lever * c], [0.0, 0.0, 1.0]])
        r = np.diag([fix.sigma_along_m**2, fix.sigma_across_m**2, fix.sigma_heading_rad**2])
        p = self._p.copy()  # never changed in place: the checkpoints share it (history.py)
        p[0:3, :] = 0.0
        p[:, 0:3] = 0.0
        p[0:3, 0:3] = j @ r @ j.T
        self._p = p
        self._initialised = True

    # ------------------------------------------------------------------ outputs
    @property
    def initialised(self) -> bool:
        """True once a loop fix (or a start pose) has placed the reckoner in the local frame."""
        return self._initialised

    @property
    def t_ns(self) -> int:
        """Time of the current state (the last sample's), ns; -1 before the first sample or fix."""
        return self._t_ns

    def state(self) -> ReckonedState | None:
        """Current state (None before the first sample or fix). Does not change the filter.

        The same (immutable) object while the filter has not changed: asked for by the map aiding, the association
        and the report at one sample, it is computed once (its covariance propagates the pending block). The key is
        the time, the block's length and the mean; every change of the covariance alone goes through a checkpoint or
        a restore, which drop it."""
        if self._t_ns < 0:
            return None
        key = (self._t_ns, self._n, self._x, self._y, self._h, self._dist, self._speed, self._yaw_rate)
        cached = self._state_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        st = ReckonedState(
            t_ns=self._t_ns,
            x_m=self._x,
            y_m=self._y,
            heading_rad=wrap_angle_rad(self._h),
            speed_mps=self._speed,
            yaw_rate_rps=self._yaw_rate,
            distance_m=self._dist,
            cov_xy_h=self._pose_cov(),
        )
        self._state_cache = (key, st)
        return st

    def learned(self) -> LearnedParams:
        """Current estimate of the calibration parameters with their 1-sigma uncertainties."""
        p = self._block_cov()
        return LearnedParams(
            speed_scale=self._s,
            steering_offset_rad=self._b,
            understeer_gradient_s2pm=self._k,
            yaw_rate_bias_rps=self._bg,
            sigma_speed_scale=math.sqrt(max(float(p[cv.IS, cv.IS]), 0.0)),
            sigma_steering_offset_rad=math.sqrt(max(float(p[cv.IB, cv.IB]), 0.0)),
            sigma_understeer_gradient_s2pm=math.sqrt(max(float(p[cv.IK, cv.IK]), 0.0)),
            sigma_yaw_rate_bias_rps=math.sqrt(max(float(p[cv.IBG, cv.IBG]), 0.0)),
        )
