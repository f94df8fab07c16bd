"""The pieces of ``cvis demo`` (fast): the demo scenario, scoring with known numbers, the summary tables, the
collector and the process helpers of :mod:`cvis.system` against a real router. The whole system runs in
tests/cvis/test_system.py."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from rich.console import Console

from cvis.demo import accuracy_table, association_table, counts_text, router_process
from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher
from cvis.scoring import (
    AcceptedCrossing,
    Actuation,
    TruthTrack,
    accepted_crossings,
    calibration_counts,
    latency_stats,
    position_errors,
    score_association,
    score_run,
)
from cvis.system import Collector, DaemonProcess, SystemRunError, load_actuations, start_hints, wait_ready
from obu.profile import find_profile
from protocol import keys
from protocol.codec import encode
from protocol.position import PositionReport, PositionStatus, Provenance
from protocol.status import Heartbeat
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from sim.demo_scenario import DEMO_VEHICLES, align_side_by_side, demo_scenario
from sim.ecu import EcuModel
from tests.conftest import free_tcp_port

INDEX = RoadIndex.build(load_road_db(default_db_path()))
T0 = 1_700_000_000_000_000_000
OFFSET = 97_000_000_000  # common clock - sim clock


def _report(t_sim_s: float, x: float, y: float, *, vid: str = "car", lane: str | None = "e_link_1",
            status: PositionStatus = PositionStatus.TRACKING, prov: tuple[str, int] | None = None) -> PositionReport:
    t = T0 + OFFSET + round(t_sim_s * 1e9)
    p = None if prov is None else Provenance(rsu_id="rsu_I1", loop_id=prov[0], actuate_time_ns=prov[1],
                                             distance_since_m=1.0, time_since_s=0.1)
    return PositionReport(sender_id=vid, seq=0, sent_at_ns=t, vehicle_id=vid, t_ns=t, status=status,
                          section_id="e_link" if lane else None, lane_id=lane, s_m=10.0 if lane else None,
                          x_m=x, y_m=y, provenance=p)


def _track() -> TruthTrack:
    """Eastbound on e_link lane 1 (heading +x), 10 m/s, x = 20 + 10 t, y = the lane centre."""
    t = T0 + np.arange(0, 10_000_000_001, 100_000_000, dtype=np.int64)
    s = 10.0 * (t - T0) / 1e9
    pose = INDEX.pose_at("e_link", 0.0, INDEX.lane("e_link_1").centre_offset_m)
    x0 = pose.x_m
    heading = INDEX.pose_at("e_link", 5.0).heading_rad
    x = x0 + s * math.cos(heading)
    y = pose.y_m + s * math.sin(heading)
    n = len(t)
    cols = {"t_ns": t, "front_x_m": x, "front_y_m": y, "section_id": np.full(n, "e_link"),
            "lane_id": np.full(n, "e_link_1"), "s_m": s, "heading_rad": np.full(n, heading)}
    return TruthTrack.from_columns("car", cols, INDEX)


# --- the scenario --------------------------------------------------------------------------------------------------


def test_demo_scenario_rejects_bad_options_by_name() -> None:
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['lanes'\]"):
        demo_scenario(INDEX, 0, lanes=3)
    with pytest.raises(ValueError, match="spread_s must be in"):
        demo_scenario(INDEX, 0, spread_s=0.5)
    scen = demo_scenario(INDEX, 0)
    assert tuple(v.vehicle_id for v in scen.vehicles) == DEMO_VEHICLES
    assert {v.route.legs[0].entry_lane_id for v in scen.vehicles if v.vehicle_id in ("s0", "s1")} == {
        "e_west_0", "e_west_1"}


def test_align_side_by_side_puts_s2_beside_s1_at_the_e_drop_row() -> None:
    scen = demo_scenario(INDEX, 0, s2_depart_s=15.0)
    aligned = align_side_by_side(INDEX, scen, {"cvis_sim_car": EcuModel(find_profile("cvis_sim_car"))}, lag_s=0.05)
    s2 = next(v for v in aligned.vehicles if v.vehicle_id == "s2")
    assert s2.depart_s != 15.0 and aligned.options["s2_depart_s"] == s2.depart_s
    assert [v.vehicle_id for v in aligned.vehicles] == list(DEMO_VEHICLES)  # the others untouched, in order


# --- scoring -------------------------------------------------------------------------------------------------------


def test_position_errors_are_in_the_true_lane_frame() -> None:
    track = _track()
    h = float(track.heading_rad[0])
    tx, ty = float(track.x_m[20]), float(track.y_m[20])  # t = 2 s
    ahead_left = _report(2.0, tx + 1.0 * math.cos(h) - 0.5 * math.sin(h), ty + 1.0 * math.sin(h) + 0.5 * math.cos(h))
    wrong_lane = _report(2.0, tx, ty, lane="e_link_2")
    acquiring = _report(2.0, tx, ty, lane=None, status=PositionStatus.ACQUIRING).model_copy(
        update={"x_m": None, "y_m": None})
    late = _report(20.0, tx, ty)  # after the truth ends
    errs = position_errors([ahead_left, wrong_lane, acquiring, late], track, OFFSET)
    assert len(errs) == 2
    assert errs[0].along_m == pytest.approx(1.0, abs=1e-6) and errs[0].across_m == pytest.approx(0.5, abs=1e-6)
    assert errs[0].lane_ok is True and errs[1].lane_ok is False
    assert errs[1].along_m == pytest.approx(0.0, abs=1e-6)


def test_association_scores_correct_wrong_missed_and_unknown() -> None:
    acts = [Actuation("lp_e_link_1", T0 + 5_000_000_000, ("a",)), Actuation("lp_e_link_2", T0 + 5_100_000_000, ("b",)),
            Actuation("lp_e_drop_1", T0 + 30_000_000_000, ("a",)), Actuation("lp_e_drop_2", T0 + 60_000_000_000,
                                                                            ("b",))]
    reports = [_report(6.0, 0.0, 0.0, vid="a", prov=("lp_e_link_1", T0 + OFFSET + 5_000_000_000)),
               _report(6.1, 0.0, 0.0, vid="a", prov=("lp_e_link_1", T0 + OFFSET + 5_000_000_000)),
               _report(6.0, 0.0, 0.0, vid="b", prov=("lp_e_link_1", T0 + OFFSET + 5_000_000_000)),
               _report(9.0, 0.0, 0.0, vid="b", prov=("lp_e_link_2", T0 + OFFSET + 9_000_000_000))]
    accepted = accepted_crossings(reports)
    assert accepted["a"] == [AcceptedCrossing("rsu_I1", "lp_e_link_1", T0 + OFFSET + 5_000_000_000)]
    score = score_association(["a", "b"], accepted, acts, OFFSET, t0_ns=T0, decided_before_ns=T0 + 40_000_000_000)
    assert score["a"].own == 2 and [c[0] for c in score["a"].correct] == ["lp_e_link_1"]
    assert score["a"].missed == (("lp_e_drop_1", 30.0),)
    assert score["b"].wrong == (("lp_e_link_1", 5.0, ("a",)),)
    assert score["b"].unknown == (("lp_e_link_2", 9.0),)  # 4 s from the actuation: not it
    assert score["b"].own == 1 and score["b"].missed == (("lp_e_link_2", 5.1),)  # the 60 s one: not yet decided


def test_counts_sum_over_restarts_and_name_the_silent() -> None:
    def hb(role: str, vid: str, **counters: int) -> Heartbeat:
        return Heartbeat(sender_id=vid, seq=0, sent_at_ns=1, role=role, uptime_s=1.0, counters=counters)

    counts = calibration_counts(
        {"rsu_I1": hb("rsu", "rsu_I1", messages_sent=3), "obu_a": hb("obu", "a", calibrations_accepted=2),
         "obu_b": None},
        {"rsu_I1": [hb("rsu", "rsu_I1", messages_sent=4, actuations_seen=4)]})
    assert counts.rsu["rsu_I1"]["messages_sent"] == 7 and counts.rsu["rsu_I1"]["actuations_seen"] == 4
    assert counts.sent == 7 and counts.obu["a"]["calibrations_accepted"] == 2
    assert counts.unanswered == ("obu_b",)
    lat = latency_stats([1_000_000, 2_000_000, 3_000_000])
    assert lat.n == 3 and lat.p50_ms == pytest.approx(2.0) and lat.max_ms == pytest.approx(3.0)
    assert math.isnan(latency_stats([]).p50_ms)


def test_summary_tables_show_the_numbers() -> None:
    track = _track()
    reps = [(0, _report(t, float(track.x_m[k]), float(track.y_m[k]) + 0.3, vid="car",
                        prov=("lp_e_link_1", T0 + OFFSET + 500_000_000)))
            for k, t in ((10, 1.0), (20, 2.0))]
    score = score_run(reports=reps, calibrations=[], truth={"car": track},
                      actuations=[Actuation("lp_e_link_1", T0 + 500_000_000, ("car",))], offset_ns=OFFSET, t0_ns=T0,
                      final_status={"obu_car": None}, retired_status={})
    console = Console(record=True, width=200)
    console.print(accuracy_table(score.accuracy))
    console.print(association_table(score))
    console.print(counts_text(score))
    text = console.export_text()
    assert "0.30" in text and "100.0 % of 2" in text  # across 0.3 m, both in the right lane
    assert "1 correct, 0 wrong, 0 missed" in text and "no status from: obu_car" in text


# --- the sim run files ---------------------------------------------------------------------------------------------


def test_start_hints_and_actuations_come_from_the_run_files(tmp_path: Path) -> None:
    (tmp_path / "crossings.jsonl").write_text(
        json.dumps({"loop_id": "lp_e_link_2", "vehicle_id": "a", "entry_t_ns": 1, "exit_t_ns": 2}) + "\n"
        + json.dumps({"loop_id": "lp_e_drop_2", "vehicle_id": "a", "entry_t_ns": 3, "exit_t_ns": 4}) + "\n")
    hints = start_hints(tmp_path, INDEX)
    assert hints["a"].section_id == "e_link" and hints["a"].lane_id == "e_link_2"
    (tmp_path / "actuation_truth.jsonl").write_text(json.dumps({
        "loop_id": "lp_e_link_2", "vehicle_id": "a", "vehicle_ids": ["a"], "reported_on_time_ns": 5}) + "\nnot json\n")
    with pytest.raises(SystemRunError, match=r"actuation_truth.jsonl:2: not JSON"):
        load_actuations(tmp_path)


# --- processes and the collector on a real router ------------------------------------------------------------------


def test_a_daemon_that_fails_to_start_shows_its_log(tmp_path: Path) -> None:
    proc = DaemonProcess("rsu_x", ["rsu", "run", "--rsu-id", "no_such_rsu", "--connect", "tcp/127.0.0.1:9"],
                         tmp_path / "rsu_x.log", "rsu no_such_rsu running")
    proc.spawn()
    with pytest.raises(SystemRunError, match=r"(?s)rsu_x exited with code 2 before it was ready.*no_such_rsu"):
        wait_ready([proc], timeout_s=20.0)
    assert proc.stop().returncode == 2


def test_collector_records_reports_counts_bad_payloads_and_gives_up_on_silent_daemons() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with router_process(endpoint), Collector(endpoint) as col:
        conf = zenoh_config(ZenohSettings(mode="client", connect=[endpoint]))
        with zenoh.open(conf) as session:
            report = _report(1.0, 1.0, 2.0, vid="car")
            good = declare_publisher(session, keys.position_key_for(report), keys.POSITION_QOS)
            bad = declare_publisher(session, keys.calibration_key("e_link", "lp_e_link_1"), keys.CALIBRATION_QOS)
            time.sleep(0.5)
            good.put(encode(report))
            bad.put(b"{not a calibration")
            deadline = time.monotonic() + 5.0
            while (len(col.reports) < 1 or col.bad < 1) and time.monotonic() < deadline:
                col.drain()
                time.sleep(0.02)
        t0 = time.monotonic()
        assert col.query_status("obu", "nobody", timeout_s=1.0) is None
        assert time.monotonic() - t0 < 2.5
    assert [r.report for r in col.reports] == [report] and col.latest["car"] == report
    assert col.bad == 1 and "cvis/v1/calibration/e_link/lp_e_link_1" in col.last_bad


def test_collector_samples_each_vehicles_newest_report_lag_for_the_progress_line() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    arrival_ns = T0 + OFFSET + 5_000_000_000  # every report "arrives" at sim 5 s
    with router_process(endpoint), Collector(endpoint, clock_ns=lambda: arrival_ns) as col:
        with zenoh.open(zenoh_config(ZenohSettings(mode="client", connect=[endpoint]))) as session:
            sent = [_report(4.0, 1.0, 2.0), _report(4.5, 1.0, 2.0), _report(4.9, 1.0, 2.0, vid="van")]
            pubs = {r.vehicle_id: declare_publisher(session, keys.position_key_for(r), keys.POSITION_QOS)
                    for r in sent}
            time.sleep(0.5)
            for k, r in enumerate(sent):
                pubs[r.vehicle_id].put(encode(r))
                deadline = time.monotonic() + 5.0
                while col.report_count < k + 1 and time.monotonic() < deadline:
                    col.drain()
                    time.sleep(0.02)
                assert r.vehicle_id in col.latest  # read in between, as `cvis demo` reads it
        # the newest of each vehicle since the last call, however often `latest` was read: car's at 4.5 s (0.5 s
        # before the arrival), van's at 4.9 s; no more kept than one per vehicle
        assert sorted(col.take_fresh_lags_ns()) == [100_000_000, 500_000_000]
        assert col.take_fresh_lags_ns() == []  # nothing new since
    assert col.report_count == 3


@pytest.mark.parametrize("make", ["proc", "file"])
def test_demo_checks_its_output_directory_before_any_stage(tmp_path: Path, make: str) -> None:
    """`cvis demo --out DIR` names `--out` when DIR cannot be made, and before stage 1 (it used to fail with a bare
    `[Errno 2] ...` once the router exchange had run)."""
    if make == "proc" and not Path("/proc/self").is_dir():
        pytest.skip("needs Linux /proc")
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    out = Path("/proc/x") if make == "proc" else a_file / "run"
    proc = subprocess.run([sys.executable, "-m", "cvis", "demo", "--out", str(out)], capture_output=True, text=True,
                          timeout=60, check=False)
    assert proc.returncode == 2
    assert proc.stderr.startswith(f"error: --out {out}: "), proc.stderr
    assert "Road database" not in proc.stdout and "Zenoh router" not in proc.stdout
