"""RSU replay: actuations -> calibration messages (pure builder and ``python -m rsu replay``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from protocol.codec import decode_calibration, encode
from protocol.detector import LoopActuation
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.detector_files import SourcedActuation
from rsu.replay import DEFAULT_LATENCY_NS, RsuReplaySummary, build_messages

REPO = Path(__file__).resolve().parents[2]
INDEX = RoadIndex.build(load_road_db(default_db_path()))
T_NS = 1_700_000_000_000_000_000


def _act(loop_id: str, on_ns: int, rsu_id: str | None = None) -> LoopActuation:
    known = {lp.id: lp.rsu_id for lp in INDEX.db.loops}
    rsu = rsu_id if rsu_id is not None else known.get(loop_id, "rsu_I1")
    return LoopActuation(sender_id="card", seq=0, sent_at_ns=on_ns, rsu_id=rsu, loop_id=loop_id, on_time_ns=on_ns)


def _sourced(*acts: LoopActuation) -> list[SourcedActuation]:
    return [SourcedActuation(f"f:{i + 1}", a) for i, a in enumerate(acts)]


def test_messages_in_time_order_numbered_per_rsu() -> None:
    acts = _sourced(_act("lp_e_drop_1", T_NS + 30), _act("lp_e_link_0", T_NS + 20), _act("lp_e_link_1", T_NS + 10),
                    _act("lp_w_link_2", T_NS + 40), _act("lp_nowhere", T_NS + 50),
                    _act("lp_e_link_2", T_NS + 60, rsu_id="rsu_I2"))
    summary = RsuReplaySummary()
    msgs = build_messages(INDEX, acts, summary=summary)
    assert [(m.loop_id, m.sender_id, m.seq) for m in msgs] == [
        ("lp_e_link_1", "rsu_I1", 0), ("lp_e_link_0", "rsu_I1", 1), ("lp_e_drop_1", "rsu_I2", 0),
        ("lp_w_link_2", "rsu_I2", 1),
    ]
    assert all(m.sent_at_ns == m.actuate_time_ns + DEFAULT_LATENCY_NS for m in msgs)
    assert msgs[0].downstream and msgs[0].section_id == "e_link" and msgs[0].zone.start_s_m == 5.0
    assert [(p.where, p.code) for p in summary.problems] == [("f:5", "rejected"), ("f:6", "rejected")]
    assert "not in the road database" in summary.problems[0].message
    assert "belongs to RSU" in summary.problems[1].message
    assert summary.per_rsu == {"rsu_I1": 2, "rsu_I2": 2}
    only = RsuReplaySummary()
    msgs = build_messages(INDEX, acts, rsu_id="rsu_I2", latency_ns=0, summary=only)
    assert [(m.loop_id, m.seq, m.sent_at_ns - m.actuate_time_ns) for m in msgs] == [
        ("lp_e_drop_1", 0, 0), ("lp_w_link_2", 1, 0)]
    assert only.skipped_other_rsu == 3 and [p.code for p in only.problems] == ["rejected"]


def test_the_daemons_duplicate_rule_one_message_per_actuation() -> None:
    """As the daemon's hygiene: the same actuation twice gives one message (the second reported ``duplicate``), the
    same actuation again with the off time it lacked is an off update (no second message, not a problem)."""
    first = _act("lp_e_link_0", T_NS)
    with_off = first.model_copy(update={"off_time_ns": T_NS + 300_000_000, "occupancy_s": 0.3, "seq": 1})
    other = _act("lp_e_link_1", T_NS)  # same on time, another loop: a vehicle of its own
    later = _act("lp_e_link_0", T_NS + 1_000_000_000)
    summary = RsuReplaySummary()
    msgs = build_messages(INDEX, _sourced(first, first, with_off, other, with_off, later), summary=summary)
    assert [(m.loop_id, m.actuate_time_ns, m.off_time_ns, m.seq) for m in msgs] == [
        ("lp_e_link_0", T_NS, None, 0), ("lp_e_link_1", T_NS, None, 1), ("lp_e_link_0", T_NS + 10**9, None, 2)]
    assert [(p.where, p.code) for p in summary.problems] == [("f:2", "duplicate"), ("f:5", "duplicate")]
    assert summary.problems[0].message == f"actuation of loop 'lp_e_link_0' at {T_NS}: already seen at f:1"
    assert summary.off_updates == 1 and summary.per_rsu == {"rsu_I1": 3}


def test_an_actuation_that_gives_no_valid_message_is_one_skipped_input() -> None:
    """on_time_ns fits int64, on_time + latency does not: that one is reported (one line, file:line), not fatal."""
    acts = _sourced(_act("lp_e_link_0", T_NS), _act("lp_e_link_1", 9_223_372_036_854_775_800),
                    _act("lp_e_link_2", T_NS + 1))
    summary = RsuReplaySummary()
    msgs = build_messages(INDEX, acts, summary=summary)
    assert [m.loop_id for m in msgs] == ["lp_e_link_0", "lp_e_link_2"]
    [problem] = summary.problems
    assert (problem.where, problem.code) == ("f:2", "rejected")
    assert problem.message == ("CalibrationMessage.sent_at_ns: Input should be less than or equal to "
                               "9223372036854775807 (got 9223372036859775800)")


def _rsu(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rsu", *args], capture_output=True, text=True, cwd=REPO, timeout=60)


def test_cli_from_jsonl(tmp_path: Path) -> None:
    src = tmp_path / "act.jsonl"
    src.write_text("\n".join([encode(_act("lp_e_link_1", T_NS)).decode(), "garbage",
                              encode(_act("lp_w_link_0", T_NS + 10**9)).decode()]) + "\n")
    out = tmp_path / "cal.jsonl"
    proc = _rsu("replay", "--road-db", str(default_db_path()), "--actuations", str(src), "--out", str(out),
                "--latency-ms", "2")
    assert proc.returncode == 0, proc.stderr
    assert f"{src}:2: " in proc.stderr and "[bad_message]" in proc.stderr
    assert "2 actuations read, 1 skipped inputs" in proc.stderr and "rsu_I1 1, rsu_I2 1" in proc.stderr
    msgs = [decode_calibration(line.encode()) for line in out.read_text().splitlines()]
    assert [(m.loop_id, m.sent_at_ns - m.actuate_time_ns) for m in msgs] == [("lp_e_link_1", 2_000_000),
                                                                             ("lp_w_link_0", 2_000_000)]
    proc = _rsu("replay", "--actuations", str(src), "--out", str(out), "--rsu", "rsu_I2")
    assert proc.returncode == 0, proc.stderr
    assert [decode_calibration(line.encode()).loop_id for line in out.read_text().splitlines()] == ["lp_w_link_0"]
    deeper = tmp_path / "new" / "dir" / "cal.jsonl"  # its folders are made, as the other commands' outputs
    assert _rsu("replay", "--actuations", str(src), "--out", str(deeper)).returncode == 0 and deeper.is_file()
    bad = _rsu("replay", "--actuations", str(src), "--out", str(tmp_path))
    assert bad.returncode == 2 and f"error: --out {tmp_path}: is a directory" in bad.stderr


def test_cli_keeps_the_good_actuations_of_a_mixed_file(tmp_path: Path) -> None:
    src = tmp_path / "mixed.jsonl"
    src.write_text("\n".join(encode(a).decode() for a in (
        _act("lp_e_link_1", T_NS), _act("lp_e_link_0", 9_223_372_036_854_775_800), _act("lp_w_link_0", T_NS + 1),
        _act("lp_w_link_0", T_NS + 1))) + "\n")
    out = tmp_path / "out.jsonl"
    proc = _rsu("replay", "--actuations", str(src), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert (f"{src}:2: CalibrationMessage.sent_at_ns: Input should be less than or equal to 9223372036854775807 "
            "(got 9223372036859775800) [rejected]") in proc.stderr
    assert f"{src}:4: actuation of loop 'lp_w_link_0' at {T_NS + 1}: already seen at {src}:3 [duplicate]" in (
        proc.stderr)
    assert "4 actuations read, 2 skipped inputs" in proc.stderr
    assert [decode_calibration(line.encode()).loop_id for line in out.read_text().splitlines()] == [
        "lp_e_link_1", "lp_w_link_0"]


@pytest.mark.parametrize("latency", ["inf", "-inf", "nan", "1e300", "3600000.5", "-1"])
def test_cli_latency_must_be_finite_and_bounded(tmp_path: Path, latency: str) -> None:
    src = tmp_path / "act.jsonl"
    src.write_text(encode(_act("lp_e_link_1", T_NS)).decode() + "\n")
    proc = _rsu("replay", "--actuations", str(src), "--out", str(tmp_path / "o.jsonl"), "--latency-ms", latency)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert f"error: --latency-ms: must be a finite number of milliseconds in [0, 3600000], got {float(latency)}\n" in (
        proc.stderr)


def test_cli_from_sumo_instant_output(tmp_path: Path) -> None:
    src = tmp_path / "inst.out.xml"
    src.write_text("""<instantE1>
  <instantOut id="lp_e_link_2" time="12.5" state="enter" vehID="a" speed="13.9" length="5"/>
  <instantOut id="lp_e_link_2" time="12.9" state="leave" vehID="a" speed="13.9" length="5"/>
  <instantOut id="e1_unknown" time="13" state="enter" vehID="b" speed="13.9" length="5"/>
</instantE1>""")
    out = tmp_path / "cal.jsonl"
    proc = _rsu("replay", "--sumo-instant", str(src), "--out", str(out), "--epoch-ns", str(T_NS), "--speed-trap")
    assert proc.returncode == 0, proc.stderr
    assert "[unknown_loop]" in proc.stderr and f"{src}:4" in proc.stderr
    (msg,) = [decode_calibration(line.encode()) for line in out.read_text().splitlines()]
    assert msg.actuate_time_ns == T_NS + 12_500_000_000 and msg.off_time_ns == T_NS + 12_900_000_000
    assert msg.occupancy_s == pytest.approx(0.4) and msg.speed_mps == pytest.approx(13.9)
    assert (msg.rsu_id, msg.sender_id, msg.seq) == ("rsu_I1", "rsu_I1", 0)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "exactly one of --sumo-instant FILE and --actuations FILE"),
        (["--actuations", "a.jsonl", "--sumo-instant", "b.xml"], "exactly one of"),
        (["--actuations", "missing.jsonl"], "missing.jsonl: cannot read"),
        (["--actuations", "ALLBAD"], "no valid actuation in the input (1 skipped)"),
        (["--actuations", "ALLBAD", "--rsu", "rsu_X"], "--rsu: unknown RSU 'rsu_X'"),
    ],
)
def test_cli_errors_exit_2(tmp_path: Path, args: list[str], message: str) -> None:
    allbad = tmp_path / "allbad.jsonl"
    allbad.write_text("nope\n")
    args = [str(allbad) if a == "ALLBAD" else a for a in args]
    proc = _rsu("replay", "--out", str(tmp_path / "o.jsonl"), *args)
    assert proc.returncode == 2
    assert "error: " in proc.stderr and message in proc.stderr


def test_cli_empty_input_is_fine(tmp_path: Path) -> None:
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    out = tmp_path / "o.jsonl"
    proc = _rsu("replay", "--actuations", str(empty), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert out.read_text() == "" and "0 calibration messages" in proc.stderr
