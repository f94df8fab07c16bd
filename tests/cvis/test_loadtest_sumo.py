"""``cvis loadtest --sumo``: the load test on a SUMO co-simulation (the bundled example: SUMO's traffic, signals
and induction loops; CAN logs from SUMO's trajectories through the ECU emulation; truth from SUMO), as a real
subprocess with a router, the imported network's RSUs and OBU workers on loopback; and its CLI errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sim.sumo_cosim import SumoCosimError, build_example

REPO = Path(__file__).resolve().parents[2]


def _cli(*args: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cvis", "loadtest", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout_s, check=False)


@pytest.mark.sumo
@pytest.mark.slow
def test_a_sumo_load_test_loses_nothing_and_takes_only_own_crossings(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    proc = _cli("--sumo", "example", "--vehicles", "12", "--duration", "40", "--obus-per-worker", "6",
                "--out", str(out), "--work-dir", str(tmp_path / "work"))
    assert proc.returncode == 0, proc.stderr[-4000:]
    report = json.loads(out.read_text(encoding="utf-8"))
    cfg = report["config"]
    assert cfg["sumo_config"].endswith("corridor.sumocfg") and 1 <= cfg["obus"] <= 12, cfg
    assert (tmp_path / "work" / "run" / "road_db.json").is_file()
    cal = report["calibration"]
    assert cal["actuations"] >= 10 and cal["lost"] == 0 and cal["received"] == cal["actuations"], cal
    assoc = report["association"]
    assert assoc["wrong"] == 0 and assoc["correct"] >= 5, assoc
    tracking = report["accuracy"]["tracking"]
    assert tracking["n"] > 100 and tracking["lane_correct_pct"] >= 99.0, tracking
    assert tracking["across"]["max_m"] < 1.5, tracking


@pytest.mark.parametrize("args, expect", [
    (["--sumo", "no/such.sumocfg"], "error: --sumo: no such file no/such.sumocfg"),
    (["--sumo", "example", "--road-db", "road_db/data/corridor.json"], "error: --sumo imports the road database"),
])
def test_sumo_option_errors(args: list[str], expect: str) -> None:
    proc = _cli(*args, timeout_s=60.0)
    assert proc.returncode == 2 and expect in proc.stderr, proc.stderr


@pytest.mark.sumo
def test_an_invalid_sumo_config_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.sumocfg"
    bad.write_text("<configuration><input><net-file value='missing.net.xml'/></input></configuration>")
    proc = _cli("--sumo", str(bad), "--duration", "10", "--work-dir", str(tmp_path / "w"), timeout_s=60.0)
    last = proc.stderr.strip().splitlines()[-1]  # after the line saying what it is doing
    assert proc.returncode == 2 and last.startswith("error: ") and "missing.net.xml" in last, proc.stderr


def _sumo_cli(cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cvis", "loadtest", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120.0, check=False, env={**os.environ, "PYTHONPATH": str(REPO)})


@pytest.mark.sumo
def test_sumo_counts_are_sumos_and_a_relative_work_dir_works(tmp_path: Path) -> None:
    """10 s of the example: SUMO's vehicles are reported (not the --vehicles cap), none can have an OBU yet, and
    the relative --work-dir is taken from the user's working directory (SUMO runs in the config's)."""
    proc = _sumo_cli(tmp_path, "--sumo", "example", "--duration", "10", "--work-dir", "w")
    summary = json.loads((tmp_path / "w" / "run" / "summary.json").read_text(encoding="utf-8"))["sumo"]
    assert 0 < summary["vehicles"] != 20 and summary["equipped"] == 0, summary
    assert f"simulated {summary['vehicles']} vehicles for 10 s" in proc.stderr, proc.stderr
    assert (f"world: SUMO corridor.sumocfg: {summary['vehicles']} vehicles departed within 10 s, 0 with an OBU, "
            f"{summary['traffic']} traffic (") in proc.stderr, proc.stderr
    assert "cross no loop" not in proc.stderr, proc.stderr
    assert proc.returncode == 2, proc.stderr
    assert f"error: none of the {summary['vehicles']} vehicles can have an OBU" in proc.stderr, proc.stderr


@pytest.mark.sumo
def test_no_departure_within_the_duration_says_so(tmp_path: Path) -> None:
    example = tmp_path / "late"
    try:
        build_example(example)
    except SumoCosimError as exc:
        pytest.skip(str(exc))
    routes = example / "late.rou.xml"
    routes.write_text('<routes><vType id="car"/><route id="r" edges="WI1 I1I2"/>'
                      '<vehicle id="v" type="car" route="r" depart="50"/></routes>', encoding="utf-8")
    cfg = example / "late.sumocfg"
    cfg.write_text((example / "corridor.sumocfg").read_text(encoding="utf-8").replace("corridor.rou.xml",
                                                                                        "late.rou.xml"))
    proc = _sumo_cli(tmp_path, "--sumo", str(cfg), "--duration", "10", "--work-dir", str(tmp_path / "w"))
    assert proc.returncode == 2, proc.stderr
    assert "simulated 0 vehicles for 10 s" in proc.stderr, proc.stderr
    assert "error: no vehicle departed before the end of the run (10 s of simulated time)" in proc.stderr, proc.stderr
    assert "cross no loop" not in proc.stderr, proc.stderr
