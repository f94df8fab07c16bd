"""``cvis loadtest`` end to end: the CLI as a real subprocess runs a small load test (10 simulated cars of the
``load`` scenario for 36 s, 2 worker processes of 5 OBUs each, the router and both RSUs on loopback) and writes its
JSON report and plots; plus the load scenario's own guarantees and its errors.

Bounds: calibration is reliable on loopback (zero lost, every actuation received); an OBU never accepts another
car's crossing; a report flagged ``tracking`` (1-sigma across < 0.5 m) names the true lane and is within 1.5 m
(3 sigma) across.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from cvis.loadtest_report import REPORT_SECTIONS
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from sim.load_scenario import load_scenario
from sim.world import DEFAULT_T0_NS

INDEX = RoadIndex.build(load_road_db(default_db_path()))
REPO = Path(__file__).resolve().parents[2]

@dataclass
class Outcome:
    proc: subprocess.CompletedProcess[str]
    report: dict[str, object]
    work: Path
    plots: Path


def _cli(*args: str, timeout_s: float = 150.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cvis", "loadtest", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout_s, check=False)


@pytest.fixture(scope="module")
def outcome(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Outcome]:
    root = tmp_path_factory.mktemp("loadtest")
    out, plots, work = root / "report.json", root / "plots", root / "work"
    proc = _cli("--vehicles", "10", "--duration", "36", "--obus-per-worker", "5", "--seed", "1", "--out", str(out),
                "--plot", str(plots), "--work-dir", str(work))
    assert proc.returncode == 0, proc.stderr[-4000:]
    yield Outcome(proc, json.loads(out.read_text(encoding="utf-8")), work, plots)


def _section(o: Outcome, name: str) -> dict[str, object]:
    value = o.report[name]
    assert isinstance(value, dict)
    return value


def test_the_report_has_every_section_and_the_table_is_printed(outcome: Outcome) -> None:
    assert set(outcome.report) == set(REPORT_SECTIONS)
    cfg = _section(outcome, "config")
    assert cfg["obus"] == 10 and cfg["workers"] == 2 and cfg["rsus"] == 2
    assert cfg["zenoh_mode"] == "peer"  # the default (test_loadtest_start runs one as clients of the router)
    assert "calibrations lost" in outcome.proc.stdout and "real-time factor" in outcome.proc.stdout
    assert "2 RSUs and 10 OBUs in 2 worker processes running" in outcome.proc.stderr
    # no terminal: progress as a plain line every 10 s of simulated time (a live bar on a terminal)
    progress = [line for line in outcome.proc.stderr.splitlines() if line.startswith("  sim time ")]
    assert len(progress) >= 2, outcome.proc.stderr
    # how the run keeps up, live: the late share of the last seconds' CAN frames and the newest reports' lag
    assert all(re.search(r"late frames \d+\.\d\d %  lag p99 \d+ ms", line) for line in progress), progress
    for name in ("accuracy_vs_distance.png", "calibration_latency.png", "processes.png", "summary.png"):
        assert (outcome.plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_calibration_is_lost(outcome: Outcome) -> None:
    cal = _section(outcome, "calibration")
    assert isinstance(cal["actuations"], int) and cal["actuations"] >= 10  # every car crosses its first row
    assert cal["lost"] == 0 and cal["received"] == cal["actuations"], cal
    assert isinstance(cal["sent"], int) and cal["sent"] >= cal["actuations"], cal
    assert isinstance(cal["obu_received"], int) and cal["obu_received"] >= cal["actuations"], cal
    loss = _section(outcome, "loss")
    calibrations = loss["calibrations"]
    assert isinstance(calibrations, dict), loss
    assert {k: calibrations[k] for k in ("expected", "received", "lost")} == {
        "expected": cal["actuations"], "received": cal["actuations"], "lost": 0}
    per_rsu = calibrations["per_rsu"]
    assert set(per_rsu) == {"rsu_I1", "rsu_I2"} and all(r["lost"] == 0 for r in per_rsu.values()), per_rsu
    positions = loss["positions"]
    assert isinstance(positions, dict) and positions["published"] > 1000 and positions["lost"] == 0, positions


def test_no_obu_accepts_another_cars_crossing(outcome: Outcome) -> None:
    assoc = _section(outcome, "association")
    assert assoc["wrong"] == 0 and assoc["unknown"] == 0 and assoc["wrong_items"] == [], assoc
    assert isinstance(assoc["correct"], int) and assoc["correct"] >= 8, assoc  # all but ambiguous ones
    assert assoc["correct"] == _section(outcome, "calibration")["applied"]


def test_tracking_reports_are_lane_level(outcome: Outcome) -> None:
    tracking = _section(outcome, "accuracy")["tracking"]
    assert isinstance(tracking, dict) and tracking["n"] > 200, tracking
    assert tracking["lane_correct_pct"] >= 99.5, tracking  # the goal
    every = _section(outcome, "accuracy")["all"]  # degraded ones too: they claim a lane, if not lane-level
    assert isinstance(every, dict) and every["lane_correct_pct"] >= 99.0, every
    assert tracking["across"]["max_m"] < 1.5 and tracking["along"]["max_m"] < 3.0, tracking


def procs_loop_keys(o: Outcome) -> set[str]:
    """The keys of the workers' loop statistics in the report (the raw latencies stay out of it)."""
    procs = _section(o, "processes")
    return {k for p in procs.values() if isinstance(p, dict) for k in p.get("loop", {})}


def test_latencies_processes_and_real_time(outcome: Outcome) -> None:
    lat = _section(outcome, "latency_ms")
    cal = lat["actuation_to_collector"]
    assert isinstance(cal, dict) and cal["n"] >= 10 and 0.0 < cal["max"] < 100.0, cal
    rsu, rest = lat["actuation_to_rsu_put"], lat["rsu_put_to_collector"]  # the same messages, split at the put
    assert isinstance(rsu, dict) and isinstance(rest, dict) and rsu["n"] == rest["n"] == cal["n"], lat
    assert 0.0 <= rsu["p50"] <= cal["p50"] and 0.0 < rest["p50"] <= cal["p50"], lat
    at_obus = lat["actuation_to_obu"]  # in the OBUs' own processes: each calibration reaches at least its car's OBU
    assert isinstance(at_obus, dict) and at_obus["n"] >= cal["n"] and 0.0 < at_obus["p50"] < 100.0, lat
    assert "calibration_rx_us" not in procs_loop_keys(outcome)
    procs = _section(outcome, "processes")
    assert set(procs) == {"collector", "router", "rsu_I1", "rsu_I2", "worker00", "worker01"}
    for name, p in procs.items():
        assert isinstance(p, dict) and p["cpu_pct"] > 0.0 and p["rss_max_mb"] > 20.0, (name, p)
    rt = _section(outcome, "realtime")
    assert isinstance(rt["real_time_factor"], float) and 0.97 < rt["real_time_factor"] < 1.03, rt
    assert isinstance(rt["holds_real_time"], bool) and rt["queue_overflow"] == 0, rt  # the verdict is a bench's
    assert rt["report_lag_p99_ms"] < 1000.0 and rt["can_frames_sent"] > 10_000, rt
    assert isinstance(rt["obu_cpu_ms_per_sim_s"], float) and 0.0 < rt["obu_cpu_ms_per_sim_s"] < 100.0, rt
    assert {"turns", "overruns", "busy_s", "max_turn_ms"} <= set(procs["worker00"]["loop"]), procs["worker00"]
    for log in (outcome.work / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(encoding="utf-8"), log


def test_no_car_first_loop_is_crossed_by_another_car_after_it_departed(outcome: Outcome) -> None:
    """The rule that makes the start hints safe in traffic (sim.load_scenario), checked on the simulated run."""
    run = outcome.work / "run"
    summary = json.loads((run / "summary.json").read_text(encoding="utf-8"))
    scenario = load_scenario(INDEX, 1, vehicles=10, duration_s=36.0)
    depart_ns = {v.vehicle_id: DEFAULT_T0_NS + round(v.depart_s * 1e9) for v in scenario.vehicles}
    assert sorted(depart_ns) == sorted(str(v["vehicle_id"]) for v in summary["vehicles"])
    crossings = [json.loads(line) for line in (run / "crossings.jsonl").read_text(encoding="utf-8").splitlines()]
    first: dict[str, dict[str, object]] = {}
    for c in crossings:
        first.setdefault(c["vehicle_id"], c)
    assert len(first) == 10
    for vid, mine in first.items():
        intruders = [c for c in crossings if c["loop_id"] == mine["loop_id"] and c["vehicle_id"] != vid
                     and depart_ns[vid] <= c["entry_t_ns"] <= mine["entry_t_ns"]]
        assert not intruders, (vid, mine, intruders)


def test_the_load_scenario_mixes_groups_and_rejects_what_does_not_fit() -> None:
    sc = load_scenario(INDEX, 3, vehicles=40, duration_s=120.0, headway_s=1.2)
    assert len(sc.vehicles) == 40 and len({v.vehicle_id for v in sc.vehicles}) == 40
    assert {"pair", "platoon", "turn", "single"} <= set(sc.options["groups"])
    assert max(v.depart_s for v in sc.vehicles) <= 120.0 - 8.0
    with pytest.raises(ValueError, match=r"only \d+ of 200 cars fit in 30 s"):
        load_scenario(INDEX, 0, vehicles=200, duration_s=30.0)
    with pytest.raises(ValueError, match="headway_s must be in"):
        load_scenario(INDEX, 0, vehicles=5, headway_s=0.2)
    with pytest.raises(ValueError, match="unknown option"):
        load_scenario(INDEX, 0, vehicles=5, lane_count=3)


def test_the_cli_names_a_scenario_that_does_not_fit() -> None:
    proc = _cli("--vehicles", "300", "--duration", "20", timeout_s=60.0)
    assert proc.returncode == 2, proc.stderr
    assert "error: scenario 'load': only" in proc.stderr and "of 300 cars fit in 20 s" in proc.stderr
