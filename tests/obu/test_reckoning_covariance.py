"""Measurement updates of the reckoning EKF."""

from __future__ import annotations

import numpy as np

from obu.reckoning import covariance as cv


def test_correlated_kalman_update_reduces_to_the_plain_one_and_stays_psd() -> None:
    rng = np.random.default_rng(5)
    a = rng.normal(size=(cv.N_STATE, cv.N_STATE))
    p = a @ a.T + np.eye(cv.N_STATE)
    h = rng.normal(size=cv.N_STATE)
    dx0, p0, _ = cv.kalman_update(p, h[None, :], np.array([[0.3]]), np.array([0.7]))
    dx1, p1 = cv.kalman_update_correlated(p, h, 0.3, 0.7, np.zeros(cv.N_STATE))
    assert np.allclose(dx0, dx1) and np.allclose(p0, p1)
    # a correlation that is physically possible (|m_i| <= sqrt(P_ii var)) keeps P symmetric positive semi-definite
    m = 0.5 * np.sqrt(np.diag(p) * 0.3) * np.sign(rng.normal(size=cv.N_STATE))
    m[1:] = 0.0
    _, p2 = cv.kalman_update_correlated(p, h, 0.3, 0.7, m)
    assert np.allclose(p2, p2.T) and np.all(np.linalg.eigvalsh(p2) > -1e-12)
    assert p2[0, 0] < p[0, 0]


def _reference_propagate_block(p: np.ndarray, *, dx_m: float, dy_m: float, heading_mid_rad: float,
                               speed_scale: float, a_s: float, a_b: float, a_k: float, a_bg: float,
                               var_along_m2: float, var_across_m2: float, var_heading_rad2: float, dist_m: float,
                               q_params: tuple[float, float, float, float], lane_decay: float,
                               lane_q: float) -> np.ndarray:
    """F P F' + Q written out entry by entry (the module docstring's model), as the covariance code first was."""
    import math

    f = np.eye(cv.N_STATE)
    f[cv.IW, cv.IW] = lane_decay
    px, py = -dy_m, dx_m
    f[cv.IX, cv.IH], f[cv.IY, cv.IH] = px, py
    inv_s = 1.0 / speed_scale
    f[cv.IX, cv.IS] = dx_m * inv_s + 0.5 * px * a_s
    f[cv.IY, cv.IS] = dy_m * inv_s + 0.5 * py * a_s
    for col, a in ((cv.IB, a_b), (cv.IK, a_k), (cv.IBG, a_bg)):
        f[cv.IX, col], f[cv.IY, col] = 0.5 * px * a, 0.5 * py * a
    f[cv.IH, cv.IS], f[cv.IH, cv.IB], f[cv.IH, cv.IK], f[cv.IH, cv.IBG] = a_s, a_b, a_k, a_bg
    out: np.ndarray = f @ p @ f.T
    c, s = math.cos(heading_mid_rad), math.sin(heading_mid_rad)
    d = abs(dist_m)
    var_lat = var_across_m2 + var_heading_rad2 * d * d / 3.0
    cov_lat_h = var_heading_rad2 * d / 2.0
    out[cv.IX, cv.IX] += c * c * var_along_m2 + s * s * var_lat
    out[cv.IY, cv.IY] += s * s * var_along_m2 + c * c * var_lat
    cross = c * s * (var_along_m2 - var_lat)
    out[cv.IX, cv.IY] += cross
    out[cv.IY, cv.IX] += cross
    out[cv.IX, cv.IH] += -s * cov_lat_h
    out[cv.IH, cv.IX] += -s * cov_lat_h
    out[cv.IY, cv.IH] += c * cov_lat_h
    out[cv.IH, cv.IY] += c * cov_lat_h
    out[cv.IH, cv.IH] += var_heading_rad2
    for i, q in zip((cv.IS, cv.IB, cv.IK, cv.IBG), q_params, strict=True):
        out[i, i] += q
    out[cv.IW, cv.IW] += lane_q
    return out


def test_block_propagation_is_bit_identical_to_the_entrywise_model_and_its_pose_block_to_the_full_one() -> None:
    rng = np.random.default_rng(11)
    for _ in range(200):
        a = rng.normal(size=(cv.N_STATE, cv.N_STATE))
        p = a @ a.T
        kw = {k: float(v) for k, v in dict(
            dx_m=rng.normal(0, 5), dy_m=rng.normal(0, 5), heading_mid_rad=rng.uniform(-4, 4),
            speed_scale=rng.uniform(0.9, 1.1), a_s=rng.normal(), a_b=rng.normal(), a_k=rng.normal(), a_bg=rng.normal(),
            var_along_m2=rng.uniform(0, 1e-2), var_across_m2=rng.uniform(0, 1e-2),
            var_heading_rad2=rng.uniform(0, 1e-4), dist_m=rng.normal(0, 5), lane_decay=rng.uniform(0.5, 1.0)).items()}
        q0, q1, q2, q3 = (float(v) for v in rng.uniform(0, 1e-6, size=4))
        q = (q0, q1, q2, q3)
        lane_q = float(rng.uniform(0, 1e-3))
        full = cv.propagate_block(p, **kw, q_params=q, lane_q=lane_q)
        ref = _reference_propagate_block(p, **kw, q_params=q, lane_q=lane_q)
        assert full.tobytes() == ref.tobytes()
        pose = cv.propagate_block_pose(p, **kw)
        assert np.array(pose).tobytes() == np.ascontiguousarray(full[0:3, 0:3]).tobytes()
