"""``cvis loadtest``'s start: the lead counts every process that must start (RSUs too), and a late start is
reported (``realtime.late_start_s``, the table) and not held against the OBUs: the frames and reports before the
start caught up are left out of the real-time verdict, whose text says so."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from cvis.loadtest import judge_start, start_lead_s, verdict_text
from cvis.loadtest_report import real_time_criteria

REPO = Path(__file__).resolve().parents[2]


def test_the_lead_counts_every_process_that_must_start() -> None:
    # ring database, 10 vehicles: 10 RSUs and 4 workers took up to 11.6 s to start on 2 cores (the old lead, 8.5 s,
    # counted the workers alone and started 1-2.6 s late)
    assert start_lead_s(14, 10) >= 12.5
    assert start_lead_s(14, 10) - start_lead_s(4, 10) >= 8.0  # ten RSUs are ten processes to start
    assert start_lead_s(2 + 2, 10) < start_lead_s(10 + 2, 10)


def _realtime(**kw: Any) -> dict[str, Any]:
    rt: dict[str, Any] = {"real_time_factor": 1.05, "report_lag_p99_ms": 1446.0, "can_frames_sent": 25000,
                          "can_frames_late": 2450, "can_late_pct": 9.8, "queue_overflow": 0,
                          "holds_real_time": False, "criteria": real_time_criteria(0.02)}
    rt["not_real_time_because"] = ["report lag p99 1446.0 ms > 100 ms", "9.8 % of CAN frames late"]
    rt.update(kw)
    return rt


def test_a_late_start_is_judged_from_when_it_caught_up() -> None:
    ready = 1_000_000_000_000
    loops = {"worker00": {"caught_up_ns": ready + 30_000_000, "start_frames_sent": 2500, "start_frames_late": 2440},
             "worker01": {}}  # one that never caught up: its reports are judged from when the last process was ready
    vehicles = {"worker00": ("a",), "worker01": ("b",)}
    early = [(ready + 1_500_000_000, ready - 1_000_000_000 + k * 100_000_000, "a", k) for k in range(10)]
    later = [(t + 20_000_000, t, v, 0) for v in ("a", "b") for t in range(ready + 100_000_000, ready + 10 ** 10,
                                                                            100_000_000)]
    b_before = [(ready + 1_000_000_000, ready - 500_000_000, "b", 1)]
    rt = _realtime()
    judge_start(rt, 1.7, loops, vehicles, ready, [*early, *b_before, *later])
    assert rt["late_start_s"] == 1.7
    assert rt["can_frames_sent"] == 22500 and rt["can_frames_late"] == 10
    assert rt["start_frames_left_out"] == 2500 and rt["start_reports_left_out"] == 11
    assert rt["report_lag_p99_ms"] == pytest.approx(20.0)
    # the backlog's reports (computed a second before they came) no longer make simulated time outrun the clock
    assert rt["real_time_factor"] == pytest.approx(1.0) and rt["sim_s"] == pytest.approx(9.8)
    assert rt["holds_real_time"] is True and rt["not_real_time_because"] == []
    assert rt["verdict"].startswith("late start 1.7 s: ") and rt["verdict"].endswith("holds real time")


def test_only_the_start_frames_of_obus_the_totals_count_are_left_out() -> None:
    # b did not answer the final status query: the report's totals (22,500 frames, 10 late) hold a's alone, so
    # b's backlog of 2,400 late frames must not be taken off them (it made the run look in time)
    loops = {"worker00": {"caught_up_ns": 5, "start_frames_sent": 5000, "start_frames_late": 2440,
                          "start_frames_by_vehicle": {"a": [2500, 40], "b": [2500, 2400]}}}
    rt = _realtime(can_frames_sent=25000, can_frames_late=2450)
    judge_start(rt, 1.0, loops, {"worker00": ("a", "b")}, 0, [], answered={"a"})
    assert rt["start_frames_left_out"] == 2500 and rt["start_late_frames_left_out"] == 40
    assert rt["can_frames_sent"] == 22500 and rt["can_frames_late"] == 2410
    everyone = _realtime(can_frames_sent=25000, can_frames_late=2450)
    judge_start(everyone, 1.0, loops, {"worker00": ("a", "b")}, 0, [], answered={"a", "b"})
    assert everyone["can_frames_sent"] == 20000 and everyone["can_frames_late"] == 10


def test_an_on_time_start_keeps_the_verdict_and_says_zero() -> None:
    rt = _realtime()
    judge_start(rt, 0.0, {}, {"worker00": ("a",)}, 0, [])
    assert rt["late_start_s"] == 0.0 and rt["holds_real_time"] is False and rt["can_late_pct"] == 9.8
    assert rt["verdict"].startswith("NOT real time: report lag p99") and "late start" not in rt["verdict"]
    assert verdict_text(False, ["x"], 2.04) == "late start 2.0 s: judged from when it caught up: NOT real time: x"


def test_a_forced_late_start_is_reported_and_not_held_against_the_obus(tmp_path: Path) -> None:
    """A real run whose epoch is put 2 s before the router is up (every process then starts seconds late), its
    processes clients of the router (the suite's other load test runs the default, peers)."""
    out = tmp_path / "r.json"
    code = ("import sys\nimport cvis.loadtest as lt\nlt.start_lead_s = lambda processes, obus: -2.0\n"
            "from cvis.cli import main\nsys.exit(main(sys.argv[1:]))\n")
    proc = subprocess.run([sys.executable, "-c", code, "loadtest", "--vehicles", "3", "--duration", "10", "--seed",
                           "2", "--zenoh-mode", "client", "--out", str(out), "--work-dir", str(tmp_path / "w")],
                          capture_output=True, text=True, cwd=REPO, timeout=150, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "(late start)" in proc.stderr
    report = json.loads(out.read_text(encoding="utf-8"))
    rt = report["realtime"]
    assert report["config"]["zenoh_mode"] == "client"
    assert report["calibration"]["lost"] == 0 and report["association"]["wrong"] == 0, report["association"]
    assert rt["late_start_s"] > 0.5, rt
    assert rt["start_frames_left_out"] >= rt["start_late_frames_left_out"] >= 0, rt
    assert rt["verdict"].startswith(f"late start {rt['late_start_s']:.1f} s: "), rt
    # what is judged is what came after the start caught up: the backlog is not counted late
    assert rt["can_late_pct"] is not None and rt["can_late_pct"] < 5.0, rt
    assert 0.9 < rt["real_time_factor"] < 1.1, rt  # the backlog's old reports do not make it look faster than time
    assert "│ late start (last" in proc.stdout and f"{rt['late_start_s']:.1f} s: " in proc.stdout, proc.stdout
    assert "│ verdict" in proc.stdout
    assert "included" in proc.stdout  # the max late frame is the whole run's, the start's backlog in it: said so
    # the distance breakdown (the JSON's by_distance) in the table
    assert "│ since calibration 0-25 m" in proc.stdout and "along / across p95" in proc.stdout, proc.stdout
