"""The report of ``cvis loadtest`` (pure: values in, a JSON-able dict out; no I/O, no clock).

It reuses :mod:`cvis.scoring` (a :class:`~cvis.scoring.RunScore`) and adds what a load test asks: calibration
messages sent / received / applied and lost, association totals (ambiguous from the OBUs' counters), latencies,
position errors with p50 and lane correct % by status and by distance since calibration, message loss per stream,
CPU and memory per process (over the whole process life and over the simulated run alone), the CPU cost per
hosted OBU, the real-time factor and the verdict "holds real time" (:data:`REAL_TIME_CRITERIA`).

Clocks: receive times and report times are UTC ns on the common clock of the run (see :mod:`cvis.system`);
durations in the report are ms or s as their names say; distances m.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cvis.scoring import Actuation, LatencyStats, PositionError, RunScore, latency_stats
from protocol.status import Heartbeat

__all__ = ["DISTANCE_BINS_M", "REAL_TIME_CRITERIA", "REPORT_SECTIONS", "WORST_VEHICLES", "ProcessStats", "build_report",
           "calibration_loss_by_rsu", "distance_rows", "error_row", "finite", "judge_start", "late_after_ms",
           "late_share_pct", "position_loss", "real_time_criteria", "real_time_verdict", "status_answers",
           "verdict_text"]

REPORT_SECTIONS = ("config", "calibration", "association", "latency_ms", "accuracy", "by_distance", "loss",
                   "processes", "realtime")
"""The top-level keys of :func:`build_report`."""

DISTANCE_BINS_M = (0.0, 25.0, 50.0, 100.0, 150.0, 200.0, 300.0, 500.0, math.inf)
"""Edges of the distance-since-calibration bins, m."""

WORST_VEHICLES = 10
"""How many vehicles ``loss.positions.per_vehicle.worst`` lists (those with the most reports lost)."""


def late_after_ms(worker_tick_s: float) -> float:
    """When a CAN frame counts as late: one worker turn (``worker_tick_s``, the longest a frame waits on its bus
    between two reads, as in a car's kernel buffer) plus 30 ms; beyond, the worker has fallen behind. 50 ms at the
    default 20 ms turns."""
    return 1e3 * worker_tick_s + 30.0


def real_time_criteria(worker_tick_s: float = 0.02) -> dict[str, float]:
    """The real-time criteria (:data:`REAL_TIME_CRITERIA`) of a run whose workers turn every ``worker_tick_s``."""
    return {"real_time_factor_min": 0.98, "report_lag_p99_max_ms": 100.0, "late_frames_max_pct": 0.1,
            "late_after_ms": late_after_ms(worker_tick_s), "queue_overflow_max": 0}


REAL_TIME_CRITERIA: dict[str, float] = real_time_criteria()
"""A run **holds real time** when all of: the real-time factor (simulated seconds per wall second, from the report
times against their receive times) is at least ``real_time_factor_min``; the lag from a position's computation (its
CAN time) to the collector is at most ``report_lag_p99_max_ms`` at p99; at most ``late_frames_max_pct`` % of the CAN
frames were sent more than ``late_after_ms`` after their time (a worker that falls behind sends them late:
:func:`late_after_ms`, one worker turn plus 30 ms; these values are the default 20 ms turns'); no OBU queue
overflowed."""


@dataclass(frozen=True, slots=True)
class ProcessStats:
    """One process over the run: CPU seconds (user + system) over ``wall_s`` seconds, peak resident memory."""

    name: str
    pid: int
    cpu_s: float
    wall_s: float
    rss_max_mb: float
    obus: int = 0
    run_cpu_s: float | None = None
    """CPU seconds over the simulated run alone (None: not measured), over ``run_wall_s`` seconds."""
    run_wall_s: float = 0.0

    @property
    def cpu_pct(self) -> float:
        return 100.0 * self.cpu_s / self.wall_s if self.wall_s > 0 else math.nan

    @property
    def run_cpu_pct(self) -> float:
        if self.run_cpu_s is None or self.run_wall_s <= 0:
            return math.nan
        return 100.0 * self.run_cpu_s / self.run_wall_s


def finite(value: float) -> float | None:
    """``value`` or None when it is NaN or infinite (JSON has neither)."""
    return value if math.isfinite(value) else None


def _pcts(values: Sequence[float]) -> dict[str, float | None]:
    a = np.abs(np.asarray(values, dtype=np.float64))
    if a.size == 0:
        return {"p50_m": None, "p95_m": None, "max_m": None}
    p50, p95 = np.percentile(a, (50, 95))
    return {"p50_m": float(p50), "p95_m": float(p95), "max_m": float(a.max())}


def error_row(errors: Sequence[PositionError]) -> dict[str, Any]:
    """n, along / across p50, p95, max (absolute, m) and lane correct % (None without a lane judgement)."""
    lanes = [e.lane_ok for e in errors if e.lane_ok is not None]
    return {"n": len(errors), "along": _pcts([e.along_m for e in errors]),
            "across": _pcts([e.across_m for e in errors]),
            "lane_correct_pct": 100.0 * sum(lanes) / len(lanes) if lanes else None, "n_lane": len(lanes)}


def distance_rows(errors: Sequence[PositionError], edges_m: Sequence[float] = DISTANCE_BINS_M) -> list[dict[str, Any]]:
    """:func:`error_row` per bin of distance since the last calibration (reports without one are left out)."""
    rows = []
    for lo, hi in itertools.pairwise(edges_m):
        sel = [e for e in errors if e.since_calibration_m is not None and lo <= e.since_calibration_m < hi]
        rows.append({"from_m": lo, "to_m": hi if math.isfinite(hi) else None, **error_row(sel)})
    return rows


def _lat(stats: LatencyStats) -> dict[str, float | int | None]:
    return {"n": stats.n, "p50": finite(stats.p50_ms), "p95": finite(stats.p95_ms), "p99": finite(stats.p99_ms),
            "max": finite(stats.max_ms)}


def _counter_sum(beats: Mapping[str, Heartbeat | None], role: str, name: str) -> int:
    return sum(hb.counters.get(name, 0) for hb in beats.values() if hb is not None and hb.role == role)


def real_time_verdict(realtime: Mapping[str, Any], criteria: Mapping[str, float] = REAL_TIME_CRITERIA
                      ) -> tuple[bool, list[str]]:
    """Whether the ``realtime`` section of a report holds real time (:data:`REAL_TIME_CRITERIA`), and why not."""
    why = []
    rtf = realtime.get("real_time_factor")
    if rtf is None or rtf < criteria["real_time_factor_min"]:
        why.append(f"real-time factor {rtf} < {criteria['real_time_factor_min']}")
    lag = realtime.get("report_lag_p99_ms")
    if lag is None or lag > criteria["report_lag_p99_max_ms"]:
        why.append(f"report lag p99 {lag} ms > {criteria['report_lag_p99_max_ms']:g} ms")
    late = realtime.get("can_late_pct")
    if late is None or late > criteria["late_frames_max_pct"]:
        why.append(f"{late} % of CAN frames more than {criteria['late_after_ms']:g} ms late "
                   f"(> {criteria['late_frames_max_pct']:g} %)")
    if realtime.get("queue_overflow", 0) > criteria["queue_overflow_max"]:
        why.append(f"{realtime.get('queue_overflow')} OBU queue overflows")
    return not why, why


def position_loss(published: Mapping[str, int], last_seq: Mapping[str, int],
                  received: Sequence[tuple[str, int]]) -> dict[str, Any]:
    """Position reports lost between the OBUs and the collector: ``published[vid]`` reports put by each OBU by its
    final status answer, whose newest had the envelope seq ``last_seq[vid]`` (0: unknown, every report counts);
    ``received``: ``(vehicle_id, seq)`` of every report the collector got. Only those up to that seq are counted
    as received: reports put after the status answer are not in its count and must not hide a loss.

    ``per_vehicle``: how many vehicles have a published count, how many lost reports, the largest loss (reports and
    %), the vehicles whose reports arrived though they gave no count (their loss is unknown), and the
    :data:`WORST_VEHICLES` with the most lost (published / received / lost each), so the report stays small at
    hundreds of vehicles (``vehicles_with_loss`` names them all)."""
    got: dict[str, int] = {}
    for vid, seq in received:
        last = last_seq.get(vid, 0)
        if not last or seq <= last:
            got[vid] = got.get(vid, 0) + 1
    pub, rx = sum(published.values()), sum(got.get(v, 0) for v in published)
    rows: list[dict[str, Any]] = [
        {"vehicle_id": v, "published": n, "received": got.get(v, 0), "lost": n - got.get(v, 0),
         "loss_pct": 100.0 * (n - got.get(v, 0)) / n} for v, n in sorted(published.items()) if got.get(v, 0) < n]
    worst = sorted(rows, key=lambda r: (-r["lost"], r["vehicle_id"]))[:WORST_VEHICLES]
    return {"published": pub, "received": rx, "lost": max(pub - rx, 0),
            "loss_pct": 100.0 * max(pub - rx, 0) / pub if pub else None,
            "vehicles_with_loss": [r["vehicle_id"] for r in rows],
            "per_vehicle": {"vehicles": len(published), "with_loss": len(rows),
                            "lost_max": max((r["lost"] for r in rows), default=0),
                            "loss_pct_max": max((r["loss_pct"] for r in rows), default=0.0),
                            "received_unpublished": sorted(set(got) - set(published)), "worst": worst}}


def calibration_loss_by_rsu(sent: Mapping[str, int], received: Mapping[str, int]) -> dict[str, dict[str, Any]]:
    """Per RSU: calibrations ``sent`` (its ``messages_sent`` counter summed over its runs; None: no status) and
    ``received`` by the collector (distinct loop and actuation time), ``lost`` the difference (None without a
    count of sent, 0 when more arrived than were counted sent: those came after its status answer)."""
    out: dict[str, dict[str, Any]] = {}
    for rsu in sorted(set(sent) | set(received)):
        n_sent, n_rx = sent.get(rsu), received.get(rsu, 0)
        out[rsu] = {"sent": n_sent, "received": n_rx, "lost": max(n_sent - n_rx, 0) if n_sent is not None else None}
    return out


def status_answers(final_status: Mapping[str, Heartbeat | None]) -> dict[str, dict[str, Any]]:
    """Per daemon kind (the heartbeat's role; for one that did not answer, its process name's prefix, ``rsu`` or
    ``obu``, else ``other``): status queries ``asked`` at the end of the run, ``answered``, and who did not."""
    out: dict[str, dict[str, Any]] = {}
    for name, hb in sorted(final_status.items()):
        kind = hb.role if hb is not None else next((k for k in ("rsu", "obu") if name.startswith(k)), "other")
        row = out.setdefault(kind, {"asked": 0, "answered": 0, "unanswered": []})
        row["asked"] += 1
        if hb is not None:
            row["answered"] += 1
        else:
            row["unanswered"].append(name)
    return out


def build_report(*, config: Mapping[str, Any], score: RunScore, actuations: Sequence[Actuation],
                 calibrations_received: Sequence[tuple[str, int]], reports: Sequence[tuple[int, int, str, int]],
                 final_status: Mapping[str, Heartbeat | None], processes: Sequence[ProcessStats],
                 offset_ns: int, worker_loops: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The load test report (sections :data:`REPORT_SECTIONS`).

    ``calibrations_received``: ``(loop_id, actuate_time_ns)`` of every calibration the collector got (common
    clock); ``reports``: ``(received_ns, t_ns, vehicle_id)`` of every position report; ``actuations`` on the sim
    clock (``offset_ns`` earlier); ``worker_loops``: each worker's loop statistics (:mod:`cvis.loadtest_worker`),
    with ``calibration_rx_us``, the arrival - actuation time of every calibration each hosted OBU heard
    (``latency_ms.actuation_to_obu``).
    ``loss`` per stream: ``calibrations.per_rsu`` (:func:`calibration_loss_by_rsu`), ``positions.per_vehicle``
    (:func:`position_loss`), ``status`` the status answers per daemon kind (:func:`status_answers`).
    ``association``: ``crossings == correct + missed`` (``missed_pct`` of those), ``undecided`` the crossings too
    near the end to tell (in neither), ``wrong`` / ``unknown`` accepted crossings of no own actuation.
    ``realtime.holds_real_time`` is :func:`real_time_verdict`; ``realtime.obu_cpu_ms_per_sim_s`` the workers' CPU
    over the simulated run per simulated second per hosted OBU (ms).
    """
    expected = {(a.loop_id, a.on_time_ns + offset_ns) for a in actuations}
    got = set(calibrations_received)
    obu_counts = score.counts.obu
    calibration = {
        "actuations": len(actuations), "sent": score.counts.sent, "received": len(got & expected),
        "received_messages": len(calibrations_received), "lost": len(expected - got),
        "obu_received": sum(c["calibrations_received"] for c in obu_counts.values()),
        "applied": sum(c["calibrations_accepted"] for c in obu_counts.values()),
    }
    wrong = [{"vehicle_id": s.vehicle_id, "loop_id": w[0], "t_s": w[1], "caused_by": list(w[2])}
             for s in score.association.values() for w in s.wrong]
    crossings = score.crossings  # == correct + missed (cvis.scoring.AssociationScore)
    association: dict[str, Any] = {
        "crossings": crossings, "correct": score.correct, "missed": score.missed, "wrong": score.wrong,
        "ambiguous": sum(c["calibrations_ambiguous"] for c in obu_counts.values()),
        "unknown": score.unknown, "undecided": score.undecided,
        "missed_pct": 100.0 * score.missed / crossings if crossings else None, "wrong_items": wrong,
    }
    lags_ns = [rx - t for rx, t, _, _ in reports]
    loops = worker_loops or {}
    # every (OBU, calibration) it heard: arrival in the OBU's process minus actuation (cvis.loadtest_worker)
    rx_ns = [1000 * int(us) for lp in loops.values() for us in lp.get("calibration_rx_us", ())]
    latency = {"actuation_to_obu": _lat(latency_stats(rx_ns)),
               "actuation_to_collector": _lat(score.calibration_latency),
               "actuation_to_rsu_put": _lat(score.rsu_latency),
               "rsu_put_to_collector": _lat(score.delivery_latency),
               "actuation_to_fix_report": _lat(score.fix_latency),
               "report_to_collector": _lat(latency_stats(lags_ns))}
    every = [e for errs in score.errors.values() for e in errs]
    accuracy: dict[str, Any] = {"all": error_row(every)}
    for status in sorted({e.status for e in every}):
        accuracy[status] = error_row([e for e in every if e.status == status])
    loss = {
        "positions": position_loss({vid: c["reports_published"] for vid, c in obu_counts.items()},
                                   {vid: c.get("last_report_seq", 0) for vid, c in obu_counts.items()},
                                   [(vid, seq) for _, _, vid, seq in reports]),
        "calibrations": {"expected": len(expected), "received": len(got & expected), "lost": len(expected - got),
                         "per_rsu": calibration_loss_by_rsu(
                             {rsu: c["messages_sent"] for rsu, c in score.counts.rsu.items()},
                             score.calibrations_by_rsu)},
        "unanswered_status": list(score.counts.unanswered),
        "status": status_answers(final_status),
    }
    procs = {p.name: {"pid": p.pid, "cpu_pct": finite(p.cpu_pct), "cpu_s": p.cpu_s, "rss_max_mb": p.rss_max_mb,
                      "obus": p.obus, "run_cpu_pct": finite(p.run_cpu_pct), "run_cpu_s": p.run_cpu_s,
                      **({"loop": {k: v for k, v in loops[p.name].items() if k != "calibration_rx_us"}}
                         if p.name in loops else {})} for p in processes}
    hosted = [p for p in processes if p.obus and p.run_cpu_s is not None and p.run_wall_s > 0]
    n_obus = sum(p.obus for p in hosted)
    per_obu_ms = (1e3 * sum(p.run_cpu_s or 0.0 for p in hosted) / max(p.run_wall_s for p in hosted) / n_obus
                  if hosted and n_obus else None)
    total = [p for p in processes if p.run_cpu_s is not None and p.run_wall_s > 0]
    total_cores = (sum(p.run_cpu_s or 0.0 for p in total) / max(p.run_wall_s for p in total)) if total else None
    if reports:
        rx = np.array([r[0] for r in reports], dtype=np.float64)
        tt = np.array([r[1] for r in reports], dtype=np.float64)
        wall_s, sim_s = float(rx.max() - rx.min()) / 1e9, float(tt.max() - tt.min()) / 1e9
    else:
        wall_s = sim_s = 0.0
    lag_p99 = latency["report_to_collector"]["p99"]
    late_frames = _counter_sum(final_status, "obu", "feed_late_frames")
    frames = _counter_sum(final_status, "obu", "feed_frames_sent")
    realtime: dict[str, Any] = {
        "sim_s": sim_s, "wall_s": wall_s, "real_time_factor": sim_s / wall_s if wall_s > 0 else None,
        "report_lag_p99_ms": lag_p99, "can_frames_sent": frames, "can_frames_late": late_frames,
        "can_late_pct": 100.0 * late_frames / frames if frames else None,
        "can_late_max_ms": max((hb.counters.get("feed_late_max_us", 0) / 1000.0 for hb in final_status.values()
                                if hb is not None and hb.role == "obu"), default=0.0),
        "queue_overflow": _counter_sum(final_status, "obu", "queue_overflow"),
        "obu_cpu_ms_per_sim_s": per_obu_ms, "cpu_cores_used": total_cores,
        "worker_overruns": sum(int(lp.get("overruns", 0)) for lp in loops.values()),
        "worker_turns": sum(int(lp.get("turns", 0)) for lp in loops.values()),
        "criteria": real_time_criteria(float(config.get("worker_tick_s", 0.02))),
    }
    holds, why = real_time_verdict(realtime, realtime["criteria"])
    realtime["holds_real_time"] = holds
    realtime["not_real_time_because"] = why
    return {"config": dict(config), "calibration": calibration, "association": association, "latency_ms": latency,
            "accuracy": accuracy, "by_distance": distance_rows(every), "loss": loss, "processes": procs,
            "realtime": realtime}


def late_share_pct(window: deque[tuple[float, int, int]], now_s: float, frames: tuple[int, int],
                   span_s: float = 5.0) -> float | None:
    """The late share (%) of the CAN frames delivered over the last ``span_s`` (``window`` keeps the counts seen,
    ``frames`` = every worker's (frames, late) now; on the first call, the share so far); None before a frame is
    counted."""
    window.append((now_s, *frames))
    while len(window) > 2 and window[1][0] <= now_s - span_s:
        window.popleft()
    if len(window) == 1:  # the first call: the share so far
        return 100.0 * frames[1] / frames[0] if frames[0] > 0 else None
    sent, late = frames[0] - window[0][1], frames[1] - window[0][2]
    if sent <= 0:
        return None if frames[0] <= 0 else 0.0
    return 100.0 * max(late, 0) / sent


def verdict_text(holds: bool, why: list[str], late_start_s: float = 0.0) -> str:
    """The verdict in words: ``holds real time`` or ``NOT real time: <why>``, after ``late start 1.7 s: ...`` when
    the start was late (the frames and reports before it caught up are then not judged)."""
    text = "holds real time" if holds else "NOT real time: " + "; ".join(why)
    if late_start_s > 0.0:
        text = f"late start {late_start_s:.1f} s: judged from when it caught up: {text}"
    return text


def judge_start(realtime: dict[str, Any], late_start_s: float, loops: Mapping[str, Mapping[str, Any]],
                worker_vehicles: Mapping[str, tuple[str, ...]], ready_ns: int,
                reports: list[tuple[int, int, str, int]], answered: set[str] | None = None) -> None:
    """Put the start into the report's ``realtime`` section (in place) and judge it anew: ``late_start_s`` (0: in
    time), and after a late start the CAN frames each worker got before it caught up (``start_frames_sent`` /
    ``start_frames_late`` of its loop statistics, noted at ``caught_up_ns``) and the reports (``(received_ns,
    t_ns, vehicle, seq)``) computed before their worker caught up (before ``ready_ns``, when the last process was
    ready, for a worker that never did) are left out of the late frames, of the report lag p99 and of the
    real-time factor (not out of ``can_late_max_ms``, the feeds' maximum over the whole run: the table says so);
    ``verdict`` is the verdict in words (:func:`verdict_text`). ``answered``: the vehicles whose OBU answered the
    final status query, whose frames alone the report's totals count (so only theirs are left out; None: every
    vehicle's)."""
    realtime["late_start_s"] = round(late_start_s, 3)
    if late_start_s > 0.0:
        sent = late = 0
        for lp in loops.values():
            by_vehicle = lp.get("start_frames_by_vehicle")
            if answered is not None and isinstance(by_vehicle, Mapping):
                counted = [v for vid, v in by_vehicle.items() if vid in answered]
                sent += sum(int(v[0]) for v in counted)
                late += sum(int(v[1]) for v in counted)
            else:
                sent += int(lp.get("start_frames_sent", 0))
                late += int(lp.get("start_frames_late", 0))
        judged_from = {vid: int(loops.get(w, {}).get("caught_up_ns", ready_ns))
                       for w, vids in worker_vehicles.items() for vid in vids}
        judged = [(rx, t) for rx, t, vid, _ in reports if t >= judged_from.get(vid, ready_ns)]
        lags = [rx - t for rx, t in judged]
        if len(judged) >= 2:  # the backlog's reports made simulated time outrun the wall clock (factor > 1)
            wall_s = (max(rx for rx, _ in judged) - min(rx for rx, _ in judged)) / 1e9
            sim_s = (max(t for _, t in judged) - min(t for _, t in judged)) / 1e9
            realtime.update({"sim_s": sim_s, "wall_s": wall_s,
                             "real_time_factor": sim_s / wall_s if wall_s > 0 else None})
        frames = max(int(realtime.get("can_frames_sent") or 0) - sent, 0)
        late_frames = max(int(realtime.get("can_frames_late") or 0) - late, 0)
        p99 = latency_stats(lags).p99_ms
        realtime.update({
            "start_frames_left_out": sent, "start_late_frames_left_out": late,
            "start_reports_left_out": len(reports) - len(lags),
            "can_frames_sent": frames, "can_frames_late": late_frames,
            "can_late_pct": 100.0 * late_frames / frames if frames else None,
            "report_lag_p99_ms": p99 if math.isfinite(p99) else None})
        holds, why = real_time_verdict(realtime, realtime["criteria"])
        realtime["holds_real_time"], realtime["not_real_time_because"] = holds, why
    realtime["verdict"] = verdict_text(bool(realtime["holds_real_time"]), list(realtime["not_real_time_because"]),
                                       late_start_s)
