"""The load test's PNG plots (:mod:`cvis.loadtest_plots`) from a saved report: every figure of one run and of a
sweep is written as a valid PNG, every panel's JSON path exists in a real report, and reports missing sections
(older ones, failed sizes) plot what they have instead of failing."""

from __future__ import annotations

import copy
import json
import math
import struct
from pathlib import Path
from typing import Any, cast

import pytest

from cvis.loadtest import LoadTestResult
from cvis.loadtest_plots import (
    CALIBRATION_LATENCY_GOAL_MS,
    LATENCIES,
    SUMMARY_PANELS,
    SWEEP_MORE_PANELS,
    SWEEP_PANELS,
    SWEEP_ROW_KEYS,
    json_value,
    plot_latency_distribution,
    write_plots,
    write_report_plots,
    write_sweep_plots,
)
from cvis.loadtest_sweep import sweep_row

# a 10-vehicle run's report (`cvis loadtest --out`), trimmed: 4 processes, 4 distance bins, no wrong_items
REPORT: dict[str, Any] = json.loads("""
{"config": {"vehicles": 10, "obus": 10, "duration_s": 15.0, "workers": 4, "rsus": 10}, "calibration":
{"actuations": 10, "sent": 10, "received": 10, "received_messages": 10, "lost": 0, "obu_received": 18,
"applied": 10}, "association": {"crossings": 10, "correct": 10, "missed": 0, "wrong": 0, "ambiguous": 0,
"unknown": 0, "missed_pct": 0.0, "wrong_items": []}, "latency_ms": {"actuation_to_obu": {"n": 18, "p50": 1.809,
"p95": 4.574, "p99": 4.88, "max": 4.957}, "actuation_to_collector": {"n": 10, "p50": 2.522, "p95": 3.684, "p99":
3.759, "max": 3.778}, "actuation_to_rsu_put": {"n": 10, "p50": 0.416, "p95": 1.275, "p99": 1.823, "max": 1.96},
"rsu_put_to_collector": {"n": 10, "p50": 1.816, "p95": 3.297, "p99": 3.405, "max": 3.432},
"actuation_to_fix_report": {"n": 10, "p50": 2093.179, "p95": 2128.218, "p99": 2132.65, "max": 2133.758},
"report_to_collector": {"n": 1517, "p50": 16.335, "p95": 38.327, "p99": 348.211, "max": 552.217}}, "loss":
{"positions": {"published": 1512, "received": 1512, "lost": 0, "loss_pct": 0.0, "vehicles_with_loss": []},
"calibrations": {"expected": 10, "received": 10, "lost": 0}, "unanswered_status": []}, "accuracy": {"all": {"n":
736, "along": {"p50_m": 0.231, "p95_m": 0.533, "max_m": 0.775}, "across": {"p50_m": 0.258, "p95_m": 5.359,
"max_m": 7.56}, "lane_correct_pct": 99.668, "n_lane": 602}, "tracking": {"n": 121, "along": {"p50_m": 0.132,
"p95_m": 0.196, "max_m": 0.24}, "across": {"p50_m": 0.135, "p95_m": 0.472, "max_m": 0.567}, "lane_correct_pct":
100.0, "n_lane": 121}}, "by_distance": [{"from_m": 0.0, "to_m": 25.0, "n": 48, "along": {"p50_m": 0.123,
"p95_m": 0.261, "max_m": 0.286}, "across": {"p50_m": 2.255, "p95_m": 3.099, "max_m": 3.319}, "lane_correct_pct":
100.0, "n_lane": 30}, {"from_m": 25.0, "to_m": 50.0, "n": 226, "along": {"p50_m": 0.168, "p95_m": 0.506,
"max_m": 0.647}, "across": {"p50_m": 0.289, "p95_m": 5.49, "max_m": 6.426}, "lane_correct_pct": 100.0, "n_lane":
135}, {"from_m": 50.0, "to_m": 100.0, "n": 296, "along": {"p50_m": 0.26, "p95_m": 0.517, "max_m": 0.775},
"across": {"p50_m": 0.172, "p95_m": 6.398, "max_m": 7.56}, "lane_correct_pct": 100.0, "n_lane": 271}, {"from_m":
100.0, "to_m": 150.0, "n": 154, "along": {"p50_m": 0.412, "p95_m": 0.534, "max_m": 0.563}, "across": {"p50_m":
0.294, "p95_m": 0.524, "max_m": 0.641}, "lane_correct_pct": 98.701, "n_lane": 154}], "processes": {"collector":
{"pid": 3233, "cpu_pct": 29.814, "cpu_s": 4.3, "rss_max_mb": 91.763, "obus": 0, "run_cpu_pct": 1.565,
"run_cpu_s": 0.21}, "router": {"pid": 3265, "cpu_pct": 6.656, "cpu_s": 0.96, "rss_max_mb": 79.614, "obus": 0,
"run_cpu_pct": 1.267, "run_cpu_s": 0.17}, "rsu_J1": {"pid": 3300, "cpu_pct": 7.627, "cpu_s": 1.1, "rss_max_mb":
83.984, "obus": 0, "run_cpu_pct": 0.298, "run_cpu_s": 0.04}, "worker00": {"pid": 3311, "cpu_pct": 10.955,
"cpu_s": 1.58, "rss_max_mb": 85.553, "obus": 3, "run_cpu_pct": 4.098, "run_cpu_s": 0.55}}, "realtime": {"sim_s":
15.6, "wall_s": 15.321, "real_time_factor": 1.018, "report_lag_p99_ms": 348.211, "can_frames_sent": 25147,
"can_frames_late": 674, "can_late_pct": 2.68, "can_late_max_ms": 548.526, "queue_overflow": 0,
"obu_cpu_ms_per_sim_s": 13.562, "cpu_cores_used": 0.189, "worker_overruns": 4, "worker_turns": 3051, "criteria":
{"real_time_factor_min": 0.98, "report_lag_p99_max_ms": 100.0, "late_frames_max_pct": 0.1, "late_after_ms":
50.0, "queue_overflow_max": 0}, "holds_real_time": false}}
""")
RUN_PNGS = {"accuracy_vs_distance.png", "calibration_latency.png", "processes.png", "summary.png"}
SWEEP_PNGS = {"sweep.png", "sweep_more.png"}


def _report(**drop: bool) -> dict[str, Any]:
    """A copy of :data:`REPORT` without the sections named."""
    return {k: v for k, v in copy.deepcopy(REPORT).items() if k not in drop}


def _check_pngs(paths: list[Path], names: set[str]) -> None:
    import matplotlib.image

    assert {p.name for p in paths} == names and all(p.parent == paths[0].parent for p in paths)
    assert {p.name for p in paths[0].parent.iterdir()} == names
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", p
        width, height = struct.unpack(">II", data[16:24])
        assert 400 <= width <= 3000 and 300 <= height <= 3000, (p, width, height)
        assert 10_000 < len(data) < 2_000_000, (p, len(data))
        assert matplotlib.image.imread(p).shape[:2] == (height, width)  # decodes


def test_json_paths_fan_out_sum_divide_and_skip_what_is_missing() -> None:
    assert json_value(REPORT, "realtime.real_time_factor") == pytest.approx(1.018)
    assert json_value(REPORT, "processes.*.rss_max_mb") == pytest.approx(91.763)
    assert json_value(REPORT, "processes.+.obus") == 3.0
    assert json_value(REPORT, "calibration.obu_received/calibration.actuations") == pytest.approx(180.0)
    assert json_value(REPORT, "loss.calibrations.lost/loss.calibrations.expected") == 0.0
    assert json_value(REPORT, "calibration.lost/association.unknown") is None  # / 0
    for missing in ("nope", "realtime.nope.p99", "realtime.holds_real_time", "association.wrong_items",
                    "realtime.criteria", "processes.*.nope", "nope/calibration.sent"):
        assert json_value(REPORT, missing) is None, missing
    assert json_value({"a": {"b": None}}, "a.b") is None and json_value({"a": math.nan}, "a") is None
    assert json_value({"a": 3}, "a.b") is None and json_value({}, "a") is None


def test_every_panel_path_is_in_a_real_report_and_the_row_keys_match_sweep_row() -> None:
    panels = (*SUMMARY_PANELS, *SWEEP_PANELS, *SWEEP_MORE_PANELS)
    paths = [p for panel in panels for _, p in panel.series] + [p.ref for p in panels if p.ref]
    paths += [f"{path}.{k}" for _, path in LATENCIES for k in ("n", "p50", "p95", "p99", "max")]
    assert [p for p in paths if json_value(REPORT, p) is None] == []
    row = sweep_row(10, REPORT)
    for path, key in SWEEP_ROW_KEYS.items():
        assert row[key] == pytest.approx(json_value(REPORT, path)), (path, key)


def test_one_run_writes_every_figure(tmp_path: Path) -> None:
    paths = write_report_plots(REPORT, tmp_path / "plots", [1.9, 2.5, 3.1, 3.7])
    _check_pngs(paths, RUN_PNGS)
    # the CLI's call: a LoadTestResult (the plots read its report and latencies only)
    result = LoadTestResult(REPORT, cast(Any, None), [2.0, 3.0], [2.5, 3.5, 40.0])
    _check_pngs(write_plots(result, tmp_path / "cli"), RUN_PNGS)


def test_theplot_latency_distribution_is_the_share_at_least_this_late_against_the_goal() -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    try:
        plot_latency_distribution(ax, [12.0, 3.0, 0.0, 6.0], [2.0])
        obu, collector = ax.lines[0], ax.lines[1]
        assert list(obu.get_xdata()) == [1e-3, 3.0, 6.0, 12.0]  # 0 ms kept, at the log axis's floor
        assert list(obu.get_ydata()) == [1.0, 0.75, 0.5, 0.25]  # the latest of n: 1/n of them at least that late
        # between 6 and 12 ms one of the four is at least so late: the step takes the later sample's value
        assert obu.get_drawstyle() == "steps-pre"
        assert list(collector.get_xdata()) == [2.0] and list(collector.get_ydata()) == [1.0]
        assert "n=4" in str(obu.get_label()) and "OBU" in str(obu.get_label())
        goal = [line for line in ax.lines if "goal" in str(line.get_label())]
        assert len(goal) == 1 and list(goal[0].get_xdata()) == [CALIBRATION_LATENCY_GOAL_MS] * 2
        assert ax.get_xscale() == ax.get_yscale() == "log"
    finally:
        plt.close(fig)


def test_a_report_missing_sections_plots_the_rest(tmp_path: Path) -> None:
    old = _report(processes=True, by_distance=True, calibration=True)
    del old["latency_ms"]["actuation_to_obu"]
    del old["realtime"]["criteria"]
    _check_pngs(write_report_plots(old, tmp_path / "old"), {"calibration_latency.png", "summary.png"})
    bare = {"realtime": {"real_time_factor": 0.5}, "by_distance": [{"from_m": 0.0, "to_m": None, "n": 3}]}
    _check_pngs(write_report_plots(bare, tmp_path / "bare"), {"summary.png", "accuracy_vs_distance.png"})
    assert write_report_plots({"unknown": 1}, tmp_path / "none") == []


def test_a_sweep_plots_every_figure_against_n_and_skips_what_a_size_lacks(tmp_path: Path) -> None:
    small = _report(processes=True, accuracy=True)
    small["config"]["obus"] = 5
    small["realtime"]["real_time_factor"] = 1.0
    rows = [sweep_row(5, small), sweep_row(10, REPORT), sweep_row(300, None, "ValueError: too many"),
            {"vehicles": 20, "obus": 20, "real_time_factor": 0.9, "report_lag_p99_ms": 800.0}]  # no report
    sweep = {"sizes": [5, 10, 20, 300], "rows": rows, "reports": {"5": small, "10": REPORT}}
    _check_pngs(write_sweep_plots(sweep, tmp_path / "all"), SWEEP_PNGS)
    _check_pngs(write_sweep_plots(rows, tmp_path / "rows"), SWEEP_PNGS)  # rows alone: what they carry
    failed = [sweep_row(300, None, "ValueError: too many")]
    _check_pngs(write_sweep_plots(failed, tmp_path / "failed"), SWEEP_PNGS)  # every panel "no data"
