"""Detector sources: file replays paced by an injected clock, the Zenoh feed through a real router."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher, is_matching
from protocol.codec import encode
from protocol.detector import LoopActuation
from protocol.envelope import INT64_MAX
from protocol.keys import DETECTOR_QOS, detector_key
from road_db.formats.sumo import import_sumo
from rsu.detector_files import SourcedActuation
from rsu.settings import SourceSettings
from rsu.sources import (
    ReplaySource,
    SourceError,
    SourceEvent,
    TraciSource,
    ZenohFeedSource,
    open_source,
    sim_run_t0_ns,
)
from tests.conftest import free_tcp_port

T_FILE = 1_600_000_000_000_000_000
EPOCH = 1_800_000_000_000_000_000
MS = 1_000_000
S = 1_000_000_000
LOOP_RSU = {"lp_e_link_0": "rsu_I1", "lp_e_link_1": "rsu_I1", "lp_e_drop_0": "rsu_I2"}


def act(loop: str, on_ns: int, off_ns: int | None = None, rsu: str = "rsu_I1") -> LoopActuation:
    return LoopActuation(sender_id="det", seq=0, sent_at_ns=on_ns, rsu_id=rsu, loop_id=loop, on_time_ns=on_ns,
                         off_time_ns=off_ns, occupancy_s=None if off_ns is None else (off_ns - on_ns) / 1e9)


def items(*acts: LoopActuation) -> list[SourcedActuation]:
    return [SourcedActuation(f"f:{i + 1}", a) for i, a in enumerate(acts)]


def drain(src: ReplaySource, now_ns: int) -> list[SourceEvent]:
    return src.poll(now_ns, max_events=10_000)


def test_realtime_replay_emits_each_actuation_when_the_clock_reaches_it() -> None:
    src = ReplaySource("jsonl", items(
        act("lp_e_link_1", T_FILE + 500 * MS),
        act("lp_e_link_0", T_FILE, T_FILE + 250 * MS),
        act("lp_e_drop_0", T_FILE + 100 * MS, rsu="rsu_I2"),
        act("lp_e_link_0", T_FILE + 2 * S),
    ), rsu_id="rsu_I1", realtime=True, epoch_ns=EPOCH)
    assert src.counters == {"source_other_rsu": 1, "source_actuations": 3}
    src.start(None, EPOCH - S)
    assert src.next_due_ns() == EPOCH  # file t0 defaults to the first actuation
    assert drain(src, EPOCH - 1) == []
    first = drain(src, EPOCH)
    assert [(e.actuation.loop_id, e.actuation.on_time_ns, e.actuation.off_time_ns, e.received_at_ns)
            for e in first if e.actuation] == [("lp_e_link_0", EPOCH, EPOCH + 250 * MS, EPOCH)]
    assert src.next_due_ns() == EPOCH + 500 * MS
    late = drain(src, EPOCH + 700 * MS)  # the loop woke late: received now, actuation time unchanged
    assert [(e.actuation.on_time_ns, e.received_at_ns) for e in late if e.actuation] == [
        (EPOCH + 500 * MS, EPOCH + 700 * MS)]
    assert not src.done
    assert len(drain(src, EPOCH + 2 * S)) == 1
    assert src.done and src.next_due_ns() is None


def test_speed_factor_scales_times_and_occupancy_and_the_epoch_defaults_to_start_plus_lead() -> None:
    src = ReplaySource("jsonl", items(act("lp_e_link_0", T_FILE, T_FILE + 400 * MS),
                                      act("lp_e_link_1", T_FILE + 4 * S)),
                       rsu_id="rsu_I1", speed=2.0, lead_ns=300 * MS, file_t0_ns=T_FILE - S)
    src.start(None, EPOCH)
    assert src.epoch_ns == EPOCH + 300 * MS
    [e1] = drain(src, EPOCH + 300 * MS + 500 * MS)
    assert e1.actuation is not None
    assert e1.actuation.on_time_ns == EPOCH + 800 * MS  # (T_FILE - file_t0) / 2 after the epoch
    assert e1.actuation.off_time_ns == EPOCH + 1000 * MS and e1.actuation.occupancy_s == pytest.approx(0.2)
    assert drain(src, EPOCH + 2_799 * MS) == []
    assert len(drain(src, EPOCH + 2_800 * MS)) == 1


def test_as_fast_as_possible_emits_everything_at_once_on_a_virtual_clock() -> None:
    src = ReplaySource("jsonl", items(act("lp_e_link_0", T_FILE + S), act("lp_e_link_1", T_FILE)),
                       rsu_id="rsu_I1", realtime=False)
    src.start(None, EPOCH)
    events = drain(src, EPOCH)
    assert [(e.actuation.on_time_ns, e.received_at_ns, e.wall_ns) for e in events if e.actuation] == [
        (T_FILE, T_FILE, EPOCH), (T_FILE + S, T_FILE + S, EPOCH)]
    assert src.done


@pytest.mark.parametrize("realtime", [True, False])
def test_a_time_that_maps_outside_utc_ns_is_a_problem_event_and_the_replay_goes_on(realtime: bool) -> None:
    """Epoch 0 with the file's time 0 at 5 s, at half speed: an actuation at 1 s maps to -8 s (before 1970); one
    near the end of int64 maps beyond it. Each is a ``bad_time`` problem naming its line and field; the good ones
    are replayed."""
    src = ReplaySource("jsonl", items(
        act("lp_e_link_0", 1 * S, 1 * S + 300 * MS),
        act("lp_e_link_0", 6 * S, 6 * S + 300 * MS),
        act("lp_e_link_1", 7 * S),
        act("lp_e_link_1", INT64_MAX - S),
    ), rsu_id="rsu_I1", realtime=realtime, speed=0.5, epoch_ns=0, file_t0_ns=5 * S)
    src.start(None, 0)
    events = drain(src, 10**20)  # in real time, everything due by then
    problems = [e.problem for e in events if e.problem is not None]
    assert [(p.where, p.code) for p in problems] == [("f:1", "bad_time"), ("f:4", "bad_time")]
    assert "\n" not in problems[0].message
    assert "on the epoch 0 (file time 5000000000, speed 0.5)" in problems[0].message
    assert problems[0].message.endswith(
        "LoopActuation.on_time_ns: -8000000000 is not a UTC ns time (0 to 9223372036854775807)")
    assert "LoopActuation.on_time_ns: 184467440617095516" in problems[1].message  # ~ 2 * (INT64_MAX - 6 s)
    assert problems[1].message.endswith("is not a UTC ns time (0 to 9223372036854775807)")
    good = [e.actuation for e in events if e.actuation is not None]
    assert [(a.loop_id, a.on_time_ns, a.off_time_ns, a.sent_at_ns) for a in good] == [
        ("lp_e_link_0", 2 * S, 2 * S + 600 * MS, 2 * S), ("lp_e_link_1", 4 * S, None, 4 * S)]
    assert src.done


def test_file_problems_come_first_as_problem_events(tmp_path: Path) -> None:
    path = tmp_path / "acts.jsonl"
    path.write_bytes(encode(act("lp_e_link_0", T_FILE)) + b"\n{not json\n")
    src = open_source(SourceSettings(kind="jsonl", path=path, epoch_ns=EPOCH), rsu_id="rsu_I1",
                      loop_rsu=LOOP_RSU, owned_loops=["lp_e_link_0"])
    src.start(None, EPOCH)
    events = src.poll(EPOCH)
    assert events[0].problem is not None and events[0].problem.code == "bad_message"
    assert events[0].problem.where == f"{path}:2"
    assert events[1].actuation is not None and events[1].actuation.on_time_ns == EPOCH


def test_sumo_instant_file_time_zero_is_the_epoch(tmp_path: Path) -> None:
    xml = tmp_path / "det.xml"
    xml.write_text('<instantE1>\n'
                   '<instantOut id="lp_e_link_0" time="3.50" state="enter" vehID="v0" speed="10" length="5"/>\n'
                   '<instantOut id="lp_e_link_0" time="3.90" state="leave" vehID="v0" speed="10" length="5"/>\n'
                   '<instantOut id="lp_e_drop_0" time="4.00" state="enter" vehID="v1" speed="10" length="5"/>\n'
                   '</instantE1>\n')
    src = open_source(SourceSettings(kind="sumo-instant", path=xml, epoch_ns=EPOCH), rsu_id="rsu_I1",
                      loop_rsu=LOOP_RSU, owned_loops=["lp_e_link_0"])
    src.start(None, EPOCH)
    assert src.next_due_ns() == EPOCH + 3_500 * MS
    [e] = src.poll(EPOCH + 10 * S)
    assert e.actuation is not None
    assert (e.actuation.on_time_ns, e.actuation.off_time_ns) == (EPOCH + 3_500 * MS, EPOCH + 3_900 * MS)
    assert src.counters["source_other_rsu"] == 1


def test_sim_run_directory_maps_the_run_t0_onto_the_epoch(tmp_path: Path) -> None:
    t0 = 1_700_000_000_000_000_000
    (tmp_path / "summary.json").write_text(json.dumps({"t0_ns": t0, "vehicles": []}))
    (tmp_path / "actuations.jsonl").write_bytes(encode(act("lp_e_link_1", t0 + 12 * S)) + b"\n")
    src = open_source(SourceSettings(kind="sim", path=tmp_path, epoch_ns=EPOCH), rsu_id="rsu_I1",
                      loop_rsu=LOOP_RSU, owned_loops=["lp_e_link_1"])
    src.start(None, EPOCH)
    assert src.next_due_ns() == EPOCH + 12 * S  # run time 0 -> epoch, as for the OBUs replaying the same run


def test_unreadable_inputs_are_source_errors(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match=r"missing\.jsonl: cannot read"):
        open_source(SourceSettings(kind="jsonl", path=tmp_path / "missing.jsonl"), rsu_id="rsu_I1",
                    loop_rsu=LOOP_RSU, owned_loops=[])
    with pytest.raises(SourceError, match="not a sim run directory"):
        open_source(SourceSettings(kind="sim", path=tmp_path / "nope"), rsu_id="rsu_I1", loop_rsu=LOOP_RSU,
                    owned_loops=[])
    (tmp_path / "summary.json").write_text('{"t0_ns": "soon"}')
    with pytest.raises(SourceError, match="t0_ns must be an integer"):
        open_source(SourceSettings(kind="sim", path=tmp_path), rsu_id="rsu_I1", loop_rsu=LOOP_RSU, owned_loops=[])


@pytest.mark.parametrize(("summary", "message"), [
    ("[]", "not a sim run summary (a JSON object with t0_ns), got a JSON list"),
    ('"t0"', "got a JSON str"),
    ('{"t0_ns": true}', "t0_ns must be an integer in [0, 9223372036854775807] (UTC ns), got True"),
    ('{"t0_ns": false}', "got False"),
    ('{"t0_ns": 1e18}', "got 1e+18"),
    ('{"t0_ns": -1}', "got -1"),
    ('{"t0_ns": 9223372036854775808}', "got 9223372036854775808"),
    ('{"t0_ns": ' + "1" * 5000 + "}", "cannot read t0_ns"),
    (b"\xff{}", "cannot read t0_ns"),
])
def test_a_bad_sim_summary_is_a_clear_source_error(tmp_path: Path, summary: str | bytes, message: str) -> None:
    path = tmp_path / "summary.json"
    if isinstance(summary, bytes):
        path.write_bytes(summary)
    else:
        path.write_text(summary)
    with pytest.raises(SourceError) as err:
        sim_run_t0_ns(tmp_path)
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value)


def test_a_good_sim_summary_gives_its_t0(tmp_path: Path) -> None:
    (tmp_path / "summary.json").write_text('{"t0_ns": 0}')
    assert sim_run_t0_ns(tmp_path) == 0
    (tmp_path / "summary.json").write_text(json.dumps({"t0_ns": INT64_MAX}))
    assert sim_run_t0_ns(tmp_path) == INT64_MAX


# --- the zenoh feed, through a real router ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    client = ZenohSettings(mode="client", connect=[endpoint])
    with (
        zenoh.open(zenoh_config(ZenohSettings(mode="router", listen=[endpoint], connect=[]))),
        zenoh.open(zenoh_config(client)) as rsu_side,
        zenoh.open(zenoh_config(client)) as detector_side,
    ):
        yield rsu_side, detector_side


def _poll_until(src: ZenohFeedSource, n: int, timeout_s: float = 5.0) -> list[SourceEvent]:
    out: list[SourceEvent] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        out += src.poll(time.time_ns())
        time.sleep(0.005)
    return out


def test_zenoh_feed_decodes_actuations_and_reports_bad_payloads(sessions: tuple[zenoh.Session, zenoh.Session]
                                                                 ) -> None:
    rsu_side, detector_side = sessions
    src = ZenohFeedSource("rsu_I1")
    src.start(rsu_side, time.time_ns())
    try:
        with declare_publisher(detector_side, detector_key("rsu_I1", "lp_e_link_0"), DETECTOR_QOS) as pub:
            deadline = time.monotonic() + 5
            while not is_matching(pub):
                assert time.monotonic() < deadline, "the feed's subscriber never matched"
                time.sleep(0.01)
            now = time.time_ns()
            good = act("lp_e_link_0", now)
            pub.put(encode(good))
            pub.put(b"\xff\xfe")
            pub.put(encode(act("lp_e_link_1", now)))  # payload names another loop than the key
            events = _poll_until(src, 3)
    finally:
        src.close()
    assert [e.actuation for e in events[:1]] == [good]
    assert events[0].where == "cvis/v1/detector/rsu_I1/lp_e_link_0"
    assert 0 <= events[0].received_at_ns - now < 1 * S
    assert [e.problem.code for e in events[1:] if e.problem] == ["bad_payload", "key_mismatch"]


def test_zenoh_feed_counts_what_a_full_queue_drops(sessions: tuple[zenoh.Session, zenoh.Session]) -> None:
    rsu_side, detector_side = sessions
    src = ZenohFeedSource("rsu_I1", queue_size=16)
    src.start(rsu_side, time.time_ns())
    try:
        with declare_publisher(detector_side, detector_key("rsu_I1", "lp_e_link_1"), DETECTOR_QOS) as pub:
            while not is_matching(pub):
                time.sleep(0.01)
            now = time.time_ns()
            for i in range(100):
                pub.put(encode(act("lp_e_link_1", now + i * MS)))
            deadline = time.monotonic() + 5
            while src._queue.qsize() + src._overflow < 100 and time.monotonic() < deadline:
                time.sleep(0.01)
        events = src.poll(time.time_ns(), max_events=1000)
    finally:
        src.close()
    assert len(events) == 16
    assert src.counters["queue_overflow"] == 84
    assert [e.actuation.on_time_ns for e in events if e.actuation] == [now + i * MS for i in range(16)]


# --- live SUMO through TraCI -----------------------------------------------------------------------------------

SUMO_BIN = Path(sys.executable).parent
NET_ARGS = ["--grid", "--grid.number=2", "--grid.length=200", "--default.lanenumber", "1"]
DETECTORS = """<additional>
  <inductionLoop id="loopA" lane="A0A1_0" pos="30" period="60" file="det.out.xml"/>
  <instantInductionLoop id="truthA" lane="A0A1_0" pos="30" file="inst.out.xml"/>
</additional>"""
ROUTES = """<routes>
  <vType id="car" vClass="passenger" sigma="0"/>
  <route id="r0" edges="A0A1"/>
  <flow id="f0" type="car" route="r0" begin="0" end="10" period="2"/>
</routes>"""


def make_sumo_world(work: Path) -> Path:
    """A 2x2 grid with one induction loop (and an instantInductionLoop at the same place, as the truth)."""
    if not (SUMO_BIN / "sumo").exists() or not (SUMO_BIN / "netgenerate").exists():
        pytest.skip("SUMO binaries (eclipse-sumo extra) not installed")
    subprocess.run([str(SUMO_BIN / "netgenerate"), *NET_ARGS, "-o", "grid.net.xml"], cwd=work, check=True,
                   capture_output=True, timeout=60)
    (work / "det.add.xml").write_text(DETECTORS)
    (work / "r.rou.xml").write_text(ROUTES)
    return work


@pytest.fixture(scope="module")
def sumo_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sumo_world(tmp_path_factory.mktemp("traci"))


def start_sumo(work: Path, port: int) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [str(SUMO_BIN / "sumo"), "-n", "grid.net.xml", "-r", "r.rou.xml", "-a", "det.add.xml", "--step-length",
         "0.1", "--remote-port", str(port), "--no-step-log", "true", "--end", "30"],
        cwd=work, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def _traci_run(sumo_world: Path, epoch: int) -> tuple[str, list[SourceEvent], list[float]]:
    """A TraciSource on ``loopA`` of a running SUMO, polled to SUMO's end: (the loop's RSU, the events, the times
    SUMO's instant loop saw vehicles enter, s)."""
    db = import_sumo(sumo_world / "grid.net.xml", sumo_world / "det.add.xml")
    loop = next(lp for lp in db.loops if lp.id == "loopA")
    port = free_tcp_port()
    sumo = start_sumo(sumo_world, port)
    src = TraciSource("127.0.0.1", port, ["loopA"], rsu_id=loop.rsu_id, realtime=False, epoch_ns=epoch)
    events: list[SourceEvent] = []
    try:
        src.start(None, epoch)
        deadline = time.monotonic() + 30
        while not src.done and time.monotonic() < deadline:
            events += src.poll(epoch)
    finally:
        src.close()
        rc = sumo.wait(timeout=30)
    assert rc == 0 and src.done
    truth = [float(e.attrib["time"]) for e in ET.parse(sumo_world / "inst.out.xml").getroot().iter("instantOut")
             if e.attrib["state"] == "enter"]
    return loop.rsu_id, events, truth


@pytest.mark.sumo
def test_traci_source_reads_a_running_sumos_induction_loops(sumo_world: Path) -> None:
    epoch = 1_800_000_000_000_000_000
    rsu_id, events, truth = _traci_run(sumo_world, epoch)
    acts = [e.actuation for e in events if e.actuation is not None]
    ons = [a.on_time_ns for a in acts if a.off_time_ns is None]
    assert len(truth) == 5 and len(ons) == 5
    for on_ns, t_s in zip(ons, truth, strict=True):  # instantInductionLoop times are rounded to 10 ms
        assert abs((on_ns - epoch) / 1e9 - t_s) < 0.006
    offs = [a for a in acts if a.off_time_ns is not None]  # the off updates: same on time, with the off time
    assert [a.on_time_ns for a in offs] == ons
    assert all(0.2 < (a.occupancy_s or 0) < 0.6 for a in offs)  # 7 m (car + loop) at ~14 m/s
    assert {a.loop_id for a in acts} == {"loopA"} and {a.rsu_id for a in acts} == {rsu_id}


@pytest.mark.sumo
def test_traci_vehicles_whose_times_map_beyond_int64_are_problem_events(sumo_world: Path) -> None:
    """An epoch 5 s before the end of int64 ns: the vehicles over the loop before SUMO time 5 s (at 1.70 s and 3.91 s)
    are actuations, the later ones (5.77 s, ...) ``bad_time`` problems; the source runs SUMO to its end."""
    epoch = INT64_MAX - 5 * S
    _, events, truth = _traci_run(sumo_world, epoch)
    assert len(truth) == 5 and truth[1] < 4.5 < 5.5 < truth[2]
    ons = [e.actuation.on_time_ns for e in events if e.actuation is not None and e.actuation.off_time_ns is None]
    assert len(ons) == 2
    for on_ns, t_s in zip(ons, truth[:2], strict=True):
        assert abs((on_ns - epoch) / 1e9 - t_s) < 0.006
    problems = [e.problem for e in events if e.problem is not None]
    assert len(problems) == 3  # the three later vehicles, each once (not again when its exit becomes known)
    assert {(p.where, p.code) for p in problems} == {("traci:loopA", "bad_time")}
    assert "LoopActuation.on_time_ns: " in problems[0].message
    assert "is not a UTC ns time (0 to 9223372036854775807)" in problems[0].message
    assert "vehicle entering at SUMO time 5.8" in problems[0].message


def test_a_replay_with_nothing_for_this_rsu_says_so(caplog: pytest.LogCaptureFixture) -> None:
    """A file of another RSU's actuations (a wrong --rsu-id or file) used to run and exit 0 without a word."""
    src = ReplaySource("jsonl", items(act("lp_e_drop_0", T_FILE, rsu="rsu_I2")), rsu_id="rsu_I1", realtime=False)
    with caplog.at_level("INFO", logger="rsu.sources"):
        src.start(None, EPOCH)
    assert "jsonl source: no actuation for this RSU (all 1 are other RSUs')" in caplog.text
    caplog.clear()
    mixed = ReplaySource("jsonl", items(act("lp_e_link_0", T_FILE), act("lp_e_drop_0", T_FILE, rsu="rsu_I2")),
                         rsu_id="rsu_I1", realtime=False)
    with caplog.at_level("INFO", logger="rsu.sources"):
        mixed.start(None, EPOCH)
    assert "1 actuations for this RSU, 1 of other RSUs skipped" in caplog.text
