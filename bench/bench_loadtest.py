"""``cvis loadtest`` benchmark: the figures of issue 5 -- calibrations lost, association, latency, lane correct %,
CPU per process, the OBU cost (CPU ms per simulated second per hosted OBU), real-time factor -- and the projection of
the CPU needed for 200 vehicles.

Runs in real time (bounded: the simulated seconds below). By default the corridor at 10 cars (40 s) and the
load-test ring (``road_db/data/ring.json``, cars driving round for the whole run) at 100 cars (120 s); set
``CVIS_BENCH_LOADTEST_SIZES=50,100,200`` and ``CVIS_BENCH_LOADTEST_DURATION=180`` for other ring sizes (a sweep).
Run: ``python -m bench loadtest``. Figures measured while other work shares the CPU are not the machine's own.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

from cvis.loadtest import LoadTestConfig, run_loadtest
from road_db import default_db_path

RING = Path(default_db_path()).with_name("ring.json")


def _fmt(v: Any, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def run_size(vehicles: int, duration_s: float, road_db: Path | None = None, seed: int = 1) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="cvis-bench-loadtest-") as tmp:
        t0 = time.perf_counter()
        result = run_loadtest(LoadTestConfig(vehicles=vehicles, duration_s=duration_s, work_dir=Path(tmp),
                                             road_db=road_db, seed=seed))
        result.report["config"]["wall_total_s"] = time.perf_counter() - t0
        return result.report


def projection(r: dict[str, Any], vehicles: int = 200) -> str:
    """CPU cores ``vehicles`` OBUs would need at this run's per-OBU cost, plus this run's other processes."""
    per_obu = r["realtime"]["obu_cpu_ms_per_sim_s"]
    others = sum((p["run_cpu_pct"] or 0.0) for p in r["processes"].values() if not p["obus"]) / 100.0
    if per_obu is None:
        return "  projection: -"
    return (f"  projection to {vehicles} OBUs: {vehicles * per_obu / 1e3:.2f} cores for the workers + "
            f"{others:.2f} for the collector, router and RSUs of this run (they grow with N too)")


def summary_lines(r: dict[str, Any]) -> list[str]:
    cal, assoc, lat, rt = r["calibration"], r["association"], r["latency_ms"], r["realtime"]
    trk = r["accuracy"].get("tracking", {})
    cfg = r["config"]
    lines = [
        f"N={cfg['obus']} on {cfg.get('road_db_name', cfg['road_db'])} ({cfg['workers']} workers x <= "
        f"{cfg['obus_per_worker']} OBUs, {cfg['rsus']} RSUs), {cfg['duration_s']:g} s sim, "
        f"{cfg['wall_total_s']:.0f} s wall in all",
        f"  calibrations sent/received/applied/lost: {cal['sent']}/{cal['received']}/{cal['applied']}/{cal['lost']} "
        f"(actuations {cal['actuations']})",
        f"  crossings correct/missed/wrong/ambiguous: {assoc['correct']}/{assoc['missed']}/{assoc['wrong']}/"
        f"{assoc['ambiguous']} of {assoc['crossings']} (missed {_fmt(assoc['missed_pct'])} %)",
        "  latency actuation->collector p50/p99/max ms: " + "/".join(
            _fmt(lat["actuation_to_collector"][k], 2) for k in ("p50", "p99", "max")),
        "  latency report->collector p50/p99/max ms: " + "/".join(
            _fmt(lat["report_to_collector"][k], 1) for k in ("p50", "p99", "max")),
        f"  tracking: lane correct {_fmt(trk.get('lane_correct_pct'), 2)} %, across p95 "
        f"{_fmt(trk.get('across', {}).get('p95_m'), 2)} m, along p95 {_fmt(trk.get('along', {}).get('p95_m'), 2)} m",
        f"  OBU cost {_fmt(rt['obu_cpu_ms_per_sim_s'], 2)} ms CPU per sim s per OBU; all processes "
        f"{_fmt(rt['cpu_cores_used'], 2)} cores during the run",
        f"  real-time factor {_fmt(rt['real_time_factor'], 3)}, holds real time {rt['holds_real_time']} "
        f"{rt['not_real_time_because'] or ''}; late CAN frames {rt['can_frames_late']}/{rt['can_frames_sent']} "
        f"(max {_fmt(rt['can_late_max_ms'])} ms), worker overruns {rt['worker_overruns']}/{rt['worker_turns']}",
    ]
    lines += [f"  {name}: CPU {_fmt(p['run_cpu_pct'])} % during the run, RSS {_fmt(p['rss_max_mb'], 0)} MB"
              + (f" ({p['obus']} OBUs)" if p["obus"] else "") for name, p in r["processes"].items()]
    lines.append(projection(r))
    return lines


def main() -> None:
    sizes = os.environ.get("CVIS_BENCH_LOADTEST_SIZES")
    duration_s = float(os.environ.get("CVIS_BENCH_LOADTEST_DURATION", "120"))
    runs: list[tuple[int, float, Path | None]] = [(10, 40.0, None), (100, duration_s, RING)]
    if sizes:
        runs = [(int(n), duration_s, RING) for n in sizes.split(",")]
    print(f"(load average at the start: {' '.join(f'{x:.2f}' for x in os.getloadavg())})", flush=True)
    for vehicles, dur, db in runs:
        report = run_size(vehicles, dur, db)
        print("\n".join(summary_lines(report)), flush=True)
        print(f"(load average now: {' '.join(f'{x:.2f}' for x in os.getloadavg())})", flush=True)


if __name__ == "__main__":
    main()
