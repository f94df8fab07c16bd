"""``cvis loadtest`` options: bad input is a clear ``error:`` with exit code 2 (in-process, nothing is started),
the sweep's pieces, and a tiny real sweep (2 and 3 cars for 10 s, plus a size the corridor cannot take) whose JSON,
table and plot are checked."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cvis.cli import main as cvis_main
from cvis.loadtest import default_obus_per_worker
from cvis.loadtest_report import REAL_TIME_CRITERIA, REPORT_SECTIONS, real_time_criteria, real_time_verdict
from cvis.loadtest_sweep import SWEEP_KEYS, parse_sizes, sweep_row
from road_db.formats.json import save_road_db
from road_db.models import Lane, RoadDatabase, Section

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(("args", "message"), [
    (["--headway-s", "0.5"], "error: --headway-s: 0.5 s: must be in [0.8, 4] s"),
    (["--lanes", "0,x"], "error: --lanes: 'x' is not a lane index"),
    (["--lanes", "9", "--duration", "10", "--vehicles", "5"],
     "lanes [9]: no lane of cvis urban corridor (Main Rd, I1-I2, lane drop, curve) has such an index"),
    (["--rate-hz", "5"], "error: --rate-hz: 5 Hz: the CAN sample rate must be in [10, 100] Hz"),
    (["--report-rate-hz", "0"], "error: --report-rate-hz: 0 Hz: must be in [0.1, 50] Hz"),
    (["--sweep", "10,abc"], "error: --sweep: 'abc' is not a number of vehicles"),
    (["--sweep", ""], "error: --sweep: give sizes separated by commas"),
    (["--sweep", "10,0"], "error: --sweep: 0 vehicles: must be in [1, 5000]"),
    (["--sweep", "10,20", "--vehicles", "5"], "error: give --vehicles or --sweep, not both"),
    (["--vehicles", "0"], "error: --vehicles: 0: must be in [1, 5000]"),
    (["--duration", "5"], "error: --duration: 5 s: must be in [10, 3600] s"),
    (["--obus-per-worker", "0"], "error: --obus-per-worker: 0: must be in [1, 500]"),
    (["--worker-tick-ms", "2"], "error: --worker-tick-ms: 2 ms: must be in [5, 200] ms"),
    (["--streams", "sumo"], "error: --streams: 'sumo': one of auto, corridor, topology"),
    (["--road-db", "/nonexistent/db.json"], "error: --road-db: no such file /nonexistent/db.json"),
    (["--out", "/tmp"], "error: --out /tmp: is a directory (give a file name)"),  # before the run, not after
])
def test_bad_options_are_named(args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cvis_main(["loadtest", *args]) == 2
    assert message in capsys.readouterr().err


def test_a_database_that_cannot_host_the_traffic_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = RoadDatabase(name="one road", sections=[Section(
        id="a", centreline=[(0.0, 0.0), (300.0, 0.0)],
        lanes=[Lane(id="a_0", index=0, width_m=3.5, centre_offset_m=-1.75)])])
    save_road_db(db, tmp_path / "bare.json")
    assert cvis_main(["loadtest", "--road-db", str(tmp_path / "bare.json"), "--work-dir", str(tmp_path / "w")]) == 2
    assert "error: scenario 'load': the road database 'one road' has no spawn point" in capsys.readouterr().err
    assert cvis_main(["loadtest", "--vehicles", "30", "--duration", "20", "--lanes", "1",
                      "--work-dir", str(tmp_path / "w2")]) == 2
    assert "error: scenario 'load': only" in capsys.readouterr().err


def test_sweep_sizes_rows_and_the_real_time_verdict() -> None:
    assert parse_sizes("200, 10,50,10") == [10, 50, 200]
    with pytest.raises(ValueError, match="at most 12 sizes"):
        parse_sizes(",".join(str(n) for n in range(1, 14)))
    row = sweep_row(400, None, "ValueError: only 394 of 400 cars fit")
    assert row["obus"] is None and row["holds_real_time"] is False and row["error"].startswith("ValueError")
    good = {"real_time_factor": 0.999, "report_lag_p99_ms": 40.0, "can_late_pct": 0.01, "queue_overflow": 0}
    assert real_time_verdict(good) == (True, [])
    held, why = real_time_verdict({**good, "real_time_factor": 0.9, "can_late_pct": 2.0})
    assert not held and len(why) == 2 and "real-time factor 0.9 < 0.98" in why[0]
    assert REAL_TIME_CRITERIA["late_after_ms"] == 50.0
    # a frame waits on its bus up to one worker turn: with 40 ms turns it is late beyond 70 ms
    slow = real_time_criteria(0.04)
    assert slow["late_after_ms"] == pytest.approx(70.0) and slow["report_lag_p99_max_ms"] == 100.0
    assert default_obus_per_worker(200, cores=2) == 50 and default_obus_per_worker(3, cores=2) == 1


def test_a_tiny_sweep_writes_one_json_with_every_size(tmp_path: Path) -> None:
    out, plots = tmp_path / "sweep.json", tmp_path / "plots"
    proc = subprocess.run([sys.executable, "-m", "cvis", "loadtest", "--sweep", "2,3,300", "--duration", "10",
                           "--seed", "2", "--out", str(out), "--plot", str(plots), "--work-dir", str(tmp_path / "w")],
                          capture_output=True, text=True, cwd=REPO, timeout=150, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sweep = json.loads(out.read_text(encoding="utf-8"))
    assert set(sweep) == set(SWEEP_KEYS) and sweep["sizes"] == [2, 3, 300]
    rows = {r["vehicles"]: r for r in sweep["rows"]}
    assert rows[300]["obus"] is None and "only" in rows[300]["error"]  # the corridor takes no 300 cars in 10 s
    for n in (2, 3):
        assert rows[n]["obus"] == n and rows[n]["lost"] == 0 and rows[n]["wrong"] == 0, rows[n]
        assert rows[n]["obu_cpu_ms_per_sim_s"] > 0.0 and rows[n]["real_time_factor"] > 0.9, rows[n]
        assert set(sweep["reports"][str(n)]) == set(REPORT_SECTIONS)
    assert sweep["largest_real_time"] in (None, 2, 3)
    assert "sweep 1/3: 2 vehicles" in proc.stderr and "sweep 3/3: 300 vehicles" in proc.stderr
    assert "largest N that held real time" in proc.stdout
    assert (plots / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_too_many_cars_for_the_duration_names_one_that_fits() -> None:
    """`cvis loadtest --vehicles 10 --duration 30` (the README's size in a shorter run): the count and the duration
    that takes them, not an estimate contradicting the count."""
    proc = subprocess.run([sys.executable, "-m", "cvis", "loadtest", "--vehicles", "10", "--duration", "30"],
                          capture_output=True, text=True, cwd=REPO, timeout=120, check=False)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("simulating 10 vehicles for 30 s on the bundled corridor ...\n"), proc.stderr
    error = proc.stderr.split("\n", 1)[1]
    assert error.startswith("error: scenario 'load': only 8 of 10 cars fit in 30 s ("), proc.stderr
    assert error.count("\n") == 1, proc.stderr  # one line
    assert "give a duration of at least 31 s" in proc.stderr and "at most about" not in proc.stderr


def test_help_shows_the_default_number_of_vehicles() -> None:
    proc = subprocess.run([sys.executable, "-m", "cvis", "loadtest", "--help"], capture_output=True, text=True,
                          cwd=REPO, timeout=60, check=False, env={**os.environ, "COLUMNS": "200"})
    assert proc.returncode == 0, proc.stderr
    (line,) = [ln for ln in proc.stdout.splitlines() if "--vehicles" in ln and "simulated vehicles" in ln]
    assert "[default: 20]" in line, line


@pytest.mark.parametrize("option", ["--plot", "--work-dir"])
def test_an_output_directory_that_cannot_be_made_is_named_before_the_run(option: str) -> None:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "cvis", "loadtest", "--vehicles", "5", "--duration", "30", option,
                           "/proc/cvis-no-such-dir"], capture_output=True, text=True, cwd=REPO, timeout=120,
                          check=False)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"error: {option} /proc/cvis-no-such-dir: cannot create the directory"), proc.stderr
    assert "simulated" not in proc.stdout + proc.stderr  # nothing ran (before, --plot failed after the whole run)
    assert time.monotonic() - t0 < 60.0


def test_a_sweep_in_which_no_size_could_run_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every size too large for the corridor: exit 1 with an ``error:`` line naming why (not 0 and "none"), each
    failing size pointing at the ring database; what is being simulated is said before it starts."""
    out = tmp_path / "sweep.json"
    assert cvis_main(["loadtest", "--sweep", "300,400", "--duration", "10", "--work-dir", str(tmp_path / "w"),
                      "--out", str(out)]) == 1
    captured = capsys.readouterr()
    (line,) = [ln for ln in captured.err.splitlines() if ln.startswith("error: ")]
    assert line.startswith("error: no size of the sweep could run (2 tried): 300 vehicles: ValueError: scenario "
                           "'load': only 3 of 300 cars fit in 10 s"), line
    assert "400 vehicles: ValueError" in line and "--road-db road_db/data/ring.json" in line
    assert "simulating 300 vehicles for 10 s on the bundled corridor ..." in captured.err
    rows = json.loads(out.read_text(encoding="utf-8"))["rows"]  # the JSON is still written
    assert all("--road-db road_db/data/ring.json" in r["error"] for r in rows), rows


def test_sweep_failure_is_only_when_nothing_ran() -> None:
    from cvis.loadtest_sweep import sweep_failure

    ran_not_real_time = {**sweep_row(10, None), "obus": 10, "holds_real_time": False}
    assert sweep_failure({"rows": [sweep_row(400, None, "ValueError: x"), ran_not_real_time]}) is None
    assert sweep_failure({"rows": [sweep_row(400, None, "ValueError: x")]}) == (
        "no size of the sweep could run (1 tried): 400 vehicles: ValueError: x")
