"""Fused yaw source of the reckoner: the gyro-consistency measurement and the blend weight (pure, no I/O).

:class:`FusedMixin` is part of :class:`obu.reckoning.ekf.Reckoner` (split out for size); it is used only with
``ReckonerConfig.yaw_source = fused``, where the heading increment of each sample is ``(1 - w)`` times the gyro's
plus ``w`` times the steering's (see :mod:`obu.reckoning.ekf`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from obu.reckoning import covariance as cv

if TYPE_CHECKING:
    from obu.reckoning.types import ReckonerConfig


class FusedMixin:
    """Block-level updates of the fused yaw source (see the module docstring)."""

    config: ReckonerConfig
    _p: np.ndarray
    _h: float
    _bh0: float
    _bg: float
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

    if TYPE_CHECKING:
        def _apply_correction(self, dx: Sequence[float] | np.ndarray) -> None: ...

    def _gyro_consistency_update(self) -> None:
        """Fused mode: the block-mean gyro minus steering-derived yaw rate measures the gyro bias (and b, K, s).

        Both sensors' errors are modelled as exponentially correlated; over a block of ``t`` seconds (shorter than
        the correlation times) their white-noise equivalents give the variance (Q_gyro + Q_steer) / t^2 of the
        mean difference, ``Q`` = accumulated heading variances. That noise is correlated with the heading noise of
        the blended increment (weight w on the steering): cov = -((1 - w) Q_gyro - w Q_steer) / t, zero for the
        inverse-variance weight; the update accounts for it (and for the lateral position it drives, D/2 lever).
        """
        t = self._bdtg
        v = abs(self._bds) / self._bdt
        innovation = (self._gsum - self._ysum) / t - self._bg
        # h (nonzero on the parameters) and m (on the pose) have disjoint supports, so h m = 0, h P h' = h (P h' + m)
        # and the update is S = h ph + var, dx = ph * innovation / S, P+ = P - ph ph' / S with ph = P h' + m; written
        # with P's rows as floats (a fifth of the instructions of the dense numpy form, which the tests keep)
        hs, hb, hk = self._ys / t, self._yb / t, self._yk / t
        qg, qs, w = self._bqg, self._bqs, self._w
        var = (qg + qs) / (t * t)
        m_h = -((1.0 - w) * qg - w * qs) / t
        hm = 0.5 * (self._h + self._bh0)
        lever = 0.5 * abs(self._bds)
        m = (-math.sin(hm) * lever * m_h, math.cos(hm) * lever * m_h, m_h)  # x, y, heading (IX, IY, IH)
        rows = self._p.tolist()
        ph = [r[cv.IS] * hs + r[cv.IB] * hb + r[cv.IK] * hk + r[cv.IBG] for r in rows]
        ph[cv.IX] += m[0]
        ph[cv.IY] += m[1]
        ph[cv.IH] += m[2]
        s = ph[cv.IS] * hs + ph[cv.IB] * hb + ph[cv.IK] * hk + ph[cv.IBG] + var
        gain = innovation / s
        b = np.array(ph) * (1.0 / math.sqrt(s))
        p_new = self._p - np.outer(b, b)
        self._p = 0.5 * (p_new + p_new.T)
        self._apply_correction([x * gain for x in ph])
        self._update_blend_weight(qg, qs, v)

    def _update_blend_weight(self, qg: float, qs: float, v: float) -> None:
        """Minimum-variance weight of the steering in the fused heading increment, for the next blocks.

        The two increments (gyro minus bias, steering-derived) err by white parts (Q_gyro, Q_steer per block) and
        by their parameter errors, correlated through P: sensitivities a_g (gyro: -t on the bias) and a_s (steering:
        b, K, s). Over a horizon of n blocks (``fusion_horizon_m`` / block distance: parameter errors add up
        coherently, n^2, white ones n) the heading error variance of the blend (1 - w) g + w s is minimised by
        w = (Q_g - n d' P a_g) / (Q_g + Q_s + n d' P d), d = a_s - a_g, clipped to [0, 1]. An uncertain gyro bias
        (cold start) leans on the steering; a known one on the gyro (its white noise is far smaller).
        """
        dist = abs(self._bds)
        if dist <= 0.0 or v <= 0.0:
            return
        n = max(1.0, self.config.fusion_horizon_m / dist)
        t = self._bdtg
        # d = a_s - a_g with a_g = (0, 0, 0, -t) (parameter order IS, IB, IK, IBG); P's parameter block as floats
        d = (self._ys, self._yb, self._yk, t)
        pp = self._p[cv.PARAMS, cv.PARAMS].tolist()
        pd = [r[0] * d[0] + r[1] * d[1] + r[2] * d[2] + r[3] * d[3] for r in pp]
        den = qg + qs + n * (d[0] * pd[0] + d[1] * pd[1] + d[2] * pd[2] + d[3] * pd[3])
        if den > 0.0:
            self._w = min(1.0, max(0.0, (qg + n * t * pd[3]) / den))  # d' P a_g = -t pd[3]
