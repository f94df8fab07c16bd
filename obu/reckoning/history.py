"""The reckoner's short history: checkpoints, rewinding to a past time and replaying (pure, no I/O, no clock).

:class:`HistoryMixin` is part of :class:`obu.reckoning.ekf.Reckoner` (split out for size). The reckoner keeps the
raw inputs of the last ``history_s`` seconds (at most ``history_max_samples``) as ``(t_ns, speed_mps, delta_rad,
yaw_rate_rps | None, flags)`` tuples, a checkpoint of the filter (the attributes of :data:`SNAP_FIELDS` and the
covariance) at every block end, and the pose measurements applied in that span. A loop fix at a past actuation
time restores the last checkpoint at or before it, re-integrates the stored inputs up to that time (the last
interval split by linear interpolation of the inputs), is applied, and the later inputs are replayed with the pose
measurements re-applied at their times (:meth:`HistoryMixin._replay_after`). A checkpoint holds the covariance
array itself, not a copy: the reckoner never changes a covariance array in place (every update makes a new one).
"""

from __future__ import annotations

import operator
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from obu.reckoning.types import FixResult, ReckonedState

if TYPE_CHECKING:
    from obu.reckoning.pose_updates import PoseMeasurement

# Filter attributes saved by a snapshot (pose, parameters, lane offset, last inputs, block accumulators).
SNAP_FIELDS = (
    "_t_ns", "_x", "_y", "_h", "_s", "_b", "_k", "_bg", "_wl", "_wl_sigma", "_wl_tau", "_dist", "_pv", "_pd", "_pg",
    "_speed", "_yaw_rate", "_initialised", "_n", "_bds", "_bdt", "_bdt2", "_bdeff", "_bteff", "_bx0", "_by0", "_bh0",
    "_as", "_ab", "_ak", "_abg", "_bvh", "_bqs", "_bqg", "_w", "_gsum", "_ysum", "_ys", "_yb", "_yk", "_bdtg",
    "_last_fix_t_ns", "_have_inputs",
)  # fmt: skip
_GET_SNAP = operator.attrgetter(*SNAP_FIELDS)  # one C call for the whole tuple
I_T_NS = SNAP_FIELDS.index("_t_ns")
I_PV = SNAP_FIELDS.index("_pv")

Snapshot = tuple[tuple[Any, ...], np.ndarray]
_MEMO_MAX = 256  # memoised past states (cleared when full)
HistItem = tuple[int, float, float, float | None, int]


class HistoryMixin:
    """Checkpoints, rewind and replay of :class:`obu.reckoning.ekf.Reckoner` (see the module docstring)."""

    _t_ns: int
    _p: np.ndarray
    _state_cache: tuple[tuple[float, ...], ReckonedState] | None
    _pv: float
    _pd: float
    _pg: float
    _hist: deque[HistItem]
    _hist_ns: int
    _hist_max: int
    _hist_pruned: bool
    _evicted_t_ns: int
    _ckpts: deque[Snapshot]
    _meas: deque[PoseMeasurement]
    _at_memo: dict[int, tuple[int, ReckonedState]]
    _rewound_ck_ns: int
    counters: dict[str, int]

    if TYPE_CHECKING:
        def _advance(self, t: int, v: float, d: float, yr: float | None, flags: int) -> None: ...
        def _pose_update(self, m: PoseMeasurement) -> FixResult: ...
        def state(self) -> ReckonedState | None: ...

    @property
    def history_samples(self) -> int:
        """Samples held in the replay ring buffer (bounded by ``history_s`` and ``history_max_samples``)."""
        return len(self._hist)

    def _snapshot(self) -> Snapshot:
        p = self._p  # shared, not copied: P is never changed in place (each update makes a new array) ...
        p.flags.writeable = False  # ... and an update that tried would raise here rather than alter checkpoints
        return (_GET_SNAP(self), p)

    def _restore(self, snap: Snapshot) -> None:
        for f, val in zip(SNAP_FIELDS, snap[0], strict=True):
            setattr(self, f, val)
        self._p = snap[1]
        self._state_cache = None

    def _checkpoint(self) -> None:
        self._state_cache = None  # the covariance may have changed (see Reckoner.state)
        ck = self._ckpts
        if ck and ck[-1][0][I_T_NS] == self._t_ns:
            ck.pop()
        ck.append(self._snapshot())
        horizon = self._t_ns - self._hist_ns
        while len(ck) > 1 and ck[1][0][I_T_NS] <= horizon:
            ck.popleft()
        oldest = ck[0][0][I_T_NS]
        hist = self._hist
        while hist and hist[0][0] < oldest:
            hist.popleft()
            self._hist_pruned = True
        while len(hist) > self._hist_max:
            self._evicted_t_ns = hist.popleft()[0]
        meas = self._meas
        while meas and meas[0].t_ns < oldest:
            meas.popleft()

    def _rewind_to(self, t_ns: int) -> bool:
        """Restore the last checkpoint at or before ``t_ns`` and replay the history up to ``t_ns``."""
        ck = self._ckpts
        idx = -1
        for i in range(len(ck) - 1, -1, -1):
            if ck[i][0][I_T_NS] <= t_ns:
                idx = i
                break
        if idx < 0:
            return False
        t_ck = ck[idx][0][I_T_NS]
        if t_ck < self._evicted_t_ns:
            return False  # samples after the checkpoint were evicted (history_max_samples)
        self._rewound_ck_ns = t_ck
        self._restore(ck[idx])
        while len(ck) > idx + 1:
            ck.pop()
        nxt = None
        for item in self._hist:
            if item[0] <= t_ck:
                continue
            if item[0] <= t_ns:
                self._advance(*item)
            else:
                nxt = item
                break
        if t_ns > self._t_ns and self._t_ns >= 0:
            if nxt is not None:
                a = (t_ns - self._t_ns) / (nxt[0] - self._t_ns)
                v = self._pv + a * (nxt[1] - self._pv)
                d = self._pd + a * (nxt[2] - self._pd)
                g = None if nxt[3] is None else self._pg + a * (nxt[3] - self._pg)
                self._advance(t_ns, v, d, g, 0)
            else:
                self._advance(t_ns, self._pv, self._pd, self._pg, 0)
        elif self._t_ns < 0:
            self._t_ns = t_ns
        return True

    def _replay_after(self, t_ns: int) -> None:
        """Re-integrate the stored samples after ``t_ns``, re-applying the pose measurements made at their times."""
        pending = [m for m in self._meas if m.t_ns > t_ns]
        k = 0
        for item in list(self._hist):  # the checkpoints made while replaying may prune the history
            if item[0] > t_ns:
                self._advance(*item)
                while k < len(pending) and pending[k].t_ns <= item[0]:
                    self._pose_update(pending[k])
                    k += 1

    def state_at(self, t_ns: int) -> ReckonedState | None:
        """State at a past time within the history (None outside it, or in the future). Does not change the filter.

        Memoised: a past state depends only on the checkpoint at or before it and the inputs up to the first one
        after it, which new samples do not change (nor pose measurements, made at the current time); a loop fix,
        which rewrites the history after its time, clears the memo (:meth:`_forget_past`), and a memoised state
        whose checkpoint has left the history is not used. The association asks for the same actuation times at
        every round of a pending decision, each a replay from a checkpoint."""
        if self._t_ns < 0 or t_ns > self._t_ns:
            return None
        if t_ns == self._t_ns:
            return self.state()
        memo = self._at_memo
        hit = memo.get(t_ns)
        if hit is not None:
            t_ck = hit[0]
            if self._ckpts and self._ckpts[0][0][I_T_NS] <= t_ck and t_ck >= self._evicted_t_ns:
                return hit[1]
            del memo[t_ns]
        st = self._state_at(t_ns)
        if st is not None:
            if len(memo) >= _MEMO_MAX:
                memo.clear()
            memo[t_ns] = (self._rewound_ck_ns, st)
        return st

    def _forget_past(self) -> None:
        """The history before now is about to be rewritten (a loop fix): memoised past states no longer hold."""
        self._at_memo.clear()

    def _state_at(self, t_ns: int) -> ReckonedState | None:
        now = self._snapshot()
        ckpts = list(self._ckpts)
        counters = dict(self.counters)
        try:
            if not self._rewind_to(t_ns):
                return None
            return self.state()
        finally:
            self._restore(now)
            self._ckpts = deque(ckpts)
            self.counters = counters
