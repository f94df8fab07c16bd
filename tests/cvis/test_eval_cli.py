"""``cvis eval paper`` and ``cvis eval real`` run as real subprocesses of the ``cvis`` command."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from obu.can.source import read_log_samples
from obu.profile import builtin_profile_path, load_profile
from obu.reckoning.realdrive import Truth, evaluate
from sim.paper_trials import EXPERIMENTS, PUBLISHED

REPO = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _eval(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cvis", "eval", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout)


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess[str], Path]:
    out = tmp_path_factory.mktemp("paper")
    proc = _eval("paper", "--trials-scale", "0.05", "--seed", "2", "--json", str(out / "table.json"), "--plot",
                 str(out / "plots"))
    return proc, out


def test_paper_prints_one_table_with_every_row_and_the_goal_check(
    paper_run: tuple[subprocess.CompletedProcess[str], Path],
) -> None:
    proc, _ = paper_run
    assert proc.returncode == 0, proc.stderr
    for exp in EXPERIMENTS:
        assert exp.title in proc.stdout
    for col in ("published", "paper (sim)", "ours", "goal (ours)", "trials", "seeds", "calibration"):
        assert col in proc.stdout
    assert "virtual" in proc.stdout and "no published figure" in proc.stdout
    assert "not checked (loop calibration, not the paper's setup" in proc.stdout
    assert "Goal check" in proc.stdout
    assert "pass" in proc.stdout or "FAIL" in proc.stdout
    assert "cvis eval paper --seed 2 --trials-scale 0.05" in proc.stdout
    assert "0.188" in proc.stdout and "277.540" in proc.stdout and "0.560" in proc.stdout  # published figures


def test_paper_json_has_every_row_method_and_metric(paper_run: tuple[subprocess.CompletedProcess[str], Path]) -> None:
    proc, out = paper_run
    assert proc.returncode == 0, proc.stderr
    data: dict[str, Any] = json.loads((out / "table.json").read_text())
    assert data["seed"] == 2 and data["trials_scale"] == 0.05
    rows = {(r["scenario"], r["method"]): r for r in data["rows"]}
    assert set(rows) == {(e.key, m) for e in EXPERIMENTS for m in ("paper", "ours")}
    exps = {e.key: e for e in EXPERIMENTS}
    assert {r["calibration"] for r in data["rows"]} == {"virtual", "loop"}
    for (key, _method), row in rows.items():
        assert row["calibration"] == exps[key].calibration and row["paper_setup"] is exps[key].paper_setup
        assert (row["published"] == {}) is (not exps[key].paper_setup)
        assert row["trials"] == 1 and row["seed"] == 2 and len(row["trial_seeds"]) == 1
        metrics = (["error_trial1_m", "mean_abs_error_m", "mean_error_m", "mpe_pct"] if key == "field1" else
                   ["mean_reckoned_m", "mean_error_m", "mean_abs_error_m", "mpe_pct"] if key == "field2" else
                   ["mae_x_m", "mae_y_m"])
        for name in [*metrics, "lane_correct_pct"]:
            assert isinstance(row[name], float), (key, name, row[name])
        for name, value in row["published"].items():
            assert PUBLISHED[key][name] == value
        assert 0.0 <= row["lane_correct_pct"] <= 100.0
        assert len(row["per_trial"]) == 1 and row["per_trial"][0]["seed"] == row["trial_seeds"][0]
    assert rows[("field2", "paper")]["published"]["mean_reckoned_m"] == 277.54
    assert rows[("sim_turn", "ours")]["published"] == {"mae_x_m": 0.03, "mae_y_m": 0.58}
    assert rows[("loop_turn", "ours")]["note"] == "no published figure"
    # the same trial (same seeds), calibrated by the simulator's exact pose vs by a real loop: ours reckons better
    # from the exact pose on perfect sensors
    for virt, loop in (("sim_lane_change", "loop_lane_change"), ("sim_turn", "loop_turn")):
        assert rows[(virt, "ours")]["trial_seeds"] == rows[(loop, "ours")]["trial_seeds"]
        assert (rows[(virt, "ours")]["calibration"], rows[(loop, "ours")]["calibration"]) == ("virtual", "loop")
        assert rows[(virt, "ours")]["mae_y_m"] < rows[(loop, "ours")]["mae_y_m"], virt
        assert rows[(virt, "ours")]["mae_x_m"] < rows[(loop, "ours")]["mae_x_m"], virt
    goals = data["goals"]
    assert len(goals) == 16 and all(isinstance(g["passed"], bool) for g in goals)  # none for the loop_* rows
    assert not {g["scenario"] for g in goals} & {k for k, e in exps.items() if not e.paper_setup}
    lane_goal = next(g for g in goals if g["scenario"] == "sim_lane_change" and "lane" in g["goal"])
    assert lane_goal["value"] == rows[("sim_lane_change", "ours")]["lane_correct_pct"]
    assert lane_goal["passed"] is (lane_goal["value"] >= 99.5)


def test_paper_plots_are_png_files(paper_run: tuple[subprocess.CompletedProcess[str], Path]) -> None:
    proc, out = paper_run
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name for p in (out / "plots").iterdir())
    assert names == ["field1.png", "field2.png", "fig13_lane_change.png", "fig13_lane_change_loop.png",
                     "fig13_lane_change_realistic.png", "fig13_lane_change_realistic_loop.png", "fig14_turn.png",
                     "fig14_turn_loop.png", "fig14_turn_realistic.png", "fig14_turn_realistic_loop.png"]
    for name in names:
        data = (out / "plots" / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 20_000


@pytest.mark.parametrize(("args", "message"), [
    (("paper", "--trials-scale", "0"), "error: --trials-scale 0.0: must be in (0, 10]"),
    (("paper", "--only", "field3"), "error: --only 'field3': unknown row(s) field3"),
    (("paper", "--workers", "0"), "error: --workers 0: must be between 1 and 16"),
    (("real", "/nonexistent/drive"), "error: /nonexistent/drive: no such drive directory"),
    (("paper", "--json", "/tmp"), "error: --json /tmp: is a directory (give a file name)"),  # before any run
    (("paper", "--json", "/etc/hostname/x.json"), "error: --json /etc/hostname/x.json: /etc/hostname is not a dir"),
])
def test_bad_arguments_exit_2_with_an_error(args: tuple[str, ...], message: str) -> None:
    proc = _eval(*args, timeout=60)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert message in proc.stderr


def test_real_on_an_incomplete_drive_dir_names_the_missing_file(tmp_path: Path) -> None:
    (tmp_path / "can0.log").write_text("")
    proc = _eval("real", str(tmp_path), timeout=60)
    assert proc.returncode == 2
    assert f"error: {tmp_path / 'ground_truth.csv'}: no such file" in proc.stderr
    (tmp_path / "ground_truth.csv").write_text("t_s,east_m\n1,2\n")
    proc = _eval("real", str(tmp_path), "--spacing", "250", timeout=60)
    assert proc.returncode == 2 and "header lacks column(s) north_m" in proc.stderr


def test_real_bad_spacing_and_method(rav4_dir: Path) -> None:
    proc = _eval("real", str(rav4_dir), "--spacing", "100,abc", timeout=60)
    assert proc.returncode == 2 and "error: --spacing '100,abc': 'abc' is not a number" in proc.stderr
    proc = _eval("real", str(rav4_dir), "--method", "kalman", timeout=60)
    assert proc.returncode == 2 and "error" in proc.stderr.lower() and "kalman" in proc.stderr


def test_real_drive_json_matches_the_evaluation_and_plots(rav4_dir: Path, tmp_path: Path) -> None:
    proc = _eval("real", str(rav4_dir), "--spacing", "100,250", "--json", str(tmp_path / "real.json"), "--plot",
                 str(tmp_path / "plots"), timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Goal check at 250 m" in proc.stdout and "cross-track p95 < 0.5 m at 250 m" in proc.stdout
    data = json.loads((tmp_path / "real.json").read_text())
    profile = load_profile(builtin_profile_path("toyota_rav4_2017"))
    samples = read_log_samples(profile, rav4_dir / "can0.log")
    gt = np.loadtxt(rav4_dir / "ground_truth.csv", delimiter=",", skiprows=1)
    truth = Truth.from_seconds(gt[:, 0], gt[:, 1], gt[:, 2], gt[:, 4], gt[:, 5])
    expected = evaluate(samples, truth, profile.geometry, (100.0, 250.0))
    assert [(r["method"], r["spacing_m"]) for r in data["rows"]] == [(r.method, r.spacing_m) for r in expected]
    for got, want in zip(data["rows"], expected, strict=True):
        assert got["n_fixes"] == want.n_fixes and got["n_samples"] == want.n_samples
        for part in ("along", "cross", "along_converged", "cross_converged"):
            stats = getattr(want, part)
            assert got[part]["mean_m"] == pytest.approx(stats.mean_m, rel=1e-12)
            assert got[part]["p95_m"] == pytest.approx(stats.p95_m, rel=1e-12)
            assert got[part]["max_m"] == pytest.approx(stats.max_m, rel=1e-12)
        if want.learned is None:
            assert got["learned"] is None
        else:
            assert got["learned"]["speed_scale"] == pytest.approx(want.learned.speed_scale, rel=1e-12)
            assert got["learned"]["steering_offset_rad"] == pytest.approx(want.learned.steering_offset_rad,
                                                                          rel=1e-12)
    goals = {(g["method"], g["goal"]): g for g in data["goals"]}
    ours_cross = goals[("ours", "cross-track p95 < 0.5 m at 250 m")]
    assert ours_cross["value_m"] == pytest.approx(expected[2].cross.p95_m, rel=1e-12)
    assert ours_cross["passed"] is (expected[2].cross.p95_m < 0.5)
    assert data["path_length_m"] == pytest.approx(1011.0, abs=2.0)
    for name in ("real_drive_100m.png", "real_drive_250m.png"):
        assert (tmp_path / "plots" / name).read_bytes().startswith(PNG_MAGIC)


def _drive_copy(rav4_dir: Path, tmp_path: Path, truth: bytes) -> Path:
    drive = tmp_path / "drive"
    drive.mkdir(parents=True)
    (drive / "can0.log").symlink_to(rav4_dir / "can0.log")
    (drive / "ground_truth.csv").write_bytes(truth)
    return drive


def test_real_refuses_a_truth_that_is_not_utf8_too_short_or_absurd(rav4_dir: Path, tmp_path: Path) -> None:
    from obu.eval_real import DriveDataError, load_drive

    lines = (rav4_dir / "ground_truth.csv").read_bytes().splitlines(keepends=True)
    cases = {
        "not_utf8": lines[0] + b"\xe9" + b"".join(lines[1:]),
        "two_rows": b"".join(lines[:3]),  # 0.05 s of truth: the goals would "pass" on it
        "absurd": lines[0] + b"".join(lines[1:5]) + b",".join([b"1e300"] * 7) + b"\n",
    }
    expect = {"not_utf8": "cannot read the ground truth", "two_rows": "s of the CAN log's 60.0 s (at least 80% needed)",
              "absurd": "a value beyond 1e+10"}
    for name, data in cases.items():
        drive = _drive_copy(rav4_dir, tmp_path / name, data)
        with pytest.raises(DriveDataError, match=re.escape(expect[name])):
            load_drive(drive)
