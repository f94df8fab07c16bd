"""Scoring a networked run against the simulator's truth (pure: values in, values out; no I/O, no clock).

Clocks: the truth and the actuations are on the **sim clock** (UTC ns of the world, starting at the run's
``t0_ns``); position reports, calibration messages and receive times are on the **common clock** of the daemons,
``offset_ns`` later (``offset_ns = epoch_ns - t0_ns``, see :class:`cvis.system.System`). Every function here that
mixes the two takes ``offset_ns``.

* :func:`position_errors` -- each report's front bumper (``x_m``/``y_m``, local frame) against the truth front
  bumper interpolated at the report's ``t_ns``: the error vector report - truth in the **true lane frame**
  (``along_m`` in the driving direction of the lane the car is in, ``across_m`` to its left, metres; inside an
  intersection the frame of the car's path), and whether the reported lane is the true lane;
* :func:`accuracy_rows` -- absolute along/across error mean, p95, max and lane correct %, per vehicle, overall,
  and overall by status;
* :func:`accepted_crossings` / :func:`score_association` -- the crossings each OBU accepted (the distinct
  provenances of its reports) against who caused each actuation: correct, wrong (another car's crossing),
  missed, unknown, undecided (too near the run's end); each of a vehicle's actuations and accepted crossings
  in exactly one of these (:class:`AssociationScore`);
* :func:`calibration_latencies_ns` / :func:`fix_latencies_ns` / :func:`latency_stats` -- actuation to calibration
  received by the collector, and actuation to the first report carrying the fix (what a subscriber sees);
  :func:`rsu_latencies_ns` / :func:`delivery_latencies_ns` split the first at the RSU's put (its ``sent_at_ns``);
* :func:`calibration_counts` -- the daemons' status counters summed over restarts.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from protocol.calibration import CalibrationMessage
from protocol.position import PositionReport
from protocol.status import Heartbeat
from road_db.index import RoadIndex

__all__ = [
    "AcceptedCrossing",
    "AccuracyRow",
    "Actuation",
    "AssociationScore",
    "CalibrationCounts",
    "ErrorStats",
    "LatencyStats",
    "PositionError",
    "TruthTrack",
    "accepted_crossings",
    "accuracy_rows",
    "calibration_counts",
    "calibration_latencies_ns",
    "delivery_latencies_ns",
    "error_stats",
    "fix_latencies_ns",
    "latency_stats",
    "position_errors",
    "rsu_latencies_ns",
    "score_association",
]

FloatArray = npt.NDArray[np.float64]


# --- truth ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TruthTrack:
    """One vehicle's truth on the sim clock: front bumper ``x_m``/``y_m`` (local frame, m), the lane frame's
    heading ``heading_rad`` (CCW from +x), and the true ``section_id`` / ``lane_id`` ('' off the lanes)."""

    vehicle_id: str
    t_ns: npt.NDArray[np.int64]
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray
    section_id: npt.NDArray[np.str_]
    lane_id: npt.NDArray[np.str_]

    @classmethod
    def from_columns(cls, vehicle_id: str, cols: Mapping[str, np.ndarray], index: RoadIndex) -> TruthTrack:
        """From a sim truth's columns (:data:`sim.truth.COLUMNS`: ``t_ns``, ``front_x_m``, ``front_y_m``,
        ``section_id``, ``lane_id``, ``s_m``, ``heading_rad``, ...). On a section the lane frame is the reference
        line's direction at the bumper's ``s_m``; elsewhere the direction of the bumper's path (the body heading
        when nearly stopped). Raises ``ValueError`` naming a missing column."""
        need = ("t_ns", "front_x_m", "front_y_m", "section_id", "lane_id", "s_m", "heading_rad")
        missing = [c for c in need if c not in cols]
        if missing:
            raise ValueError(f"truth of {vehicle_id!r}: missing column(s) {', '.join(missing)}")
        t = np.asarray(cols["t_ns"], dtype=np.int64)
        x = np.asarray(cols["front_x_m"], dtype=np.float64)
        y = np.asarray(cols["front_y_m"], dtype=np.float64)
        sec = np.asarray(cols["section_id"]).astype(str)
        heading = np.asarray(cols["heading_rad"], dtype=np.float64).copy()
        if len(t) >= 2:
            dx, dy = np.gradient(x), np.gradient(y)
            moving = np.hypot(dx, dy) > 1e-3
            heading[moving] = np.arctan2(dy[moving], dx[moving])
        s = np.asarray(cols["s_m"], dtype=np.float64)
        for sid in set(sec.tolist()) - {""}:
            sel = (sec == sid) & np.isfinite(s)
            heading[sel] = index.polyline(sid).headings_at(s[sel])
        return cls(vehicle_id, t, x, y, heading, sec, np.asarray(cols["lane_id"]).astype(str))

    def covers(self, t_ns: int) -> bool:
        return len(self.t_ns) > 0 and int(self.t_ns[0]) <= t_ns <= int(self.t_ns[-1])


# --- positions -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PositionError:
    """One report against the truth: ``t_ns`` on the common clock, errors in metres (true lane frame), ``lane_ok``
    None when the report or the truth has no lane (acquiring, inside an intersection)."""

    vehicle_id: str
    t_ns: int
    status: str
    along_m: float
    across_m: float
    lane_ok: bool | None
    since_calibration_m: float | None


def position_errors(reports: Iterable[PositionReport], track: TruthTrack, offset_ns: int) -> list[PositionError]:
    """Errors of the reports that have a position (``x_m``/``y_m``) and fall within the truth's time span."""
    out: list[PositionError] = []
    rel_t = (track.t_ns - track.t_ns[0]).astype(np.float64) if len(track.t_ns) else np.zeros(0)
    for r in reports:
        if r.x_m is None or r.y_m is None:
            continue
        t_sim = r.t_ns - offset_ns
        if not track.covers(t_sim):
            continue
        q = float(t_sim - int(track.t_ns[0]))
        tx = float(np.interp(q, rel_t, track.x_m))
        ty = float(np.interp(q, rel_t, track.y_m))
        k = int(np.clip(np.searchsorted(rel_t, q), 0, len(rel_t) - 1))
        if k > 0 and q - rel_t[k - 1] < rel_t[k] - q:
            k -= 1
        h = float(track.heading_rad[k])
        ex, ey = r.x_m - tx, r.y_m - ty
        along = math.cos(h) * ex + math.sin(h) * ey
        across = -math.sin(h) * ex + math.cos(h) * ey
        true_lane = str(track.lane_id[k])
        lane_ok = None if not true_lane or r.lane_id is None else r.lane_id == true_lane
        since = r.provenance.distance_since_m if r.provenance is not None else None
        out.append(PositionError(r.vehicle_id, r.t_ns, r.status.value, along, across, lane_ok, since))
    return out


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Of absolute errors, metres (NaN when ``n`` is 0)."""

    n: int
    mean_m: float
    p95_m: float
    max_m: float


def error_stats(values_m: Iterable[float]) -> ErrorStats:
    a = np.abs(np.fromiter(values_m, dtype=np.float64))
    if a.size == 0:
        return ErrorStats(0, math.nan, math.nan, math.nan)
    return ErrorStats(int(a.size), float(a.mean()), float(np.percentile(a, 95)), float(a.max()))


@dataclass(frozen=True, slots=True)
class AccuracyRow:
    """Accuracy of a set of reports: ``label`` a vehicle ID or ``"all"``, ``status`` a status or ``"all"``;
    ``lane_correct_pct`` over the ``n_lane`` reports where both report and truth name a lane."""

    label: str
    status: str
    n: int
    along: ErrorStats
    across: ErrorStats
    lane_correct_pct: float
    n_lane: int


def _row(label: str, status: str, errors: Sequence[PositionError]) -> AccuracyRow:
    lanes = [e.lane_ok for e in errors if e.lane_ok is not None]
    pct = 100.0 * sum(lanes) / len(lanes) if lanes else math.nan
    return AccuracyRow(label, status, len(errors), error_stats(e.along_m for e in errors),
                       error_stats(e.across_m for e in errors), pct, len(lanes))


def accuracy_rows(errors: Mapping[str, Sequence[PositionError]]) -> list[AccuracyRow]:
    """One row per vehicle (every status), one for all vehicles, then one per status over all vehicles."""
    rows = [_row(vid, "all", errs) for vid, errs in sorted(errors.items())]
    every = [e for errs in errors.values() for e in errs]
    rows.append(_row("all", "all", every))
    for status in sorted({e.status for e in every}):
        rows.append(_row("all", status, [e for e in every if e.status == status]))
    return rows


# --- association ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Actuation:
    """An actuation of the run: loop, reported on time (sim clock, ns) and the vehicle(s) on the loop then."""

    loop_id: str
    on_time_ns: int
    vehicle_ids: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class AcceptedCrossing:
    """A calibration an OBU applied, from its reports' provenance (``actuate_time_ns`` on the common clock)."""

    rsu_id: str
    loop_id: str
    actuate_time_ns: int


def accepted_crossings(reports: Iterable[PositionReport]) -> dict[str, list[AcceptedCrossing]]:
    """Per vehicle, the distinct provenances of its reports in order of first appearance."""
    out: dict[str, list[AcceptedCrossing]] = {}
    seen: set[tuple[str, AcceptedCrossing]] = set()
    for r in reports:
        p = r.provenance
        if p is None:
            continue
        c = AcceptedCrossing(p.rsu_id, p.loop_id, p.actuate_time_ns)
        if (r.vehicle_id, c) not in seen:
            seen.add((r.vehicle_id, c))
            out.setdefault(r.vehicle_id, []).append(c)
    return out


@dataclass(frozen=True)
class AssociationScore:
    """One OBU's association. Its actuations (those it caused) split into exactly one of: ``correct`` (accepted),
    ``missed`` (not accepted, though decided by the end of the run) and ``undecided`` (not accepted, too close to
    the end of the run to tell); ``own`` counts the first two (``len(correct) + len(missed) == own``): an accepted
    one is decided, however late. Its accepted crossings split into exactly one of: ``correct`` (its own
    actuation), ``wrong`` (another vehicle's) and ``unknown`` (matching no actuation of the run, or one already
    matched by another of its accepted crossings). Items are ``(loop_id, sim seconds, who)``."""

    vehicle_id: str
    own: int
    correct: tuple[tuple[str, float], ...] = ()
    wrong: tuple[tuple[str, float, tuple[str, ...]], ...] = ()
    missed: tuple[tuple[str, float], ...] = ()
    unknown: tuple[tuple[str, float], ...] = ()
    undecided: tuple[tuple[str, float], ...] = ()


def score_association(
    vehicle_ids: Iterable[str], accepted: Mapping[str, Sequence[AcceptedCrossing]], actuations: Sequence[Actuation],
    offset_ns: int, *, t0_ns: int = 0, decided_before_ns: int | None = None, tolerance_ns: int = 2_000_000,
) -> dict[str, AssociationScore]:
    """Each vehicle's :class:`AssociationScore`. An accepted crossing matches the actuation of the same loop whose
    on time (shifted by ``offset_ns``) is nearest, if within ``tolerance_ns``. An actuation after
    ``decided_before_ns`` (sim clock) that its vehicle did not accept is ``undecided``, not ``missed`` (the run
    ended before the OBU could decide it); one it did accept is ``correct`` and counts in ``own`` like any other.
    Seconds in the items are sim seconds after ``t0_ns``."""
    by_loop: dict[str, list[Actuation]] = {}
    for a in actuations:
        by_loop.setdefault(a.loop_id, []).append(a)

    def find(c: AcceptedCrossing) -> Actuation | None:
        t_sim = c.actuate_time_ns - offset_ns
        best = min(by_loop.get(c.loop_id, ()), key=lambda a: abs(a.on_time_ns - t_sim), default=None)
        return best if best is not None and abs(best.on_time_ns - t_sim) <= tolerance_ns else None

    out: dict[str, AssociationScore] = {}
    for vid in vehicle_ids:
        correct: list[tuple[str, float]] = []
        wrong: list[tuple[str, float, tuple[str, ...]]] = []
        unknown: list[tuple[str, float]] = []
        hit: set[int] = set()
        for c in accepted.get(vid, ()):
            found = find(c)
            t_s = (c.actuate_time_ns - offset_ns - t0_ns) / 1e9
            if found is None or id(found) in hit:
                unknown.append((c.loop_id, t_s))
            elif vid in found.vehicle_ids:
                correct.append((c.loop_id, t_s))
                hit.add(id(found))
            else:
                wrong.append((c.loop_id, t_s, found.vehicle_ids))
                hit.add(id(found))  # one wrong acceptance however many provenances name it
        missed: list[tuple[str, float]] = []
        undecided: list[tuple[str, float]] = []
        for a in actuations:
            if vid not in a.vehicle_ids or id(a) in hit:
                continue
            late = decided_before_ns is not None and a.on_time_ns > decided_before_ns
            (undecided if late else missed).append((a.loop_id, (a.on_time_ns - t0_ns) / 1e9))
        out[vid] = AssociationScore(vid, len(correct) + len(missed), tuple(correct), tuple(wrong), tuple(missed),
                                    tuple(unknown), tuple(undecided))
    return out


# --- latency -------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LatencyStats:
    """Milliseconds (NaN when ``n`` is 0)."""

    n: int
    p50_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float


def latency_stats(values_ns: Iterable[int]) -> LatencyStats:
    a = np.fromiter(values_ns, dtype=np.float64) / 1e6
    if a.size == 0:
        return LatencyStats(0, math.nan, math.nan, math.nan, math.nan)
    p50, p95, p99 = np.percentile(a, (50, 95, 99))
    return LatencyStats(int(a.size), float(p50), float(p95), float(p99), float(a.max()))


def calibration_latencies_ns(received: Iterable[tuple[int, CalibrationMessage]]) -> list[int]:
    """Receive time minus actuation time of each ``(received_ns, message)`` (same clock), ns."""
    return [t - m.actuate_time_ns for t, m in received]


def rsu_latencies_ns(received: Iterable[tuple[int, CalibrationMessage]]) -> list[int]:
    """The RSU's part of each calibration's latency: its ``sent_at_ns`` (the put) minus the actuation time, ns."""
    return [m.sent_at_ns - m.actuate_time_ns for _, m in received]


def delivery_latencies_ns(received: Iterable[tuple[int, CalibrationMessage]]) -> list[int]:
    """The network's and the subscriber's part: receive time minus the RSU's ``sent_at_ns``, ns (same clock)."""
    return [t - m.sent_at_ns for t, m in received]


def fix_latencies_ns(received: Iterable[tuple[int, PositionReport]]) -> list[int]:
    """For each (vehicle, calibration) the first received report carrying it as provenance: its receive time
    minus the actuation time, ns. This bounds actuation -> applied from above (the OBU waits ``decision_delay_s``
    for rival crossings, and reports on its 10 Hz grid)."""
    first: dict[tuple[str, str, int], int] = {}
    for t, r in received:
        p = r.provenance
        if p is None:
            continue
        k = (r.vehicle_id, p.loop_id, p.actuate_time_ns)
        if k not in first or t < first[k]:
            first[k] = t
    return [t - k[2] for k, t in first.items()]


# --- counts --------------------------------------------------------------------------------------------------------

OBU_COUNTERS = ("calibrations_received", "calibrations_accepted", "calibrations_rejected", "calibrations_ambiguous",
                "duplicates", "reports_published", "last_report_seq")
GAUGES = frozenset({"last_report_seq"})
"""Counters that are a value, not a count: the newest over a daemon's runs, not their sum."""
RSU_COUNTERS = ("actuations_seen", "messages_sent", "calibrations_held", "calibrations_expired",
                "calibrations_unheard")


@dataclass(frozen=True)
class CalibrationCounts:
    """Status counters summed over each daemon's runs (a restart starts its counters at 0): ``rsu[rsu_id][name]``
    for :data:`RSU_COUNTERS`, ``obu[vehicle_id][name]`` for :data:`OBU_COUNTERS`; ``unanswered`` names the
    daemons that gave no status at the end."""

    rsu: dict[str, dict[str, int]] = field(default_factory=dict)
    obu: dict[str, dict[str, int]] = field(default_factory=dict)
    unanswered: tuple[str, ...] = ()

    @property
    def sent(self) -> int:
        return sum(c["messages_sent"] for c in self.rsu.values())


def calibration_counts(final: Mapping[str, Heartbeat | None], retired: Mapping[str, Sequence[Heartbeat]]) -> \
        CalibrationCounts:
    """Sum each daemon's final heartbeat (``final[name]``, None: no answer) and those taken before its restarts."""
    counts = CalibrationCounts()
    unanswered = []
    for name in sorted(set(final) | set(retired)):
        beats = [*retired.get(name, ())]
        last = final.get(name)
        if last is not None:
            beats.append(last)
        elif name in final:
            unanswered.append(name)
        for hb in beats:
            table, names = (counts.rsu, RSU_COUNTERS) if hb.role == "rsu" else (counts.obu, OBU_COUNTERS)
            row = table.setdefault(hb.daemon_id, dict.fromkeys(names, 0))
            for n in names:
                v = hb.counters.get(n, 0)
                row[n] = max(row[n], v) if n in GAUGES else row[n] + v
    return CalibrationCounts(counts.rsu, counts.obu, tuple(unanswered))


# --- a whole run ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunScore:
    """Everything :func:`score_run` finds (see the module docstring)."""

    errors: dict[str, list[PositionError]]
    accuracy: list[AccuracyRow]
    association: dict[str, AssociationScore]
    counts: CalibrationCounts
    calibration_latency: LatencyStats
    rsu_latency: LatencyStats
    """Of ``calibration_latency``, the RSU's part (actuation -> its put) and the rest (its put -> the subscriber)."""
    delivery_latency: LatencyStats
    fix_latency: LatencyStats
    actuations: int
    calibrations_received: int
    reports_received: int
    calibrations_by_rsu: dict[str, int] = field(default_factory=dict)
    """Distinct calibrations (loop, actuation time) received from each RSU (by ``rsu_id``)."""

    @property
    def crossings(self) -> int:
        """The vehicles' decided actuations: ``correct + missed`` (:class:`AssociationScore`)."""
        return sum(s.own for s in self.association.values())

    @property
    def undecided(self) -> int:
        return sum(len(s.undecided) for s in self.association.values())

    @property
    def unknown(self) -> int:
        return sum(len(s.unknown) for s in self.association.values())

    @property
    def wrong(self) -> int:
        return sum(len(s.wrong) for s in self.association.values())

    @property
    def missed(self) -> int:
        return sum(len(s.missed) for s in self.association.values())

    @property
    def correct(self) -> int:
        return sum(len(s.correct) for s in self.association.values())


def score_run(*, reports: Sequence[tuple[int, PositionReport]], calibrations: Sequence[tuple[int, CalibrationMessage]],
              truth: Mapping[str, TruthTrack], actuations: Sequence[Actuation], offset_ns: int, t0_ns: int,
              final_status: Mapping[str, Heartbeat | None], retired_status: Mapping[str, Sequence[Heartbeat]],
              decided_before_ns: int | None = None) -> RunScore:
    """Score a run: ``reports`` / ``calibrations`` as ``(received_ns, message)`` on the common clock, ``truth`` and
    ``actuations`` on the sim clock (``offset_ns`` apart; ``t0_ns`` is sim time 0), the daemons' heartbeats."""
    vids = sorted(truth)
    errors = {v: position_errors((r for _, r in reports if r.vehicle_id == v), truth[v], offset_ns) for v in vids}
    accepted = accepted_crossings(r for _, r in reports)
    by_rsu: dict[str, set[tuple[str, int]]] = {}
    for _, m in calibrations:
        by_rsu.setdefault(m.rsu_id, set()).add((m.loop_id, m.actuate_time_ns))
    return RunScore(
        errors=errors, accuracy=accuracy_rows(errors),
        association=score_association(vids, accepted, actuations, offset_ns, t0_ns=t0_ns,
                                      decided_before_ns=decided_before_ns),
        counts=calibration_counts(final_status, retired_status),
        calibration_latency=latency_stats(calibration_latencies_ns(calibrations)),
        fix_latency=latency_stats(fix_latencies_ns(reports)),
        actuations=len(actuations), calibrations_received=len(calibrations), reports_received=len(reports),
        rsu_latency=latency_stats(rsu_latencies_ns(calibrations)),
        delivery_latency=latency_stats(delivery_latencies_ns(calibrations)),
        calibrations_by_rsu={rsu: len(keys) for rsu, keys in sorted(by_rsu.items())},
    )
