"""``python -m obu replay`` (mounted as ``cvis obu replay``) on a candump log and a calibration file made here.

The CAN log holds the cvis_sim_car frames (cantools-encoded with its DBC, Toyota checksums and counters) of a car
driving east at 12 m/s in lane 1 of Main Rd; the calibration file its own crossings, another vehicle's, and bad
lines.
"""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import can
import pytest

from obu.can.checksum import apply_checksum
from obu.profile import builtin_profile_path, load_dbc, load_profile
from protocol.codec import decode_position_report, encode
from protocol.detector import LoopActuation
from protocol.position import PositionStatus
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration

REPO = Path(__file__).resolve().parents[2]
INDEX = RoadIndex.build(load_road_db(default_db_path()))
PROFILE = load_profile(builtin_profile_path("cvis_sim_car"))
T0_S = 1_700_000_000.0
SPEED_MPS = 12.0
X0_M = -40.0  # front bumper at T0
DURATION_S = 12.0


def true_x(t_ns: int) -> float:
    return X0_M + SPEED_MPS * (t_ns * 1e-9 - T0_S)


def _write_can_log(path: Path) -> int:
    db = load_dbc(PROFILE)
    msgs = {name: db.get_message_by_name(name) for name in ("WHEEL_SPEEDS", "STEERING", "YAW_RATE", "VEHICLE_SPEED")}
    kmh = SPEED_MPS * 3.6
    n = 0
    with can.Logger(str(path)) as log:
        for i in range(round(DURATION_S * 50)):
            t = T0_S + 0.02 * i
            frames = [
                ("STEERING", t, {"STEER_ANGLE": 0.0, "STEER_RATE": 0, "STEER_FAULT": 0, "COUNTER": i % 16,
                                 "CHECKSUM": 0}),
                ("YAW_RATE", t + 0.0002, {"YAW_RATE": 0.0, "YAW_RATE_FAULT": 0, "COUNTER": i % 16, "CHECKSUM": 0}),
                ("WHEEL_SPEEDS", t + 0.0005, {f"WHEEL_SPEED_{w}": kmh for w in ("FL", "FR", "RL", "RR")}),
            ]
            if i % 2 == 0:
                frames.append(("VEHICLE_SPEED", t + 0.0007, {"VEHICLE_SPEED": kmh, "COUNTER": (i // 2) % 16,
                                                             "CHECKSUM": 0}))
            for name, ts, values in frames:
                m = msgs[name]
                data = m.encode(values)
                kind = PROFILE.messages[name].checksum
                data = apply_checksum(kind, m.frame_id, data)
                log.on_message_received(can.Message(timestamp=ts, arbitration_id=m.frame_id, data=data,
                                                    is_extended_id=False))
                n += 1
    return n


def _crossing_ns(x_m: float) -> int:
    return round((T0_S + (x_m - X0_M) / SPEED_MPS + 0.005) * 1e9)


def _calibration_line(loop_id: str, on_ns: int, seq: int) -> str:
    loop = INDEX.loop(loop_id)
    act = LoopActuation(sender_id="det", seq=seq, sent_at_ns=on_ns, rsu_id=loop.rsu_id, loop_id=loop_id,
                        on_time_ns=on_ns)
    return encode(build_calibration(INDEX, act, sender_id=loop.rsu_id, seq=seq, sent_at_ns=on_ns + 5_000_000)).decode()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("obu_replay")
    can_log = d / "drive.log"
    assert _write_can_log(can_log) > 1500
    own = _calibration_line("lp_e_link_1", _crossing_ns(25.0), 0)
    behind = _calibration_line("lp_e_link_1", _crossing_ns(25.0) + 2_500_000_000, 1)  # outside the acquiring window
    lines = [
        own,
        "{not json",
        json.dumps({**json.loads(own), "zone": {"start_s_m": -1.0, "length_m": 2.0}}),
        "",
        behind,
    ]
    cal = d / "cal.jsonl"
    cal.write_text("\n".join(lines) + "\n")
    return {"dir": d, "can": can_log, "cal": cal}


def _obu(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "obu", *args], capture_output=True, text=True, cwd=REPO, timeout=120)


def test_replay_writes_lane_level_positions_and_reports_bad_lines(inputs: dict[str, Path]) -> None:
    out = inputs["dir"] / "positions.jsonl"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--road-db",
                str(default_db_path()), "--calibrations", str(inputs["cal"]), "--out", str(out), "--vehicle-id", "car7",
                "--start-section", "e_link")
    assert proc.returncode == 0, proc.stderr
    assert f"{inputs['cal']}:2: " in proc.stderr and f"{inputs['cal']}:3: " in proc.stderr
    assert "zone.start_s_m" in proc.stderr
    assert "600 samples, 2 calibrations read (2 bad lines), 1 accepted, 1 rejected" in proc.stderr
    reports = [decode_position_report(line.encode()) for line in out.read_text().splitlines()]
    assert len(reports) == 119  # 10 Hz ticks from the first sample (T0 + 0.5 ms) to the last (T0 + 11.98 s)
    assert all(b.t_ns - a.t_ns == 100_000_000 for a, b in itertools.pairwise(reports))
    assert all(r.t_ns % 100_000_000 == 0 and r.sender_id == "car7" for r in reports)
    assert [r.seq for r in reports] == list(range(len(reports)))
    assert reports[0].status is PositionStatus.ACQUIRING
    # acquiring waits 2 s (the acquiring window) for rival crossings before it accepts the first one
    tracked = [r for r in reports if r.t_ns > _crossing_ns(25.0) + 2_100_000_000]
    assert len(tracked) > 30
    for r in tracked:
        assert (r.section_id, r.lane_id) == ("e_link", "e_link_1")
        assert r.x_m == pytest.approx(true_x(r.t_ns), abs=0.3)
        assert r.y_m == pytest.approx(-5.25, abs=0.3)
        assert r.provenance is not None and r.provenance.loop_id == "lp_e_link_1"
    assert tracked[0].status is PositionStatus.TRACKING


def test_without_a_start_a_file_of_several_vehicles_crossings_is_refused(inputs: dict[str, Path]) -> None:
    """``first`` (the default without a start) would take whichever lone crossing comes first: the file holds one
    loop actuated twice 2.5 s apart, which no single car does, so the replay asks for a start instead."""
    out = inputs["dir"] / "refused.jsonl"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--calibrations",
                str(inputs["cal"]), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert "error: " in proc.stderr and "lp_e_link_1 was actuated twice 2.50 s apart" in proc.stderr
    assert "--start-section" in proc.stderr and "--start-pose" in proc.stderr and "--acquire first" in proc.stderr
    assert not out.exists()


def test_replay_paper_method_and_no_calibrations(inputs: dict[str, Path]) -> None:
    out = inputs["dir"] / "paper.jsonl"
    proc = _obu("replay", "--profile", str(builtin_profile_path("cvis_sim_car")), "--can", str(inputs["can"]),
                "--calibrations", str(inputs["cal"]), "--out", str(out), "--method", "paper", "--rate-hz", "5",
                "--acquire", "first")
    assert proc.returncode == 0, proc.stderr
    assert "warning: --acquire first: " in proc.stderr and "holds crossings of more than one vehicle" in proc.stderr
    assert "replay (paper)" in proc.stderr and "1 accepted" in proc.stderr
    reports = [decode_position_report(line.encode()) for line in out.read_text().splitlines()]
    assert all(b.t_ns - a.t_ns == 200_000_000 for a, b in itertools.pairwise(reports))
    assert reports[-1].lane_id == "e_link_1"
    out2 = inputs["dir"] / "none.jsonl"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--out", str(out2))
    assert proc.returncode == 0, proc.stderr
    reports = [decode_position_report(line.encode()) for line in out2.read_text().splitlines()]
    assert reports and all(r.status is PositionStatus.ACQUIRING for r in reports)
    assert reports[-1].speed_mps == pytest.approx(SPEED_MPS, abs=0.01)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--profile", "no_such_car"], "no_such_car"),
        (["--can", "missing.log"], "missing.log: no such file"),
        (["--calibrations", "missing.jsonl"], "missing.jsonl: no such file"),
        (["--start-section", "nowhere"], "--start-section: unknown section 'nowhere'"),
        (["--vehicle-id", "a/b"], "--vehicle-id"),
    ],
)
def test_replay_errors_exit_2(inputs: dict[str, Path], args: list[str], message: str) -> None:
    base = {"--profile": "cvis_sim_car", "--can": str(inputs["can"]), "--out": str(inputs["dir"] / "err.jsonl")}
    for key, value in zip(args[::2], args[1::2], strict=True):
        base[key] = value
    proc = _obu("replay", *[x for kv in base.items() for x in kv])
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and message in proc.stderr


def test_replay_of_a_simulated_drive_through_the_rsu_replay(tmp_path: Path) -> None:
    """sim (dynamic model, exact sensors) -> its actuations -> ``rsu replay`` -> ``obu replay``, against its truth."""
    np = pytest.importorskip("numpy")
    if not (REPO / "sim" / "cli.py").exists():
        pytest.skip("the simulator is not there")
    sim = subprocess.run([sys.executable, "-m", "sim", "run", "--scenario", "corridor", "--seed", "3", "--sensors",
                          "exact", "--out", str(tmp_path / "sim"), "-q"], capture_output=True, text=True, cwd=REPO,
                         timeout=300)
    assert sim.returncode == 0, sim.stderr
    rsu = subprocess.run([sys.executable, "-m", "rsu", "replay", "--actuations",
                          str(tmp_path / "sim" / "actuations.jsonl"), "--out", str(tmp_path / "cal.jsonl")],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert rsu.returncode == 0, rsu.stderr
    crossings = [json.loads(line) for line in (tmp_path / "sim" / "crossings.jsonl").read_text().splitlines()]
    assert len(crossings) >= 2
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(tmp_path / "sim" / "can" / "car0.log"),
                "--calibrations", str(tmp_path / "cal.jsonl"), "--out", str(tmp_path / "pos.jsonl"))
    assert proc.returncode == 0, proc.stderr
    assert f"{len(crossings)} accepted" in proc.stderr
    truth = np.load(tmp_path / "sim" / "truth" / "car0.npz")
    reports = [decode_position_report(line.encode()) for line in (tmp_path / "pos.jsonl").read_text().splitlines()]
    first_on = min(c["entry_t_ns"] for c in crossings)
    # shortly after the first loop (acquired once its 2 s acquiring window has passed): lane-level, right lane
    soon = [r for r in reports if first_on + 2_100_000_000 < r.t_ns < first_on + 4_000_000_000]
    assert soon
    for r in soon:
        i = int(np.searchsorted(truth["t_ns"], r.t_ns))
        fx = float(np.interp(r.t_ns, truth["t_ns"], truth["front_x_m"]))
        fy = float(np.interp(r.t_ns, truth["t_ns"], truth["front_y_m"]))
        assert r.x_m is not None and r.y_m is not None
        assert math.hypot(r.x_m - fx, r.y_m - fy) < 0.5
        assert r.lane_id == str(truth["lane_id"][i])


def test_replay_of_a_file_python_can_cannot_read_names_it(inputs: dict[str, Path]) -> None:
    not_a_log = inputs["dir"] / "frames.txt"
    not_a_log.write_text("hello\n", encoding="utf-8")
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(not_a_log), "--out", str(inputs["dir"] / "x.jsonl"))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"error: CAN log {not_a_log}: .txt is not a log format python-can reads")
    assert ".blf" in proc.stderr and "Traceback" not in proc.stderr


def test_replay_skips_bad_can_lines_names_each_and_says_how_many(inputs: dict[str, Path]) -> None:
    lines = inputs["can"].read_bytes().splitlines(keepends=True)
    spoiled = inputs["dir"] / "spoiled.log"
    spoiled.write_bytes(b"".join(lines[:500]) + b"this is garbage\n" + b"(1700000005.0) can0 0B4#\xff\xfe\n"
                        + b"".join(lines[500:]))
    out = inputs["dir"] / "spoiled.jsonl"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(spoiled), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert f"warning: CAN log {spoiled}:501: not a candump frame: 'this is garbage'" in proc.stderr, proc.stderr
    assert f"warning: CAN log {spoiled}:502: not a candump frame" in proc.stderr
    assert "600 samples" in proc.stderr  # every frame after them was read
    assert f"CAN log {spoiled}: 2 bad lines skipped" in proc.stderr
    assert len(out.read_text().splitlines()) == 119 and "Traceback" not in proc.stderr


def test_replay_of_a_broken_empty_or_useless_log_is_an_error_and_writes_nothing(inputs: dict[str, Path]) -> None:
    d = inputs["dir"]
    frames = inputs["can"].read_text().splitlines()
    cases = {
        "garbage.blf": (b"\x00garbage that is no BLF", "cannot read (after 0 frames): struct.error: "),
        "empty.log": (b"", "no CAN frames"),
        "blank.log": (b"\n\n", "no CAN frames"),
        "only_garbage.log": (b"hello\nworld\n", "no CAN frames (2 bad lines skipped)"),
        "others.log": (b"(1700000000.000000) can0 7FF#00\n(1700000000.010000) can0 7FE#00\n",
                       "none of its 2 frames gave a motion sample of profile cvis_sim_car"),
        "steering_only.log": ("\n".join(f for f in frames if " 110#" in f).encode() + b"\n",
                              "none of its 600 frames gave a motion sample of profile cvis_sim_car (it reads the IDs "
                              "0x100, 0x110, 0x120, 0x130; 600 decoded)"),
    }
    for name, (content, message) in cases.items():
        log = d / name
        log.write_bytes(content)
        out = d / f"{name}.jsonl"
        proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(log), "--out", str(out))
        assert proc.returncode == 2, (name, proc.stderr)
        assert proc.stderr.startswith(f"error: CAN log {log}"), (name, proc.stderr)
        assert message in proc.stderr, (name, proc.stderr)
        assert "Traceback" not in proc.stderr, (name, proc.stderr)
        assert not out.exists(), name  # no partial output
        assert not [p for p in d.iterdir() if p.name.startswith(f".{out.name}")], name  # no temporary left
    # an older output is left as it was
    old = d / "old.jsonl"
    old.write_text("old\n")
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(d / "empty.log"), "--out", str(old))
    assert proc.returncode == 2 and old.read_text() == "old\n"


def test_replay_acquire_pose_gates_the_first_crossing_on_the_start_pose(inputs: dict[str, Path]) -> None:
    """``--start-pose`` (as ``obu run``'s) is the pose at the first sample: the first crossing is then gated on it."""
    base = ["replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--calibrations", str(inputs["cal"]),
            "--acquire", "pose"]
    out = inputs["dir"] / "pose.jsonl"
    proc = _obu(*base, "--out", str(out), "--start-pose", f"{X0_M},-5.25,0")  # where the car is at T0
    assert proc.returncode == 0, proc.stderr
    assert "2 calibrations read (2 bad lines), 1 accepted, 1 rejected" in proc.stderr, proc.stderr
    assert "accepted.in_gate 1" in proc.stderr, proc.stderr  # gated on the pose (not accepted.first_crossing)
    reports = [decode_position_report(line.encode()) for line in out.read_text().splitlines()]
    tracked = [r for r in reports if r.status is PositionStatus.TRACKING]
    assert tracked
    for r in tracked:
        assert (r.section_id, r.lane_id) == ("e_link", "e_link_1")
        assert r.x_m == pytest.approx(true_x(r.t_ns), abs=0.3)
    # a pose 100 m off: the crossing is outside its gate
    proc = _obu(*base, "--out", str(inputs["dir"] / "pose_off.jsonl"), "--start-pose", f"{X0_M + 100},-5.25,0")
    assert proc.returncode == 0, proc.stderr
    assert "0 accepted, 2 rejected" in proc.stderr and "rejected.outside_gate 2" in proc.stderr, proc.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "error: --acquire pose needs --start-pose X,Y,HEADING_DEG"),
        (["--start-pose", "1,2"], "error: --start-pose '1,2': expected X,Y,HEADING_DEG"),
        (["--start-pose", "1e9,0,0"], "error: --start-pose '1e9,0,0': x_m: "),
        (["--start-pose", "1,2,0", "--method", "paper"], "error: --acquire pose needs --method ours"),
    ],
)
def test_replay_acquire_pose_without_a_usable_start_pose_is_an_error(inputs: dict[str, Path], args: list[str],
                                                                     message: str) -> None:
    out = inputs["dir"] / "no_pose.jsonl"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--calibrations",
                str(inputs["cal"]), "--out", str(out), "--acquire", "pose", *args)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(message), proc.stderr
    assert not out.exists()


def test_replay_of_a_calibration_file_without_a_message_is_an_error(inputs: dict[str, Path]) -> None:
    """A CAN log given as --calibrations: an error naming it and its first bad line, not one warning per line."""
    out = inputs["dir"] / "cal_is_can.jsonl"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--calibrations",
                str(inputs["can"]), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    n = len(inputs["can"].read_text().splitlines())
    assert proc.stderr == (f"error: {inputs['can']}: no line is a calibration message ({n} bad lines; the first, "
                           "line 1: CalibrationMessage: not valid JSON: expected value at line 1 column 1)\n")
    assert not out.exists()


def test_replay_names_the_first_bad_calibration_lines_and_counts_the_rest(inputs: dict[str, Path]) -> None:
    mostly_bad = inputs["dir"] / "mostly_bad.jsonl"
    own = inputs["cal"].read_text().splitlines()[0]
    mostly_bad.write_text("\n".join([*(f"garbage {i}" for i in range(50)), own]) + "\n")
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--calibrations",
                str(mostly_bad), "--out", str(inputs["dir"] / "mostly_bad_out.jsonl"))
    assert proc.returncode == 0, proc.stderr
    named = [line.removeprefix(f"{mostly_bad}:") for line in proc.stderr.splitlines()
             if line.startswith(f"{mostly_bad}:") and line[len(f"{mostly_bad}:")].isdigit()]
    assert [line.split(":")[0] for line in named] == [str(i) for i in range(1, 21)]
    assert f"{mostly_bad}: 30 more bad lines skipped" in proc.stderr
    assert "1 calibrations read (50 bad lines), 1 accepted" in proc.stderr  # the good line after them is used


def test_replay_checks_out_before_the_run_and_names_it(inputs: dict[str, Path]) -> None:
    a_file = inputs["dir"] / "a_file"
    a_file.write_text("")
    out = a_file / "x.jsonl"  # its parent is a regular file: cannot be made
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == f"error: --out {out}: {a_file} is not a directory\n"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--out", str(inputs["dir"]))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"error: --out {inputs['dir']}: is a directory")
    # missing directories are made, as for the other commands' outputs
    nested = inputs["dir"] / "new" / "d" / "x.jsonl"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(inputs["can"]), "--out", str(nested))
    assert proc.returncode == 0, proc.stderr
    assert len(nested.read_text().splitlines()) == 119
