"""Fused yaw source of the reckoner: the gyro-consistency measurement and the blend weight (pure, no I/O).

:class:`FusedMixin` is part of :class:`obu.reckoning.ekf.Reckoner` (split out for size); it is used only with
``ReckonerConfig.yaw_source = fused``, where the heading increment of each sample is ``(1 - w)`` times the gyro's
plus ``w`` times the steering's (see :mod:`obu.reckoning.ekf`).
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING

import numpy as np

from obu.reckoning import covariance as cv

if TYPE_CHECKING:
    from obu.reckoning.types import ReckonerConfig

# P's parameter columns IS, IB, IK, IBG (3 .. 6) of every row, from its row-major bytes (native, as tobytes; every
# field 8-aligned): 8 x (skip 3 floats, 4 floats, skip 1)
_PARAM_COLS = struct.Struct("24x4d8x" * cv.N_STATE).unpack
_HALF = np.full((cv.N_STATE, cv.N_STATE), 0.5)  # a multiply by an array costs less than by a scalar


class FusedMixin:
    """Block-level updates of the fused yaw source (see the module docstring)."""

    config: ReckonerConfig
    _p: np.ndarray
    _x: float
    _y: float
    _h: float
    _s: float
    _b: float
    _k: float
    _bg: float
    _wl: float
    _bh0: float
    _bds: float
    _bdt: float
    _bdtg: float
    _gsum: float
    _ysum: float
    _ys: float
    _yb: float
    _yk: float
    _bqg: float
    _bqs: float
    _w: float

    def _gyro_consistency_update(self) -> None:
        """Fused mode: the block-mean gyro minus steering-derived yaw rate measures the gyro bias (and b, K, s).

        Both sensors' errors are modelled as exponentially correlated; over a block of ``t`` seconds (shorter than
        the correlation times) their white-noise equivalents give the variance (Q_gyro + Q_steer) / t^2 of the
        mean difference, ``Q`` = accumulated heading variances. That noise is correlated with the heading noise of
        the blended increment (weight w on the steering): cov = -((1 - w) Q_gyro - w Q_steer) / t, zero for the
        inverse-variance weight; the update accounts for it (and for the lateral position it drives, D/2 lever).
        """
        t = self._bdtg
        innovation = (self._gsum - self._ysum) / t - self._bg
        # h (nonzero on the parameters) and m (on the pose) have disjoint supports, so h m = 0, h P h' = h (P h' + m)
        # and the update is S = h ph + var, dx = ph * innovation / S, P+ = P - b b' (b = ph / sqrt(S)), ph = P h' + m;
        # in floats but for P+ (numpy's per-call cost exceeds the arithmetic); the tests keep the dense form
        hs, hb, hk = self._ys / t, self._yb / t, self._yk / t
        qg, qs, w = self._bqg, self._bqs, self._w
        var = (qg + qs) / (t * t)
        m_h = -((1.0 - w) * qg - w * qs) / t
        hm = 0.5 * (self._h + self._bh0)
        lever = 0.5 * abs(self._bds)
        p = self._p
        e = _PARAM_COLS(p.tobytes())  # e[4 i + j]: P[i, IS + j], the columns P h' reads
        p0 = e[0] * hs + e[1] * hb + e[2] * hk + e[3] + -math.sin(hm) * lever * m_h  # + m (x, y, heading)
        p1 = e[4] * hs + e[5] * hb + e[6] * hk + e[7] + math.cos(hm) * lever * m_h
        p2 = e[8] * hs + e[9] * hb + e[10] * hk + e[11] + m_h
        p3 = e[12] * hs + e[13] * hb + e[14] * hk + e[15]
        p4 = e[16] * hs + e[17] * hb + e[18] * hk + e[19]
        p5 = e[20] * hs + e[21] * hb + e[22] * hk + e[23]
        p6 = e[24] * hs + e[25] * hb + e[26] * hk + e[27]
        p7 = e[28] * hs + e[29] * hb + e[30] * hk + e[31]
        s = p3 * hs + p4 * hb + p5 * hk + p6 + var
        c = 1.0 / math.sqrt(s)
        b = (p0 * c, p1 * c, p2 * c, p3 * c, p4 * c, p5 * c, p6 * c, p7 * c)
        r = np.array(b, ndmin=2)
        y = p - np.dot(r.T, r)  # P - b b' (each entry the one product b_i b_j, as np.outer)
        y += y.T.copy()  # symmetrised: (y + y') / 2, the transpose copied first (cheaper than a strided add)
        y *= _HALF
        self._p = y
        gain = innovation / s
        self._x += p0 * gain
        self._y += p1 * gain
        self._h += p2 * gain
        self._s += p3 * gain
        self._b += p4 * gain
        self._k += p5 * gain
        self._bg += p6 * gain
        self._wl += p7 * gain
        self._update_blend_weight(qg, qs, e, b[3:7])

    def _update_blend_weight(self, qg: float, qs: float, e: tuple[float, ...], b: tuple[float, ...]) -> None:
        """Minimum-variance weight of the steering in the fused heading increment, for the next blocks.

        The two increments (gyro minus bias, steering-derived) err by white parts (Q_gyro, Q_steer per block) and
        by their parameter errors, correlated through P: sensitivities a_g (gyro: -t on the bias) and a_s (steering:
        b, K, s). Over a horizon of n blocks (``fusion_horizon_m`` / block distance: parameter errors add up
        coherently, n^2, white ones n) the heading error variance of the blend (1 - w) g + w s is minimised by
        w = (Q_g - n d' P a_g) / (Q_g + Q_s + n d' P d), d = a_s - a_g, clipped to [0, 1]. An uncertain gyro bias
        (cold start) leans on the steering; a known one on the gyro (its white noise is far smaller).

        P is the posterior of :meth:`_gyro_consistency_update`: its parameter block recomputed here in floats from
        the prior's parameter columns ``e`` (as there) and ``b`` (the update's vector on IS .. IBG) with the numpy
        form's operations, ((e_ij - b_i b_j) + (e_ji - b_i b_j)) / 2 (on the diagonal that is e_ii - b_i b_i).
        """
        dist = abs(self._bds)
        if dist <= 0.0 or dist / self._bdt <= 0.0:
            return
        n = max(1.0, self.config.fusion_horizon_m / dist)
        t = self._bdtg
        bs, bb, bk, bg = b
        o = bs * bb
        sb = ((e[13] - o) + (e[16] - o)) * 0.5
        o = bs * bk
        sk = ((e[14] - o) + (e[20] - o)) * 0.5
        o = bs * bg
        sg = ((e[15] - o) + (e[24] - o)) * 0.5
        o = bb * bk
        bk_ = ((e[18] - o) + (e[21] - o)) * 0.5
        o = bb * bg
        bg_ = ((e[19] - o) + (e[25] - o)) * 0.5
        o = bk * bg
        kg = ((e[23] - o) + (e[26] - o)) * 0.5
        ss, bb_, kk, gg = e[12] - bs * bs, e[17] - bb * bb, e[22] - bk * bk, e[27] - bg * bg
        # d = a_s - a_g with a_g = (0, 0, 0, -t) (parameter order IS, IB, IK, IBG)
        d0, d1, d2, d3 = self._ys, self._yb, self._yk, t
        pd0 = ss * d0 + sb * d1 + sk * d2 + sg * d3
        pd1 = sb * d0 + bb_ * d1 + bk_ * d2 + bg_ * d3
        pd2 = sk * d0 + bk_ * d1 + kk * d2 + kg * d3
        pd3 = sg * d0 + bg_ * d1 + kg * d2 + gg * d3
        den = qg + qs + n * (d0 * pd0 + d1 * pd1 + d2 * pd2 + d3 * pd3)
        if den > 0.0:
            self._w = min(1.0, max(0.0, (qg + n * t * pd3) / den))  # d' P a_g = -t pd3
