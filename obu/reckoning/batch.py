"""Vectorised replay: integrate a whole sample array between fixes with numpy (cumsum-based).

Same model and the same numerics as the online :class:`obu.reckoning.ekf.Reckoner` mean update (midpoint inputs
between consecutive samples, constant curvature per interval, exact chord along heading + dtheta/2), with the
parameters held constant over the array: the trajectory matches the online path to rounding (summation order).
No covariance (use the online filter for that). Frames and units as in :mod:`obu.reckoning.types`.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from obu.reckoning.kinematics import SteeringMap, chord_factor_array
from obu.reckoning.types import LearnedParams, YawSource
from obu.sample import MotionSample
from obu.vehicle import VehicleGeometry

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SampleArrays:
    """Reckoning inputs as arrays: time (ns), rear-axle speed before scaling (m/s), bicycle road-wheel angle before
    the offset (rad), gyro yaw rate (rad/s, NaN where absent)."""

    t_ns: npt.NDArray[np.int64]
    speed_mps: FloatArray
    delta_rad: FloatArray
    yaw_rate_rps: FloatArray


def samples_to_arrays(samples: Sequence[MotionSample], geometry: VehicleGeometry) -> SampleArrays:
    """Convert samples like the online path: rear-wheel mean, else all-four/front mean with the Ackermann factors
    (kinematic curvature tan(delta)/L), else the vehicle speed, else the left front; missing values held."""
    n = len(samples)
    cols = np.full((n, 8), np.nan)
    t = np.empty(n, dtype=np.int64)
    for i, s in enumerate(samples):
        t[i] = s.t_ns
        row = cols[i]
        for j, val in enumerate(
            (
                s.wheel_speed_fl_mps,
                s.wheel_speed_fr_mps,
                s.wheel_speed_rl_mps,
                s.wheel_speed_rr_mps,
                s.vehicle_speed_mps,
                s.steering_wheel_angle_rad,
                s.yaw_rate_rps,
            )
        ):
            if val is not None:
                row[j] = val
    delta = _hold(SteeringMap(geometry).road_wheel_array(cols[:, 5]))
    kappa = np.tan(np.nan_to_num(delta)) / geometry.wheelbase_m
    kl, kb = kappa * geometry.wheelbase_m, 0.5 * kappa * geometry.track_m
    f_l = np.sqrt((1.0 - kb) ** 2 + kl**2)
    f_r = np.sqrt((1.0 + kb) ** 2 + kl**2)
    fl, fr, rl, rr, vs = cols[:, 0], cols[:, 1], cols[:, 2], cols[:, 3], cols[:, 4]
    speed = np.where(np.isfinite(rl) & np.isfinite(rr), 0.5 * (rl + rr), np.nan)
    front = np.isfinite(fl) & np.isfinite(fr) & ~np.isfinite(speed)
    rear_sum = np.nan_to_num(rl) + np.nan_to_num(rr)
    rear_den = np.isfinite(rl) * (1.0 - kb) + np.isfinite(rr) * (1.0 + kb)
    speed = np.where(front, (fl + fr + rear_sum) / (f_l + f_r + rear_den), speed)
    speed = np.where(~np.isfinite(speed) & np.isfinite(vs), vs, speed)
    speed = np.where(~np.isfinite(speed) & np.isfinite(fl), fl / f_l, speed)
    return SampleArrays(t, _hold(speed), delta, cols[:, 6])


def _hold(a: FloatArray) -> FloatArray:
    """Forward-fill NaNs (the online path holds the previous value); leading NaNs become 0."""
    a = np.asarray(a, dtype=np.float64)
    ok = np.isfinite(a)
    if ok.all():
        return a
    idx = np.where(ok, np.arange(len(a)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = a[idx]
    out[~np.isfinite(out)] = 0.0
    return out


@dataclass(frozen=True, slots=True)
class BatchTrajectory:
    """Rear-axle-centre pose after each sample (local frame, m and rad, heading not wrapped), odometer (m)."""

    t_ns: npt.NDArray[np.int64]
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray
    distance_m: FloatArray


def integrate(
    arrays: SampleArrays,
    geometry: VehicleGeometry,
    params: LearnedParams | None = None,
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    yaw_source: YawSource = YawSource.STEERING,
) -> BatchTrajectory:
    """Integrate from the pose at ``arrays.t_ns[0]`` through every later sample (parameters held constant; the
    rear-axle side slip from ``geometry.rear_slip_gradient_s2pm``, as the online reckoner without a config override).

    ``yaw_source`` as in ``ReckonerConfig``: STEERING or GYRO (FUSED blends with state-dependent weights and is
    online only). Samples without a gyro value in GYRO mode are not supported here (NaN propagates).
    """
    p = params if params is not None else LearnedParams()
    t = arrays.t_ns
    dt = np.diff(t).astype(np.float64) * 1e-9
    v_mid = 0.5 * (arrays.speed_mps[1:] + arrays.speed_mps[:-1])
    vt = p.speed_scale * v_mid
    ds = vt * dt
    if yaw_source == YawSource.STEERING:
        d_mid = 0.5 * (arrays.delta_rad[1:] + arrays.delta_rad[:-1])
        dth = np.tan(d_mid - p.steering_offset_rad) / (geometry.wheelbase_m + p.understeer_gradient_s2pm * vt * vt)
        dth *= ds
    elif yaw_source == YawSource.GYRO:
        g_mid = 0.5 * (arrays.yaw_rate_rps[1:] + arrays.yaw_rate_rps[:-1])
        dth = (g_mid - p.yaw_rate_bias_rps) * dt
    else:
        raise ValueError(f"batch integration supports yaw_source steering or gyro, not {yaw_source!r}")
    x0, y0, h0 = start_pose
    h_after = h0 + np.cumsum(dth)
    h_mid = h_after - 0.5 * dth
    kr = geometry.rear_slip_gradient_s2pm
    if kr:  # rear-axle side slip, as online: the chord K_r * a_y to the outside of the heading
        h_mid = h_mid - kr * vt * dth / np.where(dt > 0.0, dt, 1.0)
    chord = ds * chord_factor_array(dth)
    x = np.concatenate(([x0], x0 + np.cumsum(chord * np.cos(h_mid))))
    y = np.concatenate(([y0], y0 + np.cumsum(chord * np.sin(h_mid))))
    h = np.concatenate(([h0], h_after))
    dist = np.concatenate(([0.0], np.cumsum(ds)))
    return BatchTrajectory(t, x, y, h, dist)


def segment_bounds(t_ns: npt.NDArray[np.int64], fix_t_ns: Sequence[int]) -> list[tuple[int, int]]:
    """Index ranges [i0, i1) of the samples between consecutive fix times (for replaying drive segments)."""
    cuts = np.searchsorted(t_ns, np.asarray(sorted(fix_t_ns), dtype=np.int64))
    edges = [0, *[int(c) for c in cuts], len(t_ns)]
    return [(a, b) for a, b in itertools.pairwise(edges) if b > a]


__all__ = ["BatchTrajectory", "SampleArrays", "integrate", "samples_to_arrays", "segment_bounds"]
