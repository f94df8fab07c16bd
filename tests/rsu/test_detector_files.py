"""Detector files: LoopActuation JSON Lines and SUMO instantInductionLoop output (hand-written and from real SUMO)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.codec import encode
from protocol.detector import LoopActuation
from road_db.formats.sumo import import_sumo
from rsu.detector_files import DetectorFileError, read_actuations_jsonl, read_sumo_instant

T_NS = 1_700_000_000_000_000_000


def _act(loop_id: str, on_ns: int, seq: int = 0) -> LoopActuation:
    return LoopActuation(sender_id="card", seq=seq, sent_at_ns=on_ns, rsu_id="rsu_I1", loop_id=loop_id,
                         on_time_ns=on_ns)


def test_jsonl_reader_keeps_good_lines_and_reports_bad_ones(tmp_path: Path) -> None:
    path = tmp_path / "act.jsonl"
    good = [_act("lp_e_link_0", T_NS), _act("lp_e_link_1", T_NS + 10, 1)]
    path.write_text("\n".join([encode(good[0]).decode(), "", "[1, 2]", '{"type": "loop_actuation"}',
                               encode(good[1]).decode()]) + "\n")
    acts, problems = read_actuations_jsonl(path)
    assert [a.actuation for a in acts] == good
    assert [a.where for a in acts] == [f"{path}:1", f"{path}:5"]
    assert [p.where for p in problems] == [f"{path}:3", f"{path}:4"]
    assert all(p.code == "bad_message" for p in problems)
    assert "LoopActuation" in problems[1].message
    with pytest.raises(DetectorFileError, match="cannot read"):
        read_actuations_jsonl(tmp_path / "missing.jsonl")


INSTANT = """<?xml version="1.0" encoding="UTF-8"?>
<instantE1 xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance">
    <instantOut id="lp_e_link_1" time="3.06" state="enter" vehID="v0" speed="14.72" length="5.00" type="car"/>
    <instantOut id="lp_e_link_1" time="3.10" state="stay" vehID="v0" speed="14.72" length="5.00" type="car"/>
    <instantOut id="lp_e_link_2" time="3.20" state="enter" vehID="v1" speed="13.00" length="4.50" type="car"/>
    <instantOut id="lp_e_link_1" time="3.40" state="leave" vehID="v0" speed="14.72" length="5.00" occupancy="0.34"/>
    <instantOut id="det_x" time="4.00" state="enter" vehID="v2" speed="10" length="5"/>
    <instantOut id="lp_w_link_0" time="5.00" state="leave" vehID="v3" speed="10" length="5"/>
    <instantOut id="lp_e_link_0" time="later" state="enter" vehID="v4"/>
    <instantOut id="lp_e_link_0" state="enter" vehID="v4"/>
</instantE1>
"""
LOOP_RSU = {"lp_e_link_0": "rsu_I1", "lp_e_link_1": "rsu_I1", "lp_e_link_2": "rsu_I1", "lp_w_link_0": "rsu_I2"}


def test_sumo_instant_enter_leave_pairs_and_problems(tmp_path: Path) -> None:
    path = tmp_path / "inst.out.xml"
    path.write_text(INSTANT)
    acts, problems = read_sumo_instant(path, LOOP_RSU, epoch_ns=T_NS)
    assert [(a.actuation.loop_id, a.actuation.on_time_ns, a.actuation.off_time_ns) for a in acts] == [
        ("lp_e_link_1", T_NS + 3_060_000_000, T_NS + 3_400_000_000),
        ("lp_e_link_2", T_NS + 3_200_000_000, None),  # no leave before the end of the file
    ]
    first = acts[0].actuation
    assert first.rsu_id == "rsu_I1" and first.occupancy_s == pytest.approx(0.34)
    assert first.speed_mps is None and first.vehicle_length_m is None  # a single loop measures no speed
    assert [a.actuation.seq for a in acts] == [0, 1]
    assert acts[0].where == f"{path}:3"
    assert [(p.code, p.where) for p in problems] == [
        ("unknown_loop", f"{path}:7"), ("leave_without_enter", f"{path}:8"), ("bad_event", f"{path}:9"),
        ("bad_event", f"{path}:10"),
    ]
    assert "det_x" in problems[0].message
    trap, _ = read_sumo_instant(path, LOOP_RSU, speed_trap=True)
    assert trap[0].actuation.speed_mps == pytest.approx(14.72)
    assert trap[0].actuation.vehicle_length_m == pytest.approx(5.0)
    assert trap[0].actuation.on_time_ns == 3_060_000_000  # epoch 0 by default


def test_sumo_instant_unreadable_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.xml"
    bad.write_text("<instantE1>\n  <instantOut id='a' time='1'\n</instantE1>")
    with pytest.raises(DetectorFileError, match=r"bad\.xml:3: not well-formed XML"):
        read_sumo_instant(bad, LOOP_RSU)
    other = tmp_path / "other.xml"
    other.write_text("<detector/>")
    with pytest.raises(DetectorFileError, match="root element <detector>"):
        read_sumo_instant(other, LOOP_RSU)
    with pytest.raises(DetectorFileError, match="cannot read"):
        read_sumo_instant(tmp_path / "nope.xml", LOOP_RSU)


def test_sumo_instant_times_beyond_int64_ns_are_bad_events(tmp_path: Path) -> None:
    """``1e300`` s is finite but no nanosecond time; ``9.3e9`` s after epoch 0 is past the end of int64 ns."""
    path = tmp_path / "inst.out.xml"
    path.write_text('<instantE1>\n'
                    '  <instantOut id="lp_e_link_0" time="1e300" state="enter" vehID="v0"/>\n'
                    '  <instantOut id="lp_e_link_0" time="9300000000" state="enter" vehID="v1"/>\n'
                    '  <instantOut id="lp_e_link_1" time="2.5" state="enter" vehID="v2"/>\n'
                    '  <instantOut id="lp_e_link_1" time="1e300" state="leave" vehID="v2"/>\n'
                    '  <instantOut id="lp_e_link_2" time="9223372036" state="enter" vehID="v3"/>\n'
                    '</instantE1>\n')
    acts, problems = read_sumo_instant(path, LOOP_RSU)
    assert [(p.where, p.code) for p in problems] == [
        (f"{path}:2", "bad_event"), (f"{path}:3", "bad_event"), (f"{path}:5", "bad_event")]
    assert "time '1e300' s after the epoch 0 is beyond the int64 nanosecond range" in problems[0].message
    # the leave was rejected, so v2's actuation has no off time; v3's is within the last second of int64 ns
    assert [(a.actuation.loop_id, a.actuation.on_time_ns, a.actuation.off_time_ns) for a in acts] == [
        ("lp_e_link_1", 2_500_000_000, None), ("lp_e_link_2", 9_223_372_036_000_000_000, None)]
    _, problems = read_sumo_instant(path, LOOP_RSU, epoch_ns=T_NS)
    assert len(problems) == 4  # 2.5 s after a 2023 epoch fits; 9.2e9 s after it does not


def test_sumo_instant_event_rejected_by_the_protocol_is_one_line(tmp_path: Path) -> None:
    """A vehicle on the loop for 4000 s: its occupancy is beyond the protocol's 3600 s; a one-line problem."""
    path = tmp_path / "inst.out.xml"
    path.write_text('<instantE1>\n'
                    '  <instantOut id="lp_e_link_0" time="10" state="enter" vehID="v0"/>\n'
                    '  <instantOut id="lp_e_link_0" time="4010" state="leave" vehID="v0"/>\n'
                    '  <instantOut id="lp_e_link_1" time="11" state="enter" vehID="v1"/>\n'
                    '</instantE1>\n')
    acts, problems = read_sumo_instant(path, LOOP_RSU)
    assert [a.actuation.loop_id for a in acts] == ["lp_e_link_1"]
    [problem] = problems
    assert (problem.where, problem.code) == (f"{path}:2", "bad_event")
    assert problem.message == "LoopActuation.occupancy_s: Input should be less than or equal to 3600 (got 4000.0)"


def test_sumo_instant_unknown_encoding_is_a_detector_file_error(tmp_path: Path) -> None:
    path = tmp_path / "inst.out.xml"
    path.write_text('<?xml version="1.0" encoding="klingon"?>\n<instantE1/>\n')
    with pytest.raises(DetectorFileError, match=r"inst\.out\.xml:1: cannot read the XML: unknown encoding: klingon"):
        read_sumo_instant(path, LOOP_RSU)


# -- a real SUMO run -------------------------------------------------------------------------------------------------

def _sumo_bin() -> Path | None:
    for c in (Path(sys.executable).parent, Path(shutil.which("sumo") or "/nonexistent").parent):
        if (c / "sumo").exists() and (c / "netgenerate").exists():
            return c
    return None


SUMO_BIN = _sumo_bin()

DETECTORS = """<additional>
  <instantInductionLoop id="iA" lane="A0B0_0" pos="50" file="inst.out.xml"/>
  <instantInductionLoop id="iB" lane="A0B0_1" pos="50" file="inst.out.xml"/>
</additional>"""
ROUTES = """<routes>
  <vType id="car" vClass="passenger" sigma="0"/>
  <route id="r0" edges="A0B0 B0B1"/>
  <flow id="f0" type="car" route="r0" begin="0" end="20" period="3" departLane="random"/>
</routes>"""


def _run(tool: str, *args: str, cwd: Path) -> None:
    assert SUMO_BIN is not None
    env = dict(os.environ)
    try:
        import sumo

        env["SUMO_HOME"] = str(sumo.SUMO_HOME)
    except ImportError:
        pass
    proc = subprocess.run([str(SUMO_BIN / tool), *args], cwd=cwd, capture_output=True, text=True, env=env,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.skipif(SUMO_BIN is None, reason="SUMO binaries not installed")
def test_real_sumo_output_gives_one_actuation_per_vehicle(tmp_path: Path) -> None:
    _run("netgenerate", "--grid", "--grid.number=2", "--grid.length=200", "--default.lanenumber", "2",
         "-o", "g.net.xml", cwd=tmp_path)
    (tmp_path / "det.add.xml").write_text(DETECTORS)
    (tmp_path / "r.rou.xml").write_text(ROUTES)
    _run("sumo", "-n", "g.net.xml", "-r", "r.rou.xml", "-a", "det.add.xml", "--end", "60", "--step-length", "0.1",
         "--no-step-log", "true", cwd=tmp_path)
    db = import_sumo(tmp_path / "g.net.xml", tmp_path / "det.add.xml")
    loop_rsu = {lp.id: lp.rsu_id for lp in db.loops}
    acts, problems = read_sumo_instant(tmp_path / "inst.out.xml", loop_rsu, epoch_ns=T_NS)
    assert problems == []
    assert len(acts) == 7  # the flow's vehicles at t = 0, 3, ..., 18 s, each over one of the two loops
    for a in acts:
        act = a.actuation
        assert act.loop_id in ("iA", "iB") and act.rsu_id == loop_rsu[act.loop_id]
        assert act.off_time_ns is not None and act.occupancy_s is not None
        assert 0.2 < act.occupancy_s < 0.6  # a 5 m car at ~14 m/s over a point detector
    ons = [a.actuation.on_time_ns for a in acts]
    assert ons == sorted(ons) and ons[0] > T_NS
