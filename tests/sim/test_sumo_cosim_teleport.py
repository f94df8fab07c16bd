"""SUMO co-simulation edge cases on small real scenarios: a teleport SUMO ends in the step it starts (a position jump,
no gap in the FCD trace), FCD files with jumps and lane changes, and relative output paths."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from sim.output import load_truth_npz
from sim.sumo_cosim import SumoCosimError, build_example, write_sumo_run
from sim.sumo_cosim_sumo import sumo_binary
from sim.sumo_cosim_traces import read_fcd

NODES = ('<nodes><node id="A" x="0" y="0"/><node id="B" x="300" y="20" type="priority"/>'
         '<node id="C" x="600" y="-20"/><node id="D" x="900" y="0"/></nodes>')
EDGES = ('<edges><edge id="AB" from="A" to="B" numLanes="1" speed="13.9"/>'
         '<edge id="BC" from="B" to="C" numLanes="1" speed="13.9"/>'
         '<edge id="CD" from="C" to="D" numLanes="1" speed="13.9"/></edges>')
LOOPS = """<additional>
 <inductionLoop id="dAB" lane="AB_0" pos="60" period="60" file="det.out.xml"/>
 <inductionLoop id="dBC" lane="BC_0" pos="100" period="60" file="det.out.xml"/>
 <inductionLoop id="dCD" lane="CD_0" pos="100" period="60" file="det.out.xml"/>
</additional>"""
ROUTES = """<routes>
 <vType id="car" length="4.5"/>
 <route id="r" edges="AB BC CD"/>
 <vehicle id="v0" type="car" route="r" depart="0"/>
 <vehicle id="blocker" type="car" route="r" depart="8"><stop lane="BC_0" endPos="200" duration="200"/></vehicle>
 <vehicle id="v1" type="car" route="r" depart="20"/>
</routes>"""
"""A single-lane corridor blocked by a long stop: ``v1`` waits behind the blocker until SUMO teleports it."""
CONFIG = """<configuration>
  <input><net-file value="c.net.xml"/><route-files value="rou.xml"/><additional-files value="det.add.xml"/></input>
  <time><begin value="0"/><end value="150"/></time>
  <processing><time-to-teleport value="5"/></processing>
</configuration>"""


@pytest.fixture(scope="module")
def blocked(tmp_path_factory: pytest.TempPathFactory) -> Path:
    try:
        netconvert = sumo_binary("netconvert")
        sumo_binary("sumo")
    except SumoCosimError as exc:
        pytest.skip(str(exc))
    work = tmp_path_factory.mktemp("blocked")
    for name, text in (("c.nod.xml", NODES), ("c.edg.xml", EDGES), ("det.add.xml", LOOPS), ("rou.xml", ROUTES),
                       ("run.sumocfg", CONFIG)):
        (work / name).write_text(text, encoding="utf-8")
    subprocess.run([str(netconvert), "-n", "c.nod.xml", "-e", "c.edg.xml", "-o", "c.net.xml"], cwd=work, check=True,
                   capture_output=True, timeout=60)
    return work / "run.sumocfg"


@pytest.mark.sumo
def test_a_teleport_without_a_time_gap_cuts_the_trace(blocked: Path, tmp_path: Path) -> None:
    run = write_sumo_run(blocked, tmp_path / "run", duration_s=80.0, sensors="perfect")
    log = (tmp_path / "run" / "sumo" / "sumo.log").read_text(encoding="utf-8")
    assert "Teleporting vehicle 'v1'" in log and "Vehicle 'v1' ends teleporting" in log
    # SUMO's FCD for v1: no gap in time, a jump in position (what the gap rule alone missed)
    fcd = read_fcd(tmp_path / "run" / "sumo" / "fcd.xml")
    tr = fcd.traces["v1"]
    assert tr.truncated
    rows = [line for line in (tmp_path / "run" / "sumo" / "fcd.xml").read_text(encoding="utf-8").splitlines()
            if 'id="v1"' in line]
    assert len(rows) > len(tr) + 10  # v1 drives on after the teleport: the cut is not the trace's end
    assert np.all(np.diff(tr.t_s) < 1.5 * fcd.step_s)
    assert np.max(np.hypot(np.diff(tr.x_m), np.diff(tr.y_m))) < 2.0  # what is kept is drivable
    summary = json.loads((tmp_path / "run" / "summary.json").read_text(encoding="utf-8"))
    assert summary["sumo"]["teleported"] == 1
    (v1,) = [v for v in summary["vehicles"] if v["vehicle_id"] == "v1"]
    assert v1["teleported"] is True and v1["arrived"] is False
    assert "v1" in run.vehicle_ids
    truth = load_truth_npz(tmp_path / "run" / "truth" / "v1.npz")
    assert float(np.max(truth["speed_mps"])) < 15.0  # 13.9 m/s road; a teleport in it would be > 1000 m/s
    assert [v["teleported"] for v in summary["vehicles"] if v["vehicle_id"] != "v1"] == [False, False]


def _fcd(tmp_path: Path, rows: list[tuple[float, float, float, float, str]]) -> Path:
    """An FCD file of one vehicle ``v``: rows of (time s, x m, y m, speed m/s, lane)."""
    out = ['<?xml version="1.0" encoding="UTF-8"?>', "<fcd-export>"]
    for t, x, y, v, lane in rows:
        out.append(f'  <timestep time="{t:.2f}"><vehicle id="v" x="{x:.3f}" y="{y:.3f}" angle="90" speed="{v:.3f}" '
                   f'pos="{x:.3f}" lane="{lane}"/></timestep>')
    out.append("</fcd-export>")
    path = tmp_path / "fcd.xml"
    path.write_text("\n".join(out) + "\n", encoding="utf-8")
    return path


def test_a_position_jump_in_one_step_is_a_teleport(tmp_path: Path) -> None:
    rows = [(k * 0.1, 10.0 + k * 1.0, -1.6, 10.0, "a_0") for k in range(20)]
    rows += [(2.0 + k * 0.1, 150.0 + k * 1.0, -1.6, 10.0, "c_0") for k in range(20)]  # 131 m in 0.1 s at 10 m/s
    tr = read_fcd(_fcd(tmp_path, rows)).traces["v"]
    assert tr.truncated and len(tr) == 20 and float(tr.x_m[-1]) == pytest.approx(29.0)


def test_an_instant_lane_change_and_a_full_stop_are_no_teleport(tmp_path: Path) -> None:
    rows = [(k * 0.1, 10.0 + k * 0.2, -1.6, 2.0, "a_0") for k in range(10)]
    rows += [(1.0 + k * 0.1, 12.0 + k * 0.2, 1.6, 2.0, "a_1") for k in range(10)]  # 3.2 m sideways in one step
    rows += [(2.0 + k * 0.1, 14.0, 1.6, 0.0, "a_1") for k in range(10)]  # standing
    tr = read_fcd(_fcd(tmp_path, rows)).traces["v"]
    assert not tr.truncated and len(tr) == 30


@pytest.mark.sumo
def test_a_relative_output_directory_is_the_callers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    try:
        sumo_binary("sumo")
        sumo_binary("netconvert")
    except SumoCosimError as exc:
        pytest.skip(str(exc))
    config = build_example(tmp_path / "scenario")
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    monkeypatch.chdir(cwd)  # the caller's working directory; SUMO runs in the config's
    run = write_sumo_run(os.path.relpath(config, cwd), Path("out") / "run", duration_s=10.0, sensors="perfect")
    assert run.run_dir == cwd / "out" / "run" and run.run_dir.is_absolute()
    assert (cwd / "out" / "run" / "sumo" / "fcd.xml").is_file() and (cwd / "out" / "run" / "summary.json").is_file()
    assert (cwd / "out" / "run" / "sumo" / "loops.out.xml").is_file()  # our loops' file: not next to the config
    assert not (config.parent / "out").exists()
