"""The real `cvis roaddb ...` commands, run as subprocesses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from road_db import default_db_path
from road_db.models import RoadDatabase

CVIS = str(Path(sys.executable).with_name("cvis"))


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CVIS, "roaddb", *args], capture_output=True, text=True, timeout=60, check=False)


def test_validate_ok() -> None:
    res = run("validate", str(default_db_path()))
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok: 16 sections, 38 lanes, 3 intersections, 40 connections, 20 loops, 2 RSUs"


def test_validate_lists_every_problem_and_exits_1(corridor_db: RoadDatabase, tmp_path: Path) -> None:
    data = corridor_db.model_dump(mode="json")
    data["sections"][1]["lanes"][0]["width_m"] = 1.5
    data["loops"][0]["s_m"] = 4.0  # overlaps nothing, fine
    data["loops"][1]["s_m"] = 275.0  # beyond e_link (276.6 m) with its 2 m zone
    data["rsus"][0]["loop_ids"].append("lp_ghost")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data), encoding="utf-8")
    res = run("validate", str(bad))
    assert res.returncode == 1
    lines = res.stdout.splitlines()
    assert "lane-too-narrow sections[1].lanes[0] (e_link_0): width 1.50 m < 2.0 m" in lines
    assert any(line.startswith("loop-beyond-section loops[1] (lp_e_link_1): ") for line in lines)
    assert any(line.startswith("dangling-id rsus[0] (rsu_I1): loop_ids: 'lp_ghost'") for line in lines)
    assert f"{bad}: {len(lines)} problem(s)" in res.stderr


def test_validate_unreadable_file_exits_2(tmp_path: Path) -> None:
    broken = tmp_path / "broken.json"
    broken.write_text('{"sections": [}', encoding="utf-8")
    res = run("validate", str(broken))
    assert res.returncode == 2
    assert res.stderr.startswith(f"error: {broken}: invalid JSON at line 1 column 15")
    res = run("validate", str(tmp_path / "nope.json"))
    assert res.returncode == 2
    assert res.stderr.startswith("error: ") and "nope.json: cannot read" in res.stderr
    data = {"sections": [{"id": "a", "centreline": [[0, 0], [1, 0]], "lanes": [{"id": "a_0", "index": 0,
                                                                                "width_m": -3, "centre_offset_m": 0}]}]}
    schema_bad = tmp_path / "schema_bad.json"
    schema_bad.write_text(json.dumps(data), encoding="utf-8")
    res = run("show", str(schema_bad))  # a command that needs the database: it cannot be read
    assert res.returncode == 2
    assert res.stderr.startswith(f"error: {schema_bad}: sections[0].lanes[0].width_m: Input should be greater than 0")
    res = run("validate", str(tmp_path))
    assert res.returncode == 2 and res.stderr.startswith(f"error: {tmp_path}: cannot read"), res.stderr


def test_validate_schema_violations_are_problems_exit_1(tmp_path: Path) -> None:
    """`validate` lists a file that fails the schema like any other problem: exit 1, as its --help says (exit 2 is
    for a file that cannot be read)."""
    data = {"sections": [{"id": "a", "centreline": [[0, 0], [1, 0]], "lanes": [{"id": "a_0", "index": 0,
                                                                                "width_m": -3, "centre_offset_m": 0}]}]}
    schema_bad = tmp_path / "schema_bad.json"
    schema_bad.write_text(json.dumps(data), encoding="utf-8")
    res = run("validate", str(schema_bad))
    assert res.returncode == 1, res.stderr
    assert res.stdout.startswith(f"{schema_bad}: sections[0].lanes[0].width_m: Input should be greater than 0")
    assert f"{schema_bad}: 1 problem(s)" in res.stderr
    assert "(exit 1 if any; exit 2 if it cannot be read" in " ".join(run("validate", "--help").stdout.split())


def test_show() -> None:
    res = run("show", str(default_db_path()))
    assert res.returncode == 0, res.stderr
    out = res.stdout
    for needle in ("e_link", "276.6", "e_drop_0 ends at 150.0 m (taper 50.0 m)", "w_add_0 opens at 30.0 m",
                   "cycle 80 s, offset 22 s", "18: 4 left, 4 right, 10 straight", "lp_e_link_0", "rsu_I2",
                   "validation: ok", "WGS-84 origin 31.285600, 121.214700"):
        assert needle in out, needle


@pytest.mark.parametrize("extra", [[], ["--around", "I1", "--dpi", "60"]])
def test_plot_writes_a_png(tmp_path: Path, extra: list[str]) -> None:
    out = tmp_path / "map.png"
    res = run("plot", str(default_db_path()), "-o", str(out), *extra)
    assert res.returncode == 0, res.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 20_000
    width = int.from_bytes(data[16:20], "big")
    assert res.stdout.startswith(f"wrote {out} ({width} x ")


def test_plot_rejects_an_unknown_zoom_target(tmp_path: Path) -> None:
    res = run("plot", str(default_db_path()), "-o", str(tmp_path / "x.png"), "--around", "I9")
    assert res.returncode == 2
    assert res.stderr.startswith("error: --around 'I9': no intersection")


def test_schema_is_json_schema() -> None:
    res = run("schema")
    assert res.returncode == 0
    schema = json.loads(res.stdout)
    assert schema["title"] == "RoadDatabase"
    assert {"sections", "intersections", "loops", "rsus"} <= set(schema["properties"])


def test_python_dash_m_road_db() -> None:
    res = subprocess.run([sys.executable, "-m", "road_db", "validate", str(default_db_path())], capture_output=True,
                         text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("ok: 16 sections")
    res = subprocess.run([sys.executable, "-m", "road_db", "validate", "--bogus"], capture_output=True, text=True,
                         timeout=60, check=False)
    assert (res.returncode, res.stderr) == (2, "error: python -m road_db validate: No such option: --bogus\n")
    res = run("validate")
    assert (res.returncode, res.stderr) == (2, "error: cvis roaddb validate: Missing argument 'file'.\n")


@pytest.mark.parametrize("name", ["", "noext", "roads.txt"])
def test_plot_needs_a_file_name_with_a_picture_suffix(tmp_path: Path, name: str) -> None:
    target = tmp_path / name if name else tmp_path  # "" : the directory itself
    res = run("plot", str(default_db_path()), "-o", str(target))
    assert res.returncode == 2 and res.stderr.startswith(f"error: --output {target}: "), res.stderr
    assert not list(tmp_path.parent.glob(f"{tmp_path.name}*.png")) and not list(tmp_path.glob("*.png"))
