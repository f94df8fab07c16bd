"""Output wiring: the `sim run` CLI files, CAN logs through python-can, frames on a virtual bus."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from cvis.cli import run as run_cli
from obu.can.decoder import FrameDecoder
from obu.can.source import read_log_samples
from obu.profile import VehicleProfile
from protocol.codec import decode_loop_actuation
from road_db.index import RoadIndex
from sim.cli import app
from sim.ecu import EcuModel
from sim.output import BusSink, load_truth_npz, run
from sim.scenarios import build_scenario
from sim.truth import COLUMNS
from sim.world import World

REPO = Path(__file__).resolve().parents[2]


def test_cli_run_writes_logs_actuations_and_truth(tmp_path: Path, profiles: dict[str, VehicleProfile],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    rc = run_cli(app, ["run", "--scenario", "side_by_side", "--seed", "1", "--out", str(tmp_path), "--duration",
                       "12", "--option", "vehicles=3"])
    assert rc == 0
    captured = capsys.readouterr()
    assert "sim " in captured.err and "3 vehicles" in captured.out
    acts = [decode_loop_actuation(line.encode()) for line in (tmp_path / "actuations.jsonl").read_text().splitlines()]
    truths = [json.loads(line) for line in (tmp_path / "actuation_truth.jsonl").read_text().splitlines()]
    assert len(acts) == len(truths) == 3
    assert {a.loop_id for a in acts} == {"lp_e_link_0", "lp_e_link_1", "lp_e_link_2"}
    assert [t["reported_on_time_ns"] for t in truths] == [a.on_time_ns for a in acts]
    for vid in ("car0", "car1", "car2"):
        samples = read_log_samples(profiles["cvis_sim_car"], tmp_path / "can" / f"{vid}.log")
        assert len(samples) > 400
        truth = load_truth_npz(tmp_path / "truth" / f"{vid}.npz")
        assert set(truth) == set(COLUMNS)
        assert truth["t_ns"].dtype == np.int64 and len(truth["t_ns"]) > 400
        assert (tmp_path / "truth" / f"{vid}.csv").read_text().startswith("t_ns,x_m,y_m")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["scenario"] == "side_by_side" and len(summary["vehicles"]) == 3


def test_cli_rejects_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run_cli(app, ["run", "--scenario", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown scenario 'nope'" in capsys.readouterr().err
    assert run_cli(app, ["run", "--scenario", "turn", "--out", str(tmp_path), "--sensors", "bad"]) == 2
    assert "--sensors 'bad'" in capsys.readouterr().err
    assert run_cli(app, ["run", "--scenario", "turn", "--out", str(tmp_path), "--option", "turn=up"]) == 2
    assert "turn must be 'left' or 'right'" in capsys.readouterr().err
    bad_option = ["--option", "lane_changes=abc"]
    assert run_cli(app, ["run", "--scenario", "corridor", "--out", str(tmp_path), *bad_option]) == 2
    assert "scenario 'corridor' with option(s) lane_changes='abc': invalid literal" in capsys.readouterr().err
    out = tmp_path / "never"
    assert run_cli(app, ["run", "--scenario", "corridor", "--out", str(out), "--duration", "inf", "-q"]) == 2
    assert "--duration inf: at most 86400 s" in capsys.readouterr().err and not out.exists()  # nothing half-written
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert run_cli(app, ["run", "--scenario", "corridor", "--out", str(a_file), "-q"]) == 2
    assert f"--out {a_file}: exists and is not a directory" in capsys.readouterr().err


def test_python_m_sim_help() -> None:
    proc = subprocess.run([sys.executable, "-m", "sim", "run", "--help"], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and "--scenario" in proc.stdout


def test_frames_on_a_virtual_bus_keep_the_sim_times(index: RoadIndex, ecu_models: dict[str, EcuModel],
                                                    profiles: dict[str, VehicleProfile]) -> None:
    channel = f"sim-test-{uuid.uuid4().hex[:8]}"
    scen = build_scenario("side_by_side", index, 0)
    world = World(index, ecu_models, None, scen.vehicles)
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        sink = BusSink({"car0": tx})
        stats = run(world, 3.0, [sink])
        assert sink.frames > 100 and stats.frames > sink.frames  # car1's frames have no bus here
        dec = FrameDecoder(profiles["cvis_sim_car"])
        received = []
        while (msg := rx.recv(timeout=0.0)) is not None:
            received.append(msg)
            dec.feed(msg.arbitration_id, bytes(msg.data), round(msg.timestamp * 1e9))
        assert len(received) == sink.frames
        assert dec.counters["samples"] > 40 and dec.counters["checksum_errors"] == 0
        assert abs(received[0].timestamp - world.config.t0_ns / 1e9) < 3.0
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc (a directory nothing can be made in)")
def test_cli_names_an_output_directory_that_cannot_be_made() -> None:
    """`--out /proc/x`: the error names the option, before any simulation (was a bare `[Errno 2] ...`)."""
    proc = subprocess.run([sys.executable, "-m", "cvis", "sim", "run", "--scenario", "corridor", "--out", "/proc/x",
                           "-q"], cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert proc.stderr == "error: --out /proc/x: cannot create the directory: No such file or directory\n"


@pytest.mark.parametrize(("argv", "message"), [
    (["cvis", "sim", "run", "--bogus"], "error: cvis sim run: No such option: --bogus\n"),  # no unrelated "--out"
    (["cvis", "sim", "run", "--scenari", "x"],
     "error: cvis sim run: No such option: --scenari (Possible options: --scenario)\n"),
    (["cvis", "sim", "run", "--scenario", "turn", "--out"], "error: cvis sim run: Option '--out' requires an "
                                                            "argument.\n"),
    (["cvis", "sim", "walk"], "error: cvis sim: No such command 'walk'.\n"),
    (["sim", "run", "--seed", "x"], "error: python -m sim run: Invalid value for '--seed': Input should be a valid "
                                    "integer, unable to parse string as an integer\n"),
])
def test_usage_errors_are_one_error_line_exit_2(argv: list[str], message: str) -> None:
    """Click's usage errors in the project's format: `error: <command>: <what>`, exit 2, for `cvis` and
    `python -m sim` alike."""
    proc = subprocess.run([sys.executable, "-m", *argv[:1], *argv[1:]], cwd=REPO, capture_output=True, text=True,
                          timeout=60, check=False)
    assert proc.returncode == 2
    assert proc.stderr == message
