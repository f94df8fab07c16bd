"""The RSU daemon as a real process replaying files (JSONL, a sim run, a running SUMO) on loopback: timing, bad
actuations at run time, a router restart mid-run."""

from __future__ import annotations

import itertools
import json
import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from protocol.detector import LoopActuation
from road_db.formats.json import save_road_db
from road_db.formats.sumo import import_sumo
from rsu.daemon import RsuDaemon
from rsu.detector_files import SourcedActuation
from rsu.settings import load_settings
from rsu.sources import ReplaySource
from tests.conftest import REPO, free_tcp_port
from tests.rsu.daemon_procs import (
    INDEX,
    MS,
    MY_LOOPS,
    RSU,
    Listener,
    S,
    actuation,
    client_config,
    query_status,
    start,
    start_router,
    start_rsu,
    write_jsonl,
)
from tests.rsu.test_sources import make_sumo_world, start_sumo

# --- file replay in real time ------------------------------------------------------------------------------------


def _jsonl_of(tmp_path: Path, offsets_ms: list[int]) -> tuple[list[LoopActuation], Path]:
    """A JSONL file of one actuation on each of the first loops, ``offsets_ms`` apart in file time."""
    t_file = 1_500_000_000_000_000_000
    acts = [actuation(MY_LOOPS[i], t_file + off * MS) for i, off in enumerate(offsets_ms)]
    path = tmp_path / "acts.jsonl"
    write_jsonl(path, acts)
    return acts, path


def test_jsonl_replay_in_real_time(tmp_path: Path) -> None:
    offsets_ms = [0, 250, 400, 1000]
    acts, path = _jsonl_of(tmp_path, offsets_ms)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(endpoint)
    try:
        with zenoh.open(client_config(endpoint)) as session:
            listener = Listener(session)
            epoch = time.time_ns() + 2_500 * MS
            rsu = start_rsu(endpoint, "--source", "jsonl", "--path", str(path), "--epoch-ns", str(epoch),
                            "--exit-at-end")
            got = listener.wait(len(acts), timeout_s=10)
            rc = rsu.popen.wait(timeout=10)  # --exit-at-end: stops by itself once delivered
    finally:
        router.stop()
    assert rc == 0, rsu.lines
    assert [r.msg.actuate_time_ns for r in got] == [epoch + off * MS for off in offsets_ms]
    assert [r.msg.loop_id for r in got] == MY_LOOPS[:4]
    lateness_ms = [(r.t_ns - r.msg.actuate_time_ns) / 1e6 for r in got]
    assert all(0 <= x < 40 for x in lateness_ms), lateness_ms


# --- bad actuations at run time: counted, never fatal ------------------------------------------------------------


def test_a_replayed_time_mapped_before_1970_is_counted_and_the_replay_goes_on(tmp_path: Path) -> None:
    """The reviewer's case: ``--epoch-ns 0 --file-t0-ns 5e9`` maps an actuation at 1 s to -4 s. It used to reach the
    calibration builder unvalidated and end the daemon (exit 2, mid-run); now it is one ``rejected_bad_time``."""
    acts = [actuation(MY_LOOPS[0], 1 * S, 1 * S + 200 * MS), actuation(MY_LOOPS[1], 6 * S, 6 * S + 300 * MS),
            actuation(MY_LOOPS[2], 7 * S)]
    path = tmp_path / "ok.jsonl"
    write_jsonl(path, acts)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(endpoint)
    try:
        with zenoh.open(client_config(endpoint)) as session:
            listener = Listener(session)
            rsu = start_rsu(endpoint, "--source", "jsonl", "--path", str(path), "--asap", "--epoch-ns", "0",
                            "--file-t0-ns", "5000000000")
            got = listener.wait(2, timeout_s=10)
            status = query_status(session, until=lambda hb: "source_done" in hb.flags)
            time.sleep(0.3)
            alive = rsu.popen.poll() is None
            rc = rsu.stop(signal.SIGINT)
    finally:
        router.stop()
    log = "".join(rsu.lines)
    assert alive and rc == 0, log
    assert [(r.msg.loop_id, r.msg.actuate_time_ns, r.msg.off_time_ns) for r in listener.got] == [
        (MY_LOOPS[1], 1 * S, 1 * S + 300 * MS), (MY_LOOPS[2], 2 * S, None)]
    assert len(got) == 2
    assert status.counters["rejected_bad_time"] == 1
    assert status.counters["messages_sent"] == 2 and status.counters["rejected_calibration"] == 0
    assert (f"{path}:1: on the epoch 0 (file time 5000000000, speed 1): LoopActuation.on_time_ns: -4000000000 is "
            "not a UTC ns time (0 to 9223372036854775807) [bad_time]") in log
    assert "Traceback" not in log and "error:" not in log


def test_an_actuation_that_gives_no_valid_calibration_is_counted_and_dropped(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Last line of defence: an actuation no source should let through (built unvalidated here, a time before
    1970) passes hygiene, then fails the calibration message's validation: ``rejected_calibration``, one log line,
    and the daemon publishes the good actuations around it and ends normally."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    settings = load_settings(None, {"rsu_id": RSU, "zenoh": {"connect": [endpoint]},
                                    "source": {"exit_at_end": True}})
    t = 1_700_000_000 * S
    bad = LoopActuation.model_construct(sender_id="card", seq=0, sent_at_ns=-5, rsu_id=RSU, loop_id=MY_LOOPS[1],
                                        on_time_ns=-5)
    good = [actuation(MY_LOOPS[0], t), actuation(MY_LOOPS[2], t + S)]
    source = ReplaySource("jsonl", [SourcedActuation("f:1", good[0]), SourcedActuation("f:2", bad),
                                    SourcedActuation("f:3", good[1])], rsu_id=RSU, realtime=False)
    daemon = RsuDaemon(settings, INDEX, MY_LOOPS, source)
    router = start_router(endpoint)
    result: list[int] = []
    failure: list[BaseException] = []

    def run() -> None:
        try:
            result.append(daemon.run(threading.Event()))
        except BaseException as exc:
            failure.append(exc)

    try:
        with zenoh.open(client_config(endpoint)) as session, caplog.at_level(logging.WARNING, "rsu.daemon"):
            listener = Listener(session)
            thread = threading.Thread(target=run, daemon=True)
            thread.start()
            thread.join(timeout=20)  # exit_at_end: returns once the replay is delivered
            got = listener.wait(2, timeout_s=5)
    finally:
        router.stop()
    assert not failure, failure
    assert result == [0]
    assert [(r.msg.loop_id, r.msg.actuate_time_ns) for r in got] == [(MY_LOOPS[0], t), (MY_LOOPS[2], t + S)]
    assert daemon.counters["rejected_calibration"] == 1 and daemon.counters["messages_sent"] == 2
    [line] = [r.getMessage() for r in caplog.records if "[rejected_calibration]" in r.getMessage()]
    assert line == (f"actuation of loop {MY_LOOPS[1]!r} at -5: no calibration: CalibrationMessage.actuate_time_ns: "
                    "Input should be greater than or equal to 0 (got -5) [rejected_calibration]")


# --- router outage -----------------------------------------------------------------------------------------------


def test_router_restart_mid_run_loses_nothing(tmp_path: Path) -> None:
    """Kill the router, start a new one on the same port: calibrations of actuations during the outage are held and
    delivered once the router and the subscriber are back; the status queryable answers again."""
    offsets_ms = [0, 1_200, 1_700, 5_000]  # the router is down from 0.5 s to ~3 s after the epoch
    acts, path = _jsonl_of(tmp_path, offsets_ms)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(endpoint)
    try:
        with zenoh.open(client_config(endpoint)) as session:
            listener = Listener(session)
            epoch = time.time_ns() + 2_000 * MS
            rsu = start_rsu(endpoint, "--source", "jsonl", "--path", str(path), "--epoch-ns", str(epoch),
                            env={"CVIS_RSU_DELIVERY__RECONNECT_SETTLE_S": "0.3"})
            assert len(listener.wait(1, timeout_s=5)) == 1
            time.sleep(max(0.0, (epoch + 500 * MS - time.time_ns()) / 1e9))
            router.stop(signal.SIGKILL)
            time.sleep(max(0.0, (epoch + 2_200 * MS - time.time_ns()) / 1e9))
            router = start_router(endpoint)
            back_ns = time.time_ns()  # the new router printed its line (it listens a little earlier)
            got = listener.wait(len(acts), timeout_s=8)
            status = query_status(session)
            rsu_rc = rsu.stop(signal.SIGINT)
    finally:
        router.stop()
    assert [r.msg.actuate_time_ns for r in got] == [epoch + off * MS for off in offsets_ms]
    late_ms = [(r.t_ns - r.msg.actuate_time_ns) / 1e6 for r in got]
    assert late_ms[0] < 40  # before the outage: at once
    # during the outage: held, then sent once the link is back and has settled (0.3 s)
    for r in got[1:3]:
        assert back_ns - 500 * MS <= r.t_ns < back_ns + 2_000 * MS, (r.t_ns - back_ns) / 1e6
        assert r.t_ns - r.msg.actuate_time_ns > 800 * MS  # not before the router was back
    if back_ns + 800 * MS < got[3].msg.actuate_time_ns:  # well after the outage (unless the router came back late)
        assert late_ms[3] < 40, late_ms
    assert status.counters["messages_sent"] == 4
    assert status.counters["calibrations_held"] >= 2
    assert status.counters["router_reconnects"] == 1
    assert status.counters["calibrations_expired"] == 0
    assert rsu_rc == 0
    assert "zenoh link lost" in "".join(rsu.lines)


# --- live SUMO -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sumo_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sumo_world(tmp_path_factory.mktemp("traci"))


@pytest.mark.sumo
def test_daemon_calibrates_from_a_running_sumo(sumo_world: Path) -> None:
    """``--source traci``: the daemon steps SUMO, one calibration per vehicle over the loop."""
    db = import_sumo(sumo_world / "grid.net.xml", sumo_world / "det.add.xml")
    rsu_id = next(lp.rsu_id for lp in db.loops if lp.id == "loopA")
    db_path = sumo_world / "grid.db.json"
    save_road_db(db, db_path)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    port = free_tcp_port()
    router = start_router(endpoint)
    sumo = start_sumo(sumo_world, port)
    try:
        with zenoh.open(client_config(endpoint)) as session:
            listener = Listener(session)
            rsu = start(["rsu", "run", "--rsu-id", rsu_id, "--connect", endpoint, "--road-db", str(db_path),
                         "--source", "traci", "--traci-port", str(port), "--asap", "--exit-at-end"],
                        f"rsu {rsu_id} running")
            rc = rsu.popen.wait(timeout=30)
            got = listener.wait(5, timeout_s=5)
    finally:
        router.stop()
        sumo.wait(timeout=30)
    assert rc == 0, rsu.lines
    assert len(got) == 5 and {r.msg.loop_id for r in got} == {"loopA"}
    gaps_s = [(b.msg.actuate_time_ns - a.msg.actuate_time_ns) / 1e9 for a, b in itertools.pairwise(got)]
    assert all(1.5 < g < 2.5 for g in gaps_s), gaps_s  # one car every 2 s


# --- a sim run -------------------------------------------------------------------------------------------------


def test_sim_run_replayed_on_a_common_epoch(tmp_path: Path) -> None:
    """``cvis sim run`` writes a run directory; ``--source sim`` replays its actuations with the run's time 0 at
    ``--epoch-ns`` (here as fast as possible): one calibration per actuation of this RSU, times shifted exactly."""
    run_dir = tmp_path / "run"
    sim = subprocess.run([sys.executable, "-m", "cvis", "sim", "run", "--scenario", "platoon", "--out", str(run_dir),
                          "--duration", "40", "-q"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert sim.returncode == 0, sim.stderr
    t0 = json.loads((run_dir / "summary.json").read_text())["t0_ns"]
    acts = [LoopActuation.model_validate_json(line) for line in (run_dir / "actuations.jsonl").read_text().split()]
    mine = sorted((a for a in acts if a.rsu_id == RSU), key=lambda a: a.on_time_ns)
    assert len(mine) >= 2
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(endpoint)
    try:
        with zenoh.open(client_config(endpoint)) as session:
            listener = Listener(session)
            epoch = time.time_ns()
            rsu = start_rsu(endpoint, "--source", "sim", "--path", str(run_dir), "--epoch-ns", str(epoch), "--asap",
                            "--exit-at-end")
            rc = rsu.popen.wait(timeout=20)
            got = listener.wait(len(mine), timeout_s=5)
    finally:
        router.stop()
    assert rc == 0, rsu.lines
    assert [(r.msg.loop_id, r.msg.actuate_time_ns) for r in got] == [
        (a.loop_id, epoch + a.on_time_ns - t0) for a in mine]
