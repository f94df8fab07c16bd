"""Pose measurements of the reckoner: start pose, added pose noise, generic pose measurements and lane keeping.

:class:`PoseMixin` is part of :class:`obu.reckoning.ekf.Reckoner` (split out for size; pure, no I/O, no clock).
Measurements are made at the current time (the last sample's), kept in the reckoner's history
(:mod:`obu.reckoning.history`) and re-applied when a later loop fix rewinds past them.

* :meth:`PoseMixin.update_pose`: a point of the vehicle (front bumper or rear-axle centre) measured along and/or
  across a direction, and/or the heading, each with a white 1-sigma.
* :meth:`PoseMixin.update_lane_keeping`: "the front bumper is on the lane's centre line, give or take the driver's
  own offset in the lane". That offset (SDLP) wanders slowly, so it is not white noise: it is the Gauss-Markov state
  ``lane_offset_m`` of the filter (:mod:`obu.reckoning.covariance`, stationary 1-sigma and correlation time given
  with the measurement), started afresh (mean 0, variance sigma^2, uncorrelated) when the lane keeping begins
  (``restart``: after a manoeuvre, in a new lane), and carried between measurements. Successive measurements then
  share the offset instead of each pulling the pose towards the centre line: while the lane is kept, the map tells
  the filter how the reckoning drifts against the lane (faster than the offset can move), and only slowly where in
  the lane the vehicle is.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from obu.reckoning import covariance as cv
from obu.reckoning.types import FixResult, FixStatus, wrap_angle_rad

__all__ = ["PoseMeasurement", "PoseMixin"]


@dataclass(frozen=True, slots=True)
class PoseMeasurement:
    """A pose measurement kept for replay: rows are (component, sigma), component 0 along ``direction``, 1 across
    it, 2 heading; ``lever_m`` from the rear-axle centre to the measured point along the heading. ``lane`` True: the
    across row also contains the lane offset state (:meth:`PoseMixin.update_lane_keeping`), with its model
    ``lane_sigma_m`` / ``lane_corr_s``, restarted first when ``restart``. ``curvature_per_m``: the measured heading
    is a road's heading at the vehicle's position, which turns by that much per metre along ``direction``."""

    t_ns: int
    x_m: float
    y_m: float
    direction_rad: float
    heading_rad: float
    rows: tuple[tuple[int, float], ...]
    lever_m: float
    gate_mahalanobis: float | None
    lane: bool = False
    restart: bool = False
    lane_sigma_m: float = 0.0
    lane_corr_s: float = 0.0
    curvature_per_m: float = 0.0


def _check_positive(where: str, name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"Reckoner.{where}: {name} must be finite and > 0, got {value!r}")


class PoseMixin:
    """Pose measurements of :class:`obu.reckoning.ekf.Reckoner` (see the module docstring)."""

    _t_ns: int
    _x: float
    _y: float
    _h: float
    _wl: float
    _wl_sigma: float
    _wl_tau: float
    _n: int
    _p: np.ndarray
    _lever: float
    _initialised: bool
    _meas: deque[PoseMeasurement]

    if TYPE_CHECKING:
        def _flush(self) -> None: ...
        def _reset_block(self) -> None: ...
        def _checkpoint(self) -> None: ...
        def _apply_correction(self, dx: Sequence[float] | np.ndarray) -> None: ...

    def set_pose(self, x_m: float, y_m: float, heading_rad: float, *, sigma_along_m: float, sigma_across_m: float,
                 sigma_heading_rad: float) -> None:
        """Place the reckoner in the map frame: rear-axle centre ``(x_m, y_m)``, heading, with 1-sigma along and
        across the heading and of the heading (a start pose known from elsewhere, e.g. the end of the last trip).

        The pose covariance is replaced (no correlation with the learned parameters); afterwards the reckoner is
        ``initialised``, so the first loop fix is a measurement, not a reset. Applies at the current time (before
        the first sample: at the first sample's time)."""
        for name, value in (("sigma_along_m", sigma_along_m), ("sigma_across_m", sigma_across_m),
                            ("sigma_heading_rad", sigma_heading_rad)):
            _check_positive("set_pose", name, value)
        if not all(math.isfinite(v) for v in (x_m, y_m, heading_rad)):
            raise ValueError(f"Reckoner.set_pose: pose must be finite, got {(x_m, y_m, heading_rad)!r}")
        self._flush()
        self._x, self._y, self._h = x_m, y_m, heading_rad
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        rot = np.array([[c, -s], [s, c]])
        p = self._p.copy()  # never changed in place: the checkpoints share it (history.py)
        p[0:3, :] = 0.0
        p[:, 0:3] = 0.0
        p[0:2, 0:2] = rot @ np.diag([sigma_along_m**2, sigma_across_m**2]) @ rot.T
        p[cv.IH, cv.IH] = sigma_heading_rad**2
        self._p = p
        self._initialised = True
        self._reset_block()
        self._checkpoint()

    def add_pose_noise(self, *, sigma_xy_m: float = 0.0, sigma_heading_rad: float = 0.0) -> None:
        """Widen the pose covariance now (variances added: ``sigma_xy_m^2`` to x and y, ``sigma_heading_rad^2`` to
        the heading), e.g. when measurements keep contradicting it: an assumption behind it (a loop fix's heading)
        did not hold."""
        for name, value in (("sigma_xy_m", sigma_xy_m), ("sigma_heading_rad", sigma_heading_rad)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"Reckoner.add_pose_noise: {name} must be finite and >= 0, got {value!r}")
        self._flush()
        p = self._p.copy()  # never changed in place: the checkpoints share it (history.py)
        p[cv.IX, cv.IX] += sigma_xy_m**2
        p[cv.IY, cv.IY] += sigma_xy_m**2
        p[cv.IH, cv.IH] += sigma_heading_rad**2
        self._p = p
        self._checkpoint()

    def _check_now(self, where: str, t_ns: int, x_m: float, y_m: float, direction_rad: float) -> None:
        if not self._initialised:
            raise ValueError(f"Reckoner.{where}: not initialised (no loop fix or start pose yet)")
        if t_ns != self._t_ns:
            raise ValueError(f"Reckoner.{where}: t_ns {t_ns} is not the current time {self._t_ns}")
        if not all(math.isfinite(v) for v in (x_m, y_m, direction_rad)):
            raise ValueError(f"Reckoner.{where}: measurement values must be finite")

    def update_pose(
        self,
        t_ns: int,
        x_m: float,
        y_m: float,
        direction_rad: float,
        *,
        sigma_along_m: float | None = None,
        sigma_across_m: float | None = None,
        heading_rad: float | None = None,
        sigma_heading_rad: float | None = None,
        point: str = "front_bumper",
        gate_mahalanobis: float | None = None,
        heading_curvature_per_m: float = 0.0,
    ) -> FixResult:
        """A generic pose measurement at the current time ``t_ns`` (the last sample's; anything else raises).

        ``point`` (``"front_bumper"`` or ``"rear_axle"``) was measured at ``(x_m, y_m)``, and only the components
        whose sigma is given are used: along ``direction_rad`` (``sigma_along_m``), across it (left +,
        ``sigma_across_m``) and the heading (``heading_rad`` with ``sigma_heading_rad``). E.g. "the front bumper is
        on a lane's centre line" is the line's point nearest to the bumper with the line's heading and only
        ``sigma_across_m``. Gated when ``gate_mahalanobis`` is given (rejected above it; nothing changes). The
        measurement is kept in the history and re-applied when a later loop fix rewinds past it. Returns a
        :class:`FixResult` (innovations: measured minus predicted; status ``applied`` or ``rejected_gate``).

        ``heading_curvature_per_m`` (1/m, left +): the measured heading is not a constant but the road's heading
        where the vehicle is ("parallel to the lane"), and on a curve that heading moves with the vehicle's position
        along ``direction_rad``. The heading row then also depends on the position (``d heading_meas / d along =
        curvature``), so that an along-track uncertainty of sigma metres counts as ``curvature * sigma`` of heading
        uncertainty and the update shares the innovation between the heading and the position along the curve,
        as the covariance says, instead of putting it all on the heading (and, through their correlation, a wrong
        shift along). The position is the rear-axle centre's (the body point's dependence on the heading, second
        order for a body parallel to the road, is left out).
        """
        self._check_now("update_pose", t_ns, x_m, y_m, direction_rad)
        if point not in ("front_bumper", "rear_axle"):
            raise ValueError(f"Reckoner.update_pose: point must be 'front_bumper' or 'rear_axle', got {point!r}")
        rows: list[tuple[int, float]] = []
        for kind, sigma in ((0, sigma_along_m), (1, sigma_across_m), (2, sigma_heading_rad)):
            if sigma is None:
                continue
            _check_positive("update_pose", "sigmas", sigma)
            rows.append((kind, sigma))
        if (heading_rad is None) != (sigma_heading_rad is None):
            raise ValueError("Reckoner.update_pose: give heading_rad and sigma_heading_rad together")
        if not rows:
            raise ValueError("Reckoner.update_pose: no component to measure (give at least one sigma)")
        if heading_rad is not None and not math.isfinite(heading_rad):
            raise ValueError("Reckoner.update_pose: measurement values must be finite")
        if not math.isfinite(heading_curvature_per_m):
            raise ValueError("Reckoner.update_pose: heading_curvature_per_m must be finite")
        meas = PoseMeasurement(t_ns, x_m, y_m, direction_rad, heading_rad or 0.0, tuple(rows),
                               self._lever if point == "front_bumper" else 0.0, gate_mahalanobis,
                               curvature_per_m=heading_curvature_per_m if heading_rad is not None else 0.0)
        return self._measure(meas)

    def update_lane_keeping(
        self,
        t_ns: int,
        x_m: float,
        y_m: float,
        direction_rad: float,
        *,
        sigma_m: float,
        offset_sigma_m: float,
        offset_corr_s: float,
        restart: bool,
        gate_mahalanobis: float | None = None,
    ) -> FixResult:
        """Lane keeping at the current time ``t_ns``: the front bumper is across ``direction_rad`` from the lane
        centre point ``(x_m, y_m)`` by the driver's lane offset (the filter's Gauss-Markov state, stationary 1-sigma
        ``offset_sigma_m``, correlation time ``offset_corr_s``) plus white noise ``sigma_m``. ``restart``: the
        offset is a fresh draw (mean 0, variance ``offset_sigma_m^2``, uncorrelated with the rest) before this
        measurement: the lane keeping starts (first measurement, after a manoeuvre, another lane). Gated like
        :meth:`update_pose` (a rejected measurement changes nothing, not even the restart); kept for replay.
        Returns a :class:`FixResult` whose ``innovation_across_m`` is the measured minus the predicted offset."""
        self._check_now("update_lane_keeping", t_ns, x_m, y_m, direction_rad)
        for name, value in (("sigma_m", sigma_m), ("offset_sigma_m", offset_sigma_m),
                            ("offset_corr_s", offset_corr_s)):
            _check_positive("update_lane_keeping", name, value)
        meas = PoseMeasurement(t_ns, x_m, y_m, direction_rad, 0.0, ((1, sigma_m),), self._lever, gate_mahalanobis,
                               lane=True, restart=restart, lane_sigma_m=offset_sigma_m, lane_corr_s=offset_corr_s)
        return self._measure(meas)

    def _measure(self, meas: PoseMeasurement) -> FixResult:
        self._flush()
        result = self._pose_update(meas)
        if result.applied:
            self._meas.append(meas)
        return result

    def _pose_update(self, m: PoseMeasurement) -> FixResult:
        """Apply one pose measurement to the committed state (the block is flushed first)."""
        if self._n:
            self._flush()
        lever = m.lever_m
        ux, uy = math.cos(m.direction_rad), math.sin(m.direction_rad)
        px = self._x + lever * math.cos(self._h)
        py = self._y + lever * math.sin(self._h)
        ex, ey = m.x_m - px, m.y_m - py
        full_nu = [ux * ex + uy * ey, -uy * ex + ux * ey, wrap_angle_rad(m.heading_rad - self._h)]
        full_h = cv.fix_jacobian(self._h, m.direction_rad, lever)
        if m.curvature_per_m:  # heading_meas(x) - h: d/d(position) = curvature along the direction
            full_h[2, cv.IX] -= m.curvature_per_m * ux
            full_h[2, cv.IY] -= m.curvature_per_m * uy
        p = self._p
        wl = self._wl
        if m.lane:
            if m.restart:
                p = p.copy()
                p[cv.IW, :] = 0.0
                p[:, cv.IW] = 0.0
                p[cv.IW, cv.IW] = m.lane_sigma_m**2
                wl = 0.0
            # predicted centre point = bumper - offset * normal: the across innovation gains + offset, d/d(offset) -1
            full_nu[1] += wl
            full_h[1, cv.IW] = -1.0
        idx = [kind for kind, _ in m.rows]
        h = full_h[idx, :]
        nu = np.array([full_nu[k] for k in idx])
        r = np.diag([sigma * sigma for _, sigma in m.rows])
        maha = cv.mahalanobis_only(p, h, r, nu)
        inn = tuple(full_nu[k] if k in idx else math.nan for k in range(3))
        if m.gate_mahalanobis is not None and maha > m.gate_mahalanobis:
            return FixResult(m.t_ns, FixStatus.REJECTED_GATE, inn[0], inn[1], inn[2], maha)
        if m.lane:
            self._wl, self._wl_sigma, self._wl_tau = wl, m.lane_sigma_m, m.lane_corr_s
        dx, self._p, maha = cv.kalman_update(p, h, r, nu)
        self._apply_correction(dx)
        self._reset_block()
        self._checkpoint()  # replaces the pre-update one at this time: a rewind to a later time keeps the update
        return FixResult(m.t_ns, FixStatus.APPLIED, inn[0], inn[1], inn[2], maha)
