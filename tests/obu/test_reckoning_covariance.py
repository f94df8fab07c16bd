"""Measurement updates of the reckoning EKF."""

from __future__ import annotations

import numpy as np

from obu.reckoning import covariance as cv


def _kalman_update_correlated(p: np.ndarray, h: np.ndarray, var: float, innovation: float,
                              m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scalar EKF update whose measurement noise (variance ``var``) is correlated with the state error: ``m`` =
    cov(state error, measurement noise). S = h P h' + var + 2 h m, K = (P h' + m) / S, P+ = P - K S K' (the dense
    form the fused reckoner's gyro-consistency update was first written in)."""
    ph = p @ h + m
    s = float(h @ p @ h) + var + 2.0 * float(h @ m)
    k = ph / s
    p_new = p - np.outer(k, k) * s
    return k * innovation, 0.5 * (p_new + p_new.T)


def test_correlated_kalman_update_reduces_to_the_plain_one_and_stays_psd() -> None:
    rng = np.random.default_rng(5)
    a = rng.normal(size=(cv.N_STATE, cv.N_STATE))
    p = a @ a.T + np.eye(cv.N_STATE)
    h = rng.normal(size=cv.N_STATE)
    dx0, p0, _ = cv.kalman_update(p, h[None, :], np.array([[0.3]]), np.array([0.7]))
    dx1, p1 = _kalman_update_correlated(p, h, 0.3, 0.7, np.zeros(cv.N_STATE))
    assert np.allclose(dx0, dx1) and np.allclose(p0, p1)
    # a correlation that is physically possible (|m_i| <= sqrt(P_ii var)) keeps P symmetric positive semi-definite
    m = 0.5 * np.sqrt(np.diag(p) * 0.3) * np.sign(rng.normal(size=cv.N_STATE))
    m[1:] = 0.0
    _, p2 = _kalman_update_correlated(p, h, 0.3, 0.7, m)
    assert np.allclose(p2, p2.T) and np.all(np.linalg.eigvalsh(p2) > -1e-12)
    assert p2[0, 0] < p[0, 0]


def test_fused_gyro_consistency_update_is_the_dense_correlated_update() -> None:
    """The fused reckoner's per-block update (written with P's rows as floats, its h and m sparse) against the dense
    form: the same correction of every state and the same posterior P, and the same next blend weight."""
    import copy
    import math

    from bench.bench_reckoning import GEOMETRY, synthetic_samples
    from obu.reckoning.ekf import Reckoner
    from obu.reckoning.types import ReckonerConfig, YawSource

    rk = Reckoner(GEOMETRY, config=ReckonerConfig(yaw_source=YawSource.FUSED))
    samples = synthetic_samples(100)
    for s in samples[:17]:  # into the second block: the weight is between 0 and 1 (cold start, it falls)
        rk.step(s)
    for s in samples[17:]:  # stop at the block's last sample: the pending sums are non-zero
        if rk._n == rk._block_n - 1:
            break
        rk.step(s)
    assert rk._bdtg > 0.0 and 0.0 < rk._w < 1.0
    before = copy.deepcopy(rk)
    rk._p = before._p = rk._block_cov()  # as _flush does, before the update
    rk._gyro_consistency_update()
    t = before._bdtg
    h = np.zeros(cv.N_STATE)
    h[cv.IBG], h[cv.IB], h[cv.IK], h[cv.IS] = 1.0, before._yb / t, before._yk / t, before._ys / t
    qg, qs, w = before._bqg, before._bqs, before._w
    m_h = -((1.0 - w) * qg - w * qs) / t
    hm, lever = 0.5 * (before._h + before._bh0), 0.5 * abs(before._bds)
    m = np.zeros(cv.N_STATE)
    m[cv.IH], m[cv.IX], m[cv.IY] = m_h, -math.sin(hm) * lever * m_h, math.cos(hm) * lever * m_h
    innovation = (before._gsum - before._ysum) / t - before._bg
    dx, p_ref = _kalman_update_correlated(before._p, h, (qg + qs) / (t * t), innovation, m)
    assert np.allclose(rk._p, p_ref, rtol=1e-10, atol=1e-18)
    for name, i in (("_x", cv.IX), ("_y", cv.IY), ("_h", cv.IH), ("_s", cv.IS), ("_b", cv.IB), ("_k", cv.IK),
                    ("_bg", cv.IBG), ("_wl", cv.IW)):
        assert math.isclose(getattr(rk, name), getattr(before, name) + float(dx[i]), rel_tol=1e-12, abs_tol=1e-15)
    # the blend weight from the posterior's parameter block, dense
    n = max(1.0, before.config.fusion_horizon_m / abs(before._bds))
    ag = np.array([0.0, 0.0, 0.0, -t])
    d = np.array([before._ys, before._yb, before._yk, 0.0]) - ag
    pd = p_ref[cv.PARAMS, cv.PARAMS] @ d
    w_ref = min(1.0, max(0.0, (qg - n * float(pd @ ag)) / (qg + qs + n * float(d @ pd))))
    assert math.isclose(rk._w, w_ref, rel_tol=1e-9) and rk._w != w  # it moved: the test sees the update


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
