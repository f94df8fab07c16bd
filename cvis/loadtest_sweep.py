"""``cvis loadtest --sweep 10,50,100,200``: one load test per size, in sequence, each its own run (wiring only).

:func:`run_sweep` runs :func:`cvis.loadtest.run_loadtest` for every size with the same options, in its own
sub-directory, and gathers one row of figures per size (:func:`sweep_row`) plus every full report into one
JSON-able dict (:data:`SWEEP_KEYS`). A size the world cannot host (``ValueError``) or a run that fails
(:class:`cvis.sim_run.SystemRunError`) is recorded with its error and the sweep goes on. ``largest_real_time`` is
the largest size whose run held real time (:data:`cvis.loadtest_report.REAL_TIME_CRITERIA`);
:func:`sweep_failure` says why when no size could run at all (the CLI then exits 1; sizes that ran but did not hold
real time are a result).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from cvis.loadtest import LoadTestConfig, LoadTestResult, Progress, run_loadtest
from cvis.loadtest_report import real_time_criteria
from cvis.sim_run import SystemRunError

__all__ = ["MAX_SIZES", "SWEEP_KEYS", "parse_sizes", "run_sweep", "sweep_failure", "sweep_row"]

SWEEP_KEYS = ("criteria", "sizes", "rows", "reports", "largest_real_time")
"""The top-level keys of :func:`run_sweep`'s result."""
MAX_SIZES = 12


def parse_sizes(text: str, max_vehicles: int = 5000) -> list[int]:
    """``"10,50,100"`` -> ``[10, 50, 100]`` (ascending, duplicates dropped). ``ValueError`` naming the bad item."""
    items = [t.strip() for t in text.split(",")]
    if not any(items):
        raise ValueError("--sweep: give sizes separated by commas, e.g. 10,50,100,200")
    sizes = set()
    for item in items:
        if not item.isdigit():
            raise ValueError(f"--sweep: {item!r} is not a number of vehicles (sizes separated by commas)")
        n = int(item)
        if not 1 <= n <= max_vehicles:
            raise ValueError(f"--sweep: {n} vehicles: must be in [1, {max_vehicles}]")
        sizes.add(n)
    if len(sizes) > MAX_SIZES:
        raise ValueError(f"--sweep: at most {MAX_SIZES} sizes, got {len(sizes)}")
    return sorted(sizes)


def _get(d: Mapping[str, Any], *path: str) -> Any:
    cur: Any = d
    for key in path:
        if not isinstance(cur, Mapping) or key not in cur:
            return None
        cur = cur[key]
    return cur


def sweep_row(vehicles: int, report: Mapping[str, Any] | None, error: str | None = None,
              wall_s: float | None = None) -> dict[str, Any]:
    """The figures of one size (None where the run gave none)."""
    row: dict[str, Any] = {"vehicles": vehicles, "error": error, "wall_s": wall_s}
    if report is None:
        return {**row, "obus": None, "holds_real_time": False}
    rt = report["realtime"]
    row.update({
        "obus": _get(report, "config", "obus"), "workers": _get(report, "config", "workers"),
        "rsus": _get(report, "config", "rsus"),
        "real_time_factor": rt.get("real_time_factor"), "report_lag_p99_ms": rt.get("report_lag_p99_ms"),
        "can_late_pct": rt.get("can_late_pct"), "can_late_max_ms": rt.get("can_late_max_ms"),
        "worker_overruns": rt.get("worker_overruns"), "obu_cpu_ms_per_sim_s": rt.get("obu_cpu_ms_per_sim_s"),
        "cpu_cores_used": rt.get("cpu_cores_used"), "holds_real_time": bool(rt.get("holds_real_time")),
        "not_real_time_because": rt.get("not_real_time_because", []),
        "late_start_s": rt.get("late_start_s"), "verdict": rt.get("verdict"),
        "lost": _get(report, "calibration", "lost"), "actuations": _get(report, "calibration", "actuations"),
        "wrong": _get(report, "association", "wrong"), "missed_pct": _get(report, "association", "missed_pct"),
        "ambiguous": _get(report, "association", "ambiguous"),
        "calibration_latency_p99_ms": _get(report, "latency_ms", "actuation_to_collector", "p99"),
        "obu_calibration_latency_p99_ms": _get(report, "latency_ms", "actuation_to_obu", "p99"),
        "lane_correct_pct": _get(report, "accuracy", "tracking", "lane_correct_pct"),
    })
    return row


def sweep_failure(sweep: Mapping[str, Any]) -> str | None:
    """Why no size of ``sweep`` (:func:`run_sweep`'s result) could run, naming each size's error; None when at
    least one ran (whether it held real time or not)."""
    rows = sweep.get("rows", [])
    if not rows or any(r.get("obus") is not None for r in rows):
        return None
    errors = [f"{r['vehicles']} vehicles: {r.get('error') or 'no result'}" for r in rows]
    return f"no size of the sweep could run ({len(rows)} tried): " + "; ".join(errors)


def run_sweep(sizes: Sequence[int], base: LoadTestConfig, *,
              on_start: Callable[[int, int, int], None] | None = None,
              on_done: Callable[[dict[str, Any]], None] | None = None,
              on_progress: Callable[[Progress], None] | None = None,
              on_message: Callable[[str], None] | None = None,
              run: Callable[..., LoadTestResult] = run_loadtest) -> dict[str, Any]:
    """One run per size (module docstring); ``on_start(k, of, vehicles)`` before each, ``on_done(row)`` after."""
    rows: list[dict[str, Any]] = []
    reports: dict[str, Any] = {}
    for k, n in enumerate(sizes, start=1):
        if on_start is not None:
            on_start(k, len(sizes), n)
        cfg = dataclasses.replace(base, vehicles=n, work_dir=base.work_dir / f"n{n:04d}")
        t0 = time.monotonic()
        try:
            result = run(cfg, on_progress, on_message)
        except (ValueError, SystemRunError) as exc:
            row = sweep_row(n, None, f"{type(exc).__name__}: {exc}", time.monotonic() - t0)
        else:
            row = sweep_row(n, result.report, None, time.monotonic() - t0)
            reports[str(n)] = result.report
        rows.append(row)
        if on_done is not None:
            on_done(row)
    held = [r["vehicles"] for r in rows if r["holds_real_time"]]
    return {"criteria": real_time_criteria(base.worker_tick_s), "sizes": list(sizes), "rows": rows, "reports": reports,
            "largest_real_time": max(held) if held else None}
