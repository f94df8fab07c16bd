"""Closed-form covariance propagation over a block of samples, and the loop-fix measurement model.

Error state (8): ``[x_m, y_m, heading_rad, speed_scale, steering_offset_rad, understeer_s2pm, yaw_bias_rps,
lane_offset_m]`` (indices ``IX .. IBG, IW``), local frame, reference point the rear-axle centre. ``lane_offset_m``
is the driver's lateral offset of the front bumper from the lane centre (left +), a first-order Gauss-Markov
process used only by lane-keeping measurements (:meth:`obu.reckoning.ekf.Reckoner.update_lane_keeping`): over a
block of ``T`` seconds it decays by ``exp(-T / tau)`` and gains the variance ``sigma^2 (1 - exp(-2 T / tau))``.

The mean is integrated per sample in plain floats (see :mod:`obu.reckoning.ekf`); the covariance is propagated once
per block of N samples (``ReckonerConfig.cov_block_samples``) with the block's accumulated motion, treating the
block as one arc: displacement ``(dx, dy)``, heading change, and the per-sample sums of the heading sensitivities
``A_p = d(heading change)/d(p)`` for each parameter p. Within the block, a heading perturbation at its middle moves
the end position by ``perp(d) * A_p / 2`` (midpoint approximation, second order in the block length: a 16-sample
block at 20 m/s is ~4 m). Process noise per block (random walks, per metre of path ``D`` or per second ``T``):
along the block direction ``q_along * D`` plus white speed noise; across it ``q_across * D``; heading
``q_h * D`` with the matching position-heading terms of an integrated random walk (``q_h D^2/2``, ``q_h D^3/3``).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

IX, IY, IH, IS, IB, IK, IBG, IW = range(8)
N_STATE = 8
PARAMS = slice(IS, IBG + 1)  # the learned calibration parameters

FloatArray = npt.NDArray[np.float64]


# flat indices (row * N_STATE + col) of the block Jacobian's non-identity entries, in _jacobian's value order
_F_FLAT = np.array([r * N_STATE + c for r, c in (
    (IW, IW), (IX, IH), (IY, IH), (IX, IS), (IY, IS), (IX, IB), (IY, IB), (IX, IK), (IY, IK), (IX, IBG), (IY, IBG),
    (IH, IS), (IH, IB), (IH, IK), (IH, IBG))], dtype=np.intp)
# flat indices of the process noise entries, in propagate_block's value order (all distinct)
_Q_FLAT = np.array([r * N_STATE + c for r, c in (
    (IX, IX), (IY, IY), (IX, IY), (IY, IX), (IX, IH), (IH, IX), (IY, IH), (IH, IY), (IH, IH), (IS, IS), (IB, IB),
    (IK, IK), (IBG, IBG), (IW, IW))], dtype=np.intp)


_EYE = np.eye(N_STATE)  # copied, not rebuilt: np.eye costs 5x a copy
_ZEROS = np.zeros((N_STATE, N_STATE))  # filled by put (flat indices)


def _jacobian(dx_m: float, dy_m: float, speed_scale: float, a_s: float, a_b: float, a_k: float, a_bg: float,
              lane_decay: float) -> FloatArray:
    """F of one block (identity but for the position/heading rows' sensitivities and the lane offset's decay)."""
    f = _EYE.copy()
    px, py = -dy_m, dx_m  # perp(d): derivative of the end position w.r.t. the start heading
    inv_s = 1.0 / speed_scale
    f.put(_F_FLAT, (
        lane_decay, px, py,
        dx_m * inv_s + 0.5 * px * a_s, dy_m * inv_s + 0.5 * py * a_s,
        0.5 * px * a_b, 0.5 * py * a_b,
        0.5 * px * a_k, 0.5 * py * a_k,
        0.5 * px * a_bg, 0.5 * py * a_bg,
        a_s, a_b, a_k, a_bg,
    ))  # fmt: skip
    return f


def _pose_noise(heading_mid_rad: float, var_along_m2: float, var_across_m2: float, var_heading_rad2: float,
                dist_m: float) -> tuple[float, float, float, float, float, float]:
    """The block's pose process noise: ``(Qxx, Qyy, Qxy, Qxh, Qyh, Qhh)``."""
    c, s = math.cos(heading_mid_rad), math.sin(heading_mid_rad)
    # integrated heading random walk: lateral position variance and its covariance with heading
    d = abs(dist_m)
    var_lat = var_across_m2 + var_heading_rad2 * d * d / 3.0
    cov_lat_h = var_heading_rad2 * d / 2.0
    return (c * c * var_along_m2 + s * s * var_lat, s * s * var_along_m2 + c * c * var_lat,
            c * s * (var_along_m2 - var_lat), -s * cov_lat_h, c * cov_lat_h, var_heading_rad2)


def propagate_block(
    p: FloatArray,
    dx_m: float,
    dy_m: float,
    heading_mid_rad: float,
    speed_scale: float,
    a_s: float,
    a_b: float,
    a_k: float,
    a_bg: float,
    var_along_m2: float,
    var_across_m2: float,
    var_heading_rad2: float,
    dist_m: float,
    lane_decay: float = 1.0,
    *,
    q_params: tuple[float, float, float, float],
    lane_q: float = 0.0,
) -> FloatArray:
    """Return F P F' + Q for one block (see the module docstring); ``q_params`` are the parameter variances added,
    ``lane_decay`` / ``lane_q`` the lane offset's Gauss-Markov decay factor and added variance over the block."""
    f = _jacobian(dx_m, dy_m, speed_scale, a_s, a_b, a_k, a_bg, lane_decay)
    qxx, qyy, qxy, qxh, qyh, qhh = _pose_noise(heading_mid_rad, var_along_m2, var_across_m2, var_heading_rad2, dist_m)
    q = _ZEROS.copy()
    q.put(_Q_FLAT, (qxx, qyy, qxy, qxy, qxh, qxh, qyh, qyh, qhh, *q_params, lane_q))  # cheaper than a fancy +=
    out: FloatArray = f @ p @ f.T + q  # the other entries add 0.0: bit-identical
    return out


def propagate_block_pose(
    p: FloatArray,
    dx_m: float,
    dy_m: float,
    heading_mid_rad: float,
    speed_scale: float,
    a_s: float,
    a_b: float,
    a_k: float,
    a_bg: float,
    var_along_m2: float,
    var_across_m2: float,
    var_heading_rad2: float,
    dist_m: float,
    lane_decay: float = 1.0,
) -> tuple[float, ...]:
    """The ``[x, y, heading]`` block of :func:`propagate_block`, row-major (9 floats), bit-identical to it: the same
    product F P F', only the pose block's noise added (the same additions, in plain floats)."""
    f = _jacobian(dx_m, dy_m, speed_scale, a_s, a_b, a_k, a_bg, lane_decay)
    xx, xy, xh, yx, yy, yh, hx, hy, hh = (f @ p @ f.T)[0:3, 0:3].ravel().tolist()
    qxx, qyy, qxy, qxh, qyh, qhh = _pose_noise(heading_mid_rad, var_along_m2, var_across_m2, var_heading_rad2, dist_m)
    return (xx + qxx, xy + qxy, xh + qxh, yx + qxy, yy + qyy, yh + qyh, hx + qxh, hy + qyh, hh + qhh)


def fix_jacobian(heading_rad: float, road_heading_rad: float, lever_m: float) -> FloatArray:
    """H (3x7) of the loop measurement [along, across, heading] of the front bumper in road coordinates.

    Front bumper = rear-axle centre + lever * (cos h, sin h); along/across = projections on the road's unit vectors
    u = (cos hr, sin hr), n = (-sin hr, cos hr).
    """
    ux, uy = math.cos(road_heading_rad), math.sin(road_heading_rad)
    nx, ny = -uy, ux
    dfx, dfy = -lever_m * math.sin(heading_rad), lever_m * math.cos(heading_rad)
    h = np.zeros((3, N_STATE))
    h[0, IX], h[0, IY], h[0, IH] = ux, uy, ux * dfx + uy * dfy
    h[1, IX], h[1, IY], h[1, IH] = nx, ny, nx * dfx + ny * dfy
    h[2, IH] = 1.0
    return h


def kalman_update(
    p: FloatArray, h: FloatArray, r: FloatArray, innovation: FloatArray
) -> tuple[FloatArray, FloatArray, float]:
    """EKF update (Joseph form). Returns (state correction dx, posterior P, Mahalanobis distance of the innovation)."""
    s = h @ p @ h.T + r
    s_inv = np.linalg.inv(s)
    mahalanobis = math.sqrt(max(float(innovation @ s_inv @ innovation), 0.0))
    k = p @ h.T @ s_inv
    dx: FloatArray = k @ innovation
    i_kh = np.eye(p.shape[0]) - k @ h
    p_new: FloatArray = i_kh @ p @ i_kh.T + k @ r @ k.T
    p_new = 0.5 * (p_new + p_new.T)
    return dx, p_new, mahalanobis


def mahalanobis_only(p: FloatArray, h: FloatArray, r: FloatArray, innovation: FloatArray) -> float:
    s = h @ p @ h.T + r
    return math.sqrt(max(float(innovation @ np.linalg.solve(s, innovation)), 0.0))
