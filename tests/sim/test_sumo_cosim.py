"""SUMO co-simulation (sim.sumo_cosim): the shipped example run through real SUMO into a sim run directory, checked
against SUMO's own outputs, decoded by the OBU's CAN decoder and replayed through the OBU core."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cvis.scoring import TruthTrack, accepted_crossings, position_errors
from cvis.sim_run import SimRun, load_actuations, start_hints
from obu.association import AcquireMode, AssociationConfig
from obu.can.decoder import FrameDecoder
from obu.can.source import iter_log_samples
from obu.profile import find_profile
from obu.replay import run_replay
from obu.tracker import Tracker, TrackerConfig
from protocol.codec import decode_loop_actuation
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.detector_files import read_actuations_jsonl
from rsu.replay import build_messages
from sim.detectors import DetectorConfig
from sim.output import load_truth_npz
from sim.sumo_cosim import SumoCosimError, SumoRun, build_example, write_sumo_run
from sim.sumo_cosim_sumo import collect_detectors, read_config, sumo_binary
from sim.sumo_cosim_traces import Trace, read_fcd
from sim.truth import COLUMNS

pytestmark = pytest.mark.sumo

CVIS = str(Path(sys.executable).with_name("cvis"))
DURATION_S = 60.0


def _need_sumo() -> None:
    try:
        sumo_binary("sumo")
        sumo_binary("netconvert")
    except SumoCosimError as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    _need_sumo()
    return build_example(tmp_path_factory.mktemp("sumo_example"))


@pytest.fixture(scope="module")
def run(example: Path, tmp_path_factory: pytest.TempPathFactory) -> SumoRun:
    return write_sumo_run(example, tmp_path_factory.mktemp("cosim") / "run", duration_s=DURATION_S, seed=3)


@pytest.fixture(scope="module")
def index(run: SumoRun) -> RoadIndex:
    return RoadIndex.build(load_road_db(run.road_db))


def _jsonl(path: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def _crossing_time_s(trace: Trace, lane: str, pos_m: float) -> float | None:
    """When SUMO's front bumper passed ``pos_m`` on ``lane`` (linear within the step, as SUMO moves it)."""
    for k in range(len(trace) - 1):
        if trace.lane[k] == lane == trace.lane[k + 1] and trace.pos_m[k] < pos_m <= trace.pos_m[k + 1]:
            f = (pos_m - trace.pos_m[k]) / (trace.pos_m[k + 1] - trace.pos_m[k])
            return float(trace.t_s[k] + f * (trace.t_s[k + 1] - trace.t_s[k]))
    return None


def test_the_example_network_imports_and_validates(example: Path, tmp_path: Path) -> None:
    out = tmp_path / "corridor.db.json"
    res = subprocess.run([CVIS, "roaddb", "import-sumo", str(example.with_name("corridor.net.xml")), "--loops",
                          str(example.with_name("corridor.det.add.xml")), "-o", str(out)],
                         capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.strip() == (f"wrote {out}: 14 sections, 20 lanes, 2 intersections, 28 connections, 12 loops, "
                                  "2 RSUs")


def test_the_run_directory_is_complete_and_consistent(run: SumoRun, index: RoadIndex) -> None:
    root = run.run_dir
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    assert summary == run.summary and summary["road_db_problems"] == [] and run.problems == ()
    sim_run = SimRun.load(root)
    assert set(sim_run.vehicle_ids) == set(run.vehicle_ids) and len(run.vehicle_ids) >= 15
    assert sim_run.duration_s == pytest.approx(DURATION_S, abs=0.2)
    assert summary["sumo"]["equipped"] + summary["sumo"]["traffic"] == summary["sumo"]["vehicles"]
    assert summary["sumo"]["loop_events_unknown"] == 0 and summary["sumo"]["teleported"] == 0
    for v in summary["vehicles"]:
        vid = v["vehicle_id"]
        assert (root / "can" / f"{vid}.log").stat().st_size > 0
        cols = load_truth_npz(root / "truth" / f"{vid}.npz")
        assert set(cols) == set(COLUMNS)
        t = cols["t_ns"]
        assert np.all(np.diff(t) == 20_000_000)  # the 50 Hz grid
        start_ns = summary["t0_ns"] + round(v["obu_start_s"] * 1e9)
        assert 0 <= t[0] - start_ns < 20_000_000 and v["obu_start_s"] >= v["entered_s"]
        assert v["frames_sent"] > 150 * (t[-1] - t[0]) / 1e9  # ~175 frames/s (3 messages at 50 Hz, 1 at 25 Hz)
        on_lane = cols["lane_id"] != ""  # off the lanes: inside a junction (a left turn may wait there)
        assert np.mean(on_lane) > 0.3 and set(cols["section_id"][on_lane]) <= set(index.section_ids)
    # every equipped vehicle has a start hint, and its first crossing is after its OBU started
    hints = start_hints(root, index)
    assert set(hints) == set(run.vehicle_ids)
    starts = {v["vehicle_id"]: summary["t0_ns"] + round(v["obu_start_s"] * 1e9) for v in summary["vehicles"]}
    crossings = _jsonl(root / "crossings.jsonl")
    assert all(int(str(c["entry_t_ns"])) >= starts[str(c["vehicle_id"])] for c in crossings)
    # actuations: wire messages of the database's loops and RSUs, one truth record each
    acts = [decode_loop_actuation(line.encode()) for line in
            (root / "actuations.jsonl").read_text(encoding="utf-8").splitlines()]
    truth = _jsonl(root / "actuation_truth.jsonl")
    assert len(acts) == len(truth) == summary["actuations"] > 20
    for a, tr in zip(acts, truth, strict=True):
        assert index.loop(a.loop_id).rsu_id == a.rsu_id and tr["loop_id"] == a.loop_id
        assert tr["reported_on_time_ns"] == a.on_time_ns and tr["seq"] == a.seq
    assert [a.on_time_ns for a in acts] == sorted(a.on_time_ns for a in acts)
    for sender in {a.sender_id for a in acts}:
        assert [a.seq for a in acts if a.sender_id == sender] == list(range(sum(a.sender_id == sender for a in acts)))
    # traffic vehicles actuate loops too, and are named in the truth
    named = {v for a in load_actuations(root) for v in a.vehicle_ids}
    assert named >= set(run.vehicle_ids) and named - set(run.vehicle_ids)


def test_actuations_match_sumos_trajectories(run: SumoRun, example: Path) -> None:
    """Each equipped vehicle's crossing (SUMO's instant loop) is where its FCD trace passes the detector, within a
    step, and its actuation follows within the detector card's scan period and jitter."""
    fcd = read_fcd(run.run_dir / "sumo" / "fcd.xml")
    _, dets = collect_detectors(read_config(example), run.run_dir / "unused.xml")
    where = {d.get("id"): (d.get("lane"), float(d.get("pos", "0"))) for d in dets}
    summary = run.summary
    sumo_of = {v["vehicle_id"]: v["sumo_id"] for v in summary["vehicles"]}
    t0 = summary["t0_ns"]
    cards = DetectorConfig()
    actuations = load_actuations(run.run_dir)
    crossings = _jsonl(run.run_dir / "crossings.jsonl")
    assert len(crossings) >= len(run.vehicle_ids)
    for c in crossings:
        vid, loop_id, entry_ns = str(c["vehicle_id"]), str(c["loop_id"]), int(str(c["entry_t_ns"]))
        lane, pos = where[loop_id]
        t_fcd = _crossing_time_s(fcd.traces[sumo_of[vid]], str(lane), pos)
        assert t_fcd is not None, (vid, loop_id)
        assert abs((entry_ns - t0) / 1e9 - t_fcd) <= fcd.step_s
        own = [a for a in actuations if a.loop_id == loop_id and vid in a.vehicle_ids
               and -cards.jitter_ns <= a.on_time_ns - entry_ns <= cards.scan_period_ns + cards.jitter_ns]
        assert len(own) == 1, (vid, loop_id)


def test_the_truth_is_sumos_trajectory(run: SumoRun) -> None:
    fcd = read_fcd(run.run_dir / "sumo" / "fcd.xml")
    t0 = run.summary["t0_ns"]
    on_road: list[float] = []
    for v in run.summary["vehicles"]:
        cols = load_truth_npz(run.run_dir / "truth" / f"{v['vehicle_id']}.npz")
        tr = fcd.traces[v["sumo_id"]]
        rows = t0 + np.round(tr.t_s * 1e9).astype(np.int64)
        sel = (rows >= cols["t_ns"][0]) & (rows <= cols["t_ns"][-1])
        rel = (cols["t_ns"] - cols["t_ns"][0]).astype(np.float64)
        q = (rows[sel] - cols["t_ns"][0]).astype(np.float64)
        dev = np.hypot(np.interp(q, rel, cols["front_x_m"]) - tr.x_m[sel], np.interp(q, rel, cols["front_y_m"])
                       - tr.y_m[sel])
        normal = np.array([not ln.startswith(":") for ln in tr.lane])[sel]
        # up to ~1 m where SUMO slides a car sideways at walking pace (a lane change in a queue: no car can)
        assert dev.max() <= v["max_deviation_m"] + 1e-3 and v["max_deviation_m"] < 1.5
        on_road += dev[normal].tolist()
    assert float(np.percentile(on_road, 90)) < 0.01  # on the road (not in a junction): SUMO's path itself


def test_the_can_logs_decode_to_sumos_speed(run: SumoRun) -> None:
    """The OBU's decoder reads each CAN log cleanly, and the rear wheels' speed is SUMO's speed times the
    vehicle's drawn tyre-scale error, within the wheel-speed noise and resolution, wherever the car drives straight
    (in a turn the rear axle is slower than SUMO's front bumper)."""
    profile = find_profile("cvis_sim_car")
    fcd = read_fcd(run.run_dir / "sumo" / "fcd.xml")
    t0 = run.summary["t0_ns"]
    checked = 0
    for v in run.summary["vehicles"]:
        decoder = FrameDecoder(profile)
        samples = [s for s in iter_log_samples(profile, run.run_dir / "can" / f"{v['vehicle_id']}.log",
                                               decoder=decoder) if s.wheel_speed_rl_mps is not None]
        for bad in ("checksum_errors", "decode_errors", "wrong_length", "out_of_order", "out_of_range"):
            assert decoder.counters.get(bad, 0) == 0, (v["vehicle_id"], bad)
        t = np.array([s.t_ns for s in samples])
        speed = np.array([0.5 * (s.wheel_speed_rl_mps or 0.0) + 0.5 * (s.wheel_speed_rr_mps or 0.0) for s in samples])
        cols = load_truth_npz(run.run_dir / "truth" / f"{v['vehicle_id']}.npz")
        tr = fcd.traces[v["sumo_id"]]
        mid = t0 + np.round((tr.t_s - 0.5 * fcd.step_s) * 1e9).astype(np.int64)  # SUMO's speed is of the last step
        rel = (cols["t_ns"] - cols["t_ns"][0]).astype(np.float64)
        yaw = np.abs(np.interp((mid - cols["t_ns"][0]).astype(np.float64), rel, cols["yaw_rate_rps"]))
        straight = ((mid > t[0]) & (mid < t[-1]) & (tr.speed_mps > 3.0) & (yaw < 0.003)
                    & np.array([not ln.startswith(":") for ln in tr.lane]))
        if straight.sum() < 30:
            continue  # mostly standing or turning
        checked += 1
        can = np.interp((mid[straight] - t[0]).astype(np.float64), (t - t[0]).astype(np.float64), speed)
        scale = v["sensor_errors"]["speed_scale"]
        assert float(np.median(can / tr.speed_mps[straight])) == pytest.approx(scale, abs=0.002)
        assert np.abs(can - scale * tr.speed_mps[straight]).max() < 0.12
    assert checked >= 0.8 * len(run.vehicle_ids)


@pytest.mark.slow
def test_an_obu_replay_stays_lane_level_against_sumos_truth(run: SumoRun, index: RoadIndex) -> None:
    """Every equipped vehicle's CAN log and the RSUs' calibrations through the OBU core (``cvis obu replay``'s
    tracker, with the start hint): it accepts its own crossings only, and keeps to the true lane."""
    acts, problems = read_actuations_jsonl(run.run_dir / "actuations.jsonl")
    assert problems == []
    msgs = build_messages(index, acts)
    profile = find_profile("cvis_sim_car")
    actuations = load_actuations(run.run_dir)
    hints = start_hints(run.run_dir, index)
    lane_ok: list[bool] = []
    across: list[float] = []
    for vid in run.vehicle_ids:
        hint = hints[vid]
        config = TrackerConfig(association=AssociationConfig(acquire=AcquireMode.HINT, start_section_id=hint.section_id,
                                                             start_lane_id=hint.lane_id))
        tracker = Tracker(index, profile, vehicle_id=vid, config=config)
        samples = iter_log_samples(profile, run.run_dir / "can" / f"{vid}.log", decoder=FrameDecoder(profile))
        reports = list(run_replay(tracker, samples, msgs, rate_hz=10.0))
        for c in accepted_crossings(reports).get(vid, []):  # accepted crossings are its own
            own = [a for a in actuations if a.loop_id == c.loop_id and abs(a.on_time_ns - c.actuate_time_ns) < 1000]
            assert len(own) == 1 and vid in own[0].vehicle_ids, (vid, c)
        assert tracker.counters["calibrations_accepted"] >= 1, vid
        track = TruthTrack.from_columns(vid, load_truth_npz(run.run_dir / "truth" / f"{vid}.npz"), index)
        errors = [e for e in position_errors(reports, track, 0) if e.status == "tracking"]
        lane_ok += [bool(e.lane_ok) for e in errors if e.lane_ok is not None]
        across += [abs(e.across_m) for e in errors]
    assert len(lane_ok) > 1000
    assert float(np.mean(lane_ok)) >= 0.99
    assert float(np.percentile(across, 95)) < 0.5


def test_max_vehicles_leaves_the_rest_as_traffic(example: Path, tmp_path: Path) -> None:
    plain = example.with_name("plain.sumocfg")  # SUMO's instant lane changes: cvis asks for 3 s ones
    plain.write_text(example.read_text(encoding="utf-8").replace('<lanechange.duration value="3"/>', ""),
                     encoding="utf-8")
    run = write_sumo_run(plain, tmp_path / "run", duration_s=30.0, max_vehicles=3, sensors="perfect")
    command = run.summary["sumo"]["command"]
    assert command[command.index("--lanechange.duration") + 1] == "3"
    assert command[command.index("--end") + 1] == "30.000"
    assert len(run.vehicle_ids) == 3
    assert sorted(p.stem for p in (tmp_path / "run" / "can").glob("*.log")) == sorted(run.vehicle_ids)
    assert list(run.traffic.values()).count("over max_vehicles") >= 1
    assert {v["sensors"] for v in run.summary["vehicles"]} == {"perfect"}
    named = {v for a in load_actuations(tmp_path / "run") for v in a.vehicle_ids}
    assert named - set(run.vehicle_ids)  # the traffic still actuates the loops


# --- bad input ----------------------------------------------------------------------------------------------------


def test_a_missing_tool_says_what_to_install() -> None:
    with pytest.raises(SumoCosimError, match="eclipse-sumo"):
        sumo_binary("no-such-sumo-tool")


def test_bad_configs_are_named(example: Path, tmp_path: Path) -> None:
    with pytest.raises(SumoCosimError, match="no such SUMO configuration file"):
        write_sumo_run(tmp_path / "nope.sumocfg", tmp_path / "out")
    broken = tmp_path / "broken.sumocfg"
    broken.write_text("<configuration><input>", encoding="utf-8")
    with pytest.raises(SumoCosimError, match="not well-formed XML"):
        read_config(broken)
    no_net = tmp_path / "no_net.sumocfg"
    no_net.write_text("<configuration><input><route-files value='r.xml'/></input></configuration>", encoding="utf-8")
    with pytest.raises(SumoCosimError, match="no net-file"):
        read_config(no_net)
    text = example.read_text(encoding="utf-8")
    no_loops = example.with_name("no_loops.sumocfg")
    no_loops.write_text(text.replace('<additional-files value="corridor.det.add.xml"/>', ""), encoding="utf-8")
    with pytest.raises(SumoCosimError, match="no inductionLoop"):
        write_sumo_run(no_loops, tmp_path / "out")
    no_end = example.with_name("no_end.sumocfg")
    no_end.write_text(text.replace('<end value="90"/>', ""), encoding="utf-8")
    with pytest.raises(SumoCosimError, match="no <end> time"):
        write_sumo_run(no_end, tmp_path / "out")
    with pytest.raises(SumoCosimError, match="sensors: unknown preset"):
        write_sumo_run(example, tmp_path / "out", duration_s=10.0, sensors="noisy")


def test_a_failing_sumo_run_quotes_sumos_error(example: Path, tmp_path: Path) -> None:
    routes = example.with_name("bad.rou.xml")
    routes.write_text('<routes><route id="r" edges="WI1 NO_SUCH_EDGE"/>'
                      '<vehicle id="v" route="r" depart="0"/></routes>', encoding="utf-8")
    bad = example.with_name("bad_routes.sumocfg")
    bad.write_text(example.read_text(encoding="utf-8").replace("corridor.rou.xml", "bad.rou.xml"), encoding="utf-8")
    with pytest.raises(SumoCosimError, match=r"SUMO failed on .*bad_routes.sumocfg.*\n.*NO_SUCH_EDGE"):
        write_sumo_run(bad, tmp_path / "out", duration_s=10.0)
