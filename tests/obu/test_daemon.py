"""``cvis obu run`` as a real subprocess: a router, a sim run's CAN log replayed in real time onto a python-can
virtual bus, an RSU daemon (``cvis rsu run --source sim``) publishing the run's calibrations at their times, and
this test listening on ``cvis/v1/position/**`` and querying the OBU's queryables. Plus the settings' error
messages (in-process) and the CAN feed's timing on a virtual bus.

The sim run: one car in lane 1 of e_link (``platoon`` with one vehicle), its CAN from 4.0 s to 9.0 s of the run,
its one loop crossing (lp_e_link_1) at about 4.33 s. Both daemons map the run's ``t0_ns`` onto the same epoch.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest
import zenoh

from cvis.cli import main as cvis_main
from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher, is_matching
from obu.can_feed import CanLogFeed, first_frame_t_ns
from obu.daemon import ObuDaemon
from obu.reckoning.types import LearnedParams
from obu.settings import load_resources, load_settings
from obu.state_file import load_state, save_state
from protocol.codec import decode_heartbeat, decode_loop_actuation, decode_position_report, encode
from protocol.keys import (
    CALIBRATION_QOS,
    alive_key,
    calibration_key,
    latest_key,
    parse_position_key,
    position_all_selector,
    status_key,
)
from protocol.position import PositionReport, PositionStatus
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from tests.conftest import free_tcp_port
from tests.obu.replayed_daemon import replay_to_end
from tests.processes import Proc

REPO = Path(__file__).resolve().parents[2]
INDEX = RoadIndex.build(load_road_db(default_db_path()))
LEAD_S = 3.5
"""Wall seconds from starting the daemons to the first CAN frame (they start in about 1.5 s)."""
CAN_S = 5.0
"""Seconds of CAN in the sim run (from the car's departure at 4 s to the end at 9 s)."""
EXIT_WITHIN_S = 2.0


# --- processes -------------------------------------------------------------------------------------------------------


def spawn(args: list[str], env: dict[str, str] | None = None) -> Proc:
    return Proc(subprocess.Popen([sys.executable, "-m", "cvis", *args], stderr=subprocess.PIPE, text=True, cwd=REPO,
                                 env={**os.environ, **(env or {})}))


def start(args: list[str], ready: str, env: dict[str, str] | None = None) -> Proc:
    proc = spawn(args, env)
    try:
        proc.wait_for(ready)
    except BaseException:
        proc.kill()
        raise
    return proc


def start_router(endpoint: str) -> Proc:
    return start(["router", "--listen", endpoint], "listening on")


def client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh_config(ZenohSettings(mode="client", connect=[endpoint]))
    conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500,
                                                   "period_increase_factor": 2}))
    return conf


class Reports:
    """Position reports seen by the test (copied out of the callback, decoded later)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.raw: list[tuple[int, str, bytes]] = []
        self.sub = session.declare_subscriber(position_all_selector(), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.raw.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    def decoded(self) -> list[tuple[int, str, PositionReport]]:
        return [(t, k, decode_position_report(p)) for t, k, p in list(self.raw)]


def query_one(session: zenoh.Session, key: str) -> bytes:
    replies = list(session.get(key, timeout=3.0))
    assert len(replies) == 1, replies
    ok = replies[0].ok
    assert ok is not None, replies[0].err
    return ok.payload.to_bytes()


def wait_until(wall_ns: float) -> None:
    time.sleep(max(0.0, (wall_ns - time.time_ns()) / 1e9))


# --- the sim run -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimRun:
    path: Path
    t0_ns: int
    log: Path
    first_frame_s: float
    truth: dict[str, np.ndarray]


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> SimRun:
    out = tmp_path_factory.mktemp("sim")
    subprocess.run([sys.executable, "-m", "cvis", "sim", "run", "--scenario", "platoon", "--option", "vehicles=1",
                    "--duration", "9", "--out", str(out), "-q", "--truth-format", "npz"], check=True, cwd=REPO,
                   capture_output=True, timeout=60)
    t0 = json.loads((out / "summary.json").read_text())["t0_ns"]
    log = out / "can" / "car0.log"
    with np.load(out / "truth" / "car0.npz") as npz:
        truth = {k: npz[k] for k in ("t_ns", "front_x_m", "front_y_m")}
    return SimRun(out, t0, log, (first_frame_t_ns(log) - t0) / 1e9, truth)


def _write_config(path: Path, endpoint: str, run: SimRun, state: Path) -> None:
    path.write_text(f"""
vehicle_id = "car0"
profile = "cvis_sim_car"
report_rate_hz = 10.0
[zenoh]
connect = ["{endpoint}"]
[can]
log_file = "{run.log}"
replay = "realtime"
[state]
path = "{state.name}"
""")


# --- end to end ------------------------------------------------------------------------------------------------------


def test_obu_tracks_a_sim_drive_calibrated_by_an_rsu_and_stops_on_sigint(sim_run: SimRun, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(endpoint)
    config = tmp_path / "obu.toml"
    state = tmp_path / "state.json"
    _write_config(config, endpoint, sim_run, state)
    launch_ns = time.time_ns()
    epoch_ns = launch_ns + round((LEAD_S - sim_run.first_frame_s) * 1e9)  # what the run's t0 maps to
    offset_ns = epoch_ns - sim_run.t0_ns
    can_start_ns = launch_ns + LEAD_S * 1e9
    obu = rsu = None
    try:
        obu = spawn(["obu", "run", "--config", str(config), "--epoch-ns", str(epoch_ns)])
        rsu = spawn(["rsu", "run", "--rsu-id", "rsu_I1", "--connect", endpoint, "--source", "sim", "--path",
                     str(sim_run.path), "--epoch-ns", str(epoch_ns)])
        obu.wait_for("obu car0 running")
        rsu.wait_for("rsu rsu_I1 running")
        assert time.time_ns() < can_start_ns, "the daemons took longer to start than the lead time"
        with zenoh.open(client_config(endpoint)) as session:
            reports = Reports(session)
            # a garbage payload and a message on another loop's key, on keys the OBU listens to (all, until matched)
            bad_pub = declare_publisher(session, calibration_key("e_link", "lp_e_link_1"), CALIBRATION_QOS)
            wrong_pub = declare_publisher(session, calibration_key("e_drop", "lp_e_drop_0"), CALIBRATION_QOS)
            deadline = time.monotonic() + 5.0
            while not (is_matching(bad_pub) and is_matching(wrong_pub)) and time.monotonic() < deadline:
                time.sleep(0.01)
            bad_pub.put(b"\x00 not a calibration {")
            act = decode_loop_actuation((sim_run.path / "actuations.jsonl").read_bytes().splitlines()[0])
            stray = build_calibration(INDEX, act, sender_id="rsu_I1", seq=1, sent_at_ns=act.on_time_ns)
            wrong_pub.put(encode(stray))  # lp_e_link_1's message on lp_e_drop_0's key

            wait_until(can_start_ns + (CAN_S - 0.3) * 1e9)  # late in the drive: calibrated by now
            latest = decode_position_report(query_one(session, latest_key("car0")))
            heartbeat = decode_heartbeat(query_one(session, status_key("obu", "car0")))
            alive = list(session.liveliness().get(alive_key("obu", "car0"), timeout=3.0))
            wait_until(can_start_ns + (CAN_S + 0.3) * 1e9)
            assert obu.popen.poll() is None, "".join(obu.lines)
            rc, took_s = obu.stop_timed(signal.SIGINT)
            got = reports.decoded()
    finally:
        for p in (obu, rsu):
            if p is not None:
                p.kill()
        router.stop()
    assert rc == 0, "".join(obu.lines)
    assert took_s < EXIT_WITHIN_S, took_s

    # -- the stream: one vehicle, seq increasing, on the 100 ms grid of the CAN time base, ~10 Hz ---------------
    assert len(got) > 40, len(got)
    reps = [r for _, _, r in got]
    assert {r.vehicle_id for r in reps} == {"car0"}
    seqs = [r.seq for r in reps]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert all(r.t_ns % 100_000_000 == 0 for r in reps)
    during = [r for r in reps if can_start_ns + 0.2e9 < r.t_ns < can_start_ns + (CAN_S - 0.2) * 1e9]
    steps = {b.t_ns - a.t_ns for a, b in itertools.pairwise(during)}
    assert steps == {100_000_000}, steps  # no report missing or doubled while CAN flows
    span_s = (got[-1][0] - got[0][0]) / 1e9
    assert 8.0 < len(got) / span_s < 11.0, (len(got), span_s)
    # -- status: acquiring (off the map, key section "~") until the crossing, then tracking on e_link -------------
    statuses = [r.status for r in reps]
    assert statuses[0] is PositionStatus.ACQUIRING
    first_fix = next(i for i, r in enumerate(reps) if r.status is not PositionStatus.ACQUIRING)
    assert PositionStatus.ACQUIRING not in statuses[first_fix:]
    assert PositionStatus.TRACKING in statuses[first_fix:], statuses
    crossing_ns = act.on_time_ns + offset_ns
    assert crossing_ns < reps[first_fix].t_ns < crossing_ns + 3e9  # decided within the acquisition window
    for _, key, r in got:
        assert parse_position_key(key) == (r.section_id, "car0")
    assert {r.section_id for r in reps[first_fix:]} == {"e_link"}
    assert {r.lane_id for r in reps[first_fix:]} == {"e_link_1"}
    # -- positions near the truth (loose: accuracy is tested elsewhere) -------------------------------------------
    truth = sim_run.truth
    errors = []
    for r in reps[first_fix:]:
        if r.status is PositionStatus.LOST or r.x_m is None or r.y_m is None:
            continue
        t = float(r.t_ns - offset_ns)
        tx = np.interp(t, truth["t_ns"].astype(float), truth["front_x_m"])
        ty = np.interp(t, truth["t_ns"].astype(float), truth["front_y_m"])
        errors.append(float(np.hypot(r.x_m - tx, r.y_m - ty)))
    assert len(errors) > 10
    assert max(errors) < 2.0, max(errors)
    # -- the queryables ---------------------------------------------------------------------------------------
    assert latest.vehicle_id == "car0" and latest.section_id == "e_link"
    assert latest.status in (PositionStatus.TRACKING, PositionStatus.DEGRADED)
    assert abs(latest.t_ns - (can_start_ns + (CAN_S - 0.3) * 1e9)) < 0.5e9
    assert len(alive) == 1 and str(alive[0].ok.key_expr) == alive_key("obu", "car0")  # type: ignore[union-attr]
    c = heartbeat.counters
    assert heartbeat.daemon_id == "car0" and heartbeat.role == "obu"
    assert c["frames"] > 600 and c["samples"] > 150  # 175 frames/s, 50 samples/s; about 4.7 s of CAN by then
    assert c["calibrations_received"] == 1 and c["calibrations_accepted"] == 1
    assert c["calibrations_rejected"] == 0 and c["calibrations_ambiguous"] == 0
    assert c["bad_payloads"] == 1 and c["key_mismatches"] == 1 and c["bad_messages"] == 2
    assert c["reports_published"] > 40 and c["queue_high_water"] >= 1 and c["queue_overflow"] == 0
    assert c["can_decoder_errors"] == 0 and c["feed_send_errors"] == 0
    assert f"status_{latest.status.value}" in heartbeat.flags
    # -- the learned parameters were written at exit ----------------------------------------------------------
    saved = load_state(state, vehicle_id="car0", profile="cvis_sim_car")
    assert saved.problem is None and saved.params is not None
    assert saved.params != LearnedParams()  # the fix taught the reckoner something (sigmas at least)
    log = "".join(obu.lines)
    assert "[bad_payload]" in log and "[key_mismatch]" in log, log  # each logged, the daemon went on
    assert "Traceback" not in log, log
    assert "no start section, lane or pose: it takes the first lone crossing it hears" in log, log  # no [start]


def test_obu_reloads_its_state_survives_a_router_restart_and_stops_on_sigterm(tmp_path: Path) -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    state = tmp_path / "state.json"
    params = LearnedParams(speed_scale=1.0137, steering_offset_rad=0.0042, yaw_rate_bias_rps=-0.0011,
                           sigma_speed_scale=0.002, sigma_steering_offset_rad=0.001,
                           sigma_understeer_gradient_s2pm=0.005, sigma_yaw_rate_bias_rps=0.001)
    save_state(state, params, vehicle_id="car1", profile="cvis_sim_car", saved_at_ns=1)
    router = start_router(endpoint)
    obu = None
    try:
        # a live (virtual) bus nobody sends on: reports go on from the clock, acquiring, flagged can_timeout
        obu = start(["obu", "run", "--vehicle-id", "car1", "--connect", endpoint, "--can-interface", "virtual",
                     "--can-channel", f"silent_{port}", "--state-file", str(state)], "obu car1 running",
                    env={"CVIS_OBU_REPORT_RATE_HZ": "5"})
        with zenoh.open(client_config(endpoint)) as session:
            reports = Reports(session)
            time.sleep(1.6)
            before = reports.decoded()
            heartbeat = decode_heartbeat(query_one(session, status_key("obu", "car1")))

            router.stop()
            time.sleep(1.0)
            assert obu.popen.poll() is None, "".join(obu.lines)
            router = start_router(endpoint)
            n_before = len(reports.raw)
            deadline = time.monotonic() + 10.0
            while len(reports.raw) < n_before + 5 and time.monotonic() < deadline:
                time.sleep(0.05)
            after = reports.decoded()[n_before:]
            assert obu.popen.poll() is None, "".join(obu.lines)
            rc, took_s = obu.stop_timed(signal.SIGTERM)
    finally:
        if obu is not None:
            obu.kill()
        router.stop()
    assert rc == 0 and took_s < EXIT_WITHIN_S, (rc, took_s, "".join(obu.lines))
    # 5 Hz from the environment, reports from the clock while CAN is silent
    assert 4 <= len(before) <= 9, len(before)
    assert all(r.status is PositionStatus.ACQUIRING and "can_timeout" in r.flags for _, _, r in before)
    assert {b.t_ns - a.t_ns for (_, _, a), (_, _, b) in itertools.pairwise(before)} == {200_000_000}
    assert heartbeat.counters["state_loaded"] == 1 and heartbeat.counters["state_file_corrupt"] == 0
    assert "can_silent" in heartbeat.flags and "listening_all" in heartbeat.flags
    # the same process goes on after the router came back
    assert len(after) >= 5, "".join(obu.lines)
    assert after[0][2].seq > before[-1][2].seq
    # nothing was learned without CAN: the file still holds what was loaded (defaults would have replaced it)
    assert load_state(state, vehicle_id="car1", profile="cvis_sim_car").params == params


# --- settings errors (in-process) ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "expect"),
    [
        ('vehicle_id = "car0"\nreport_rate_hz = 0\n[can]\ninterface = "virtual"\n',
         "report_rate_hz: Input should be greater than 0"),
        ('vehicle_id = "car0"\n', "can: Field required"),
        ('vehicle_id = "car0"\ncolour = "red"\n[can]\ninterface = "virtual"\n',
         "colour: Extra inputs are not permitted"),
        ('vehicle_id = "car/0"\n[can]\ninterface = "virtual"\n', "vehicle_id: String should match pattern"),
        ('vehicle_id = "car0"\n[can]\n', "can: give can.interface (a live bus) or can.log_file (a replay)"),
        ('vehicle_id = "car0"\n[can]\ninterface = "socketcan"\nlog_file = "x.log"\n', "can: can.log_file is replayed"),
        ('vehicle_id = "car0"\n[can]\ninterface = "virtual"\n[start]\nlane_id = "e_link_1"\n',
         "start: start.lane_id needs start.section_id"),
        ('vehicle_id = "car0"\nreport_rate_hz = 100\n[can]\ninterface = "virtual"\n',
         "report_rate_hz: 100 Hz is above the CAN sample rate of profile cvis_sim_car (50 Hz"),
        ('vehicle_id = "car0"\n[can]\ninterface = "virtual"\n[start]\nsection_id = "nowhere"\n',
         "start.section_id: "),
        ('vehicle_id = "car0"\n[can]\ninterface = "virtual"\n[start]\nsection_id = "e_link"\nlane_id = "e_drop_1"\n',
         "start.lane_id: lane 'e_drop_1' is on section 'e_drop'"),
        ('vehicle_id = "car0"\n[can]\nlog_file = "missing.log"\n', "can.log_file: no such file"),
        ('vehicle_id = "car0"\nprofile = "no_such_car"\n[can]\ninterface = "virtual"\n', "profile: "),
        ('vehicle_id = "car0\n', "invalid TOML"),
    ],
)
def test_invalid_settings_exit_2_naming_file_and_field(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       body: str, expect: str) -> None:
    config = tmp_path / "obu.toml"
    config.write_text(body)
    assert cvis_main(["obu", "run", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {config}: "), err
    assert expect in err, err


def test_a_can_log_of_no_known_format_is_refused_at_start(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "frames.txt").write_text("not a log\n")
    config = tmp_path / "obu.toml"
    config.write_text('vehicle_id = "car0"\n[can]\nlog_file = "frames.txt"\n')
    assert cvis_main(["obu", "run", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {config}: can.log_file: {tmp_path / 'frames.txt'}: .txt is not a log format "
                          "python-can reads"), err


def test_environment_errors_name_the_variable(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    config = tmp_path / "obu.toml"
    config.write_text('vehicle_id = "car0"\n[can]\ninterface = "virtual"\n')
    monkeypatch.setenv("CVIS_OBU_REPORT_RATE_HZ", "-3")
    assert cvis_main(["obu", "run", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert f"error: {config} (with environment CVIS_OBU_REPORT_RATE_HZ): report_rate_hz: " in err, err


def test_settings_precedence_cli_over_environment_over_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = tmp_path / "obu.toml"
    config.write_text('vehicle_id = "car0"\nreport_rate_hz = 5.0\nprofile = "my_car.toml"\n'
                      '[can]\nlog_file = "logs/car0.log"\n[subscriptions]\ndepth = 1\n[state]\npath = "s.json"\n')
    monkeypatch.setenv("CVIS_OBU_REPORT_RATE_HZ", "20")
    monkeypatch.setenv("CVIS_OBU_SUBSCRIPTIONS__DEPTH", "3")
    s = load_settings(config, {"subscriptions": {"depth": 4, "max_distance_m": None}, "vehicle_id": None})
    assert s.vehicle_id == "car0"  # file
    assert s.report_rate_hz == 20.0  # environment over file
    assert s.subscriptions.depth == 4  # flag over environment
    assert s.can.log_file == tmp_path / "logs" / "car0.log"  # relative to the file
    assert s.state.path == tmp_path / "s.json"
    assert s.profile == str(tmp_path / "my_car.toml")
    assert s.can_channel == "obu_car0" and s.can.replay == "realtime"
    example = load_settings(REPO / "obu" / "examples" / "obu.toml")
    assert example.vehicle_id == "car0" and example.can.is_replay and example.state.path is not None


# --- the CAN feed on a virtual bus -----------------------------------------------------------------------------------


def test_can_feed_replays_a_log_in_real_time_on_the_common_clock(tmp_path: Path) -> None:
    log = tmp_path / "drive.log"
    t_log = [1_700_000_000.0 + 0.02 * i for i in range(20)]  # 0.38 s of frames
    with can.Logger(str(log)) as writer:
        for i, t in enumerate(t_log):
            writer.on_message_received(can.Message(timestamp=t, arbitration_id=0x100 + i % 3, data=bytes([i] * 8),
                                                   is_extended_id=False))
    assert first_frame_t_ns(log) == round(t_log[0] * 1e9)
    channel = f"feed_{free_tcp_port()}"
    start_ns = time.time_ns() + 200_000_000
    offset_ns = start_ns - round(t_log[0] * 1e9)
    with can.Bus(interface="virtual", channel=channel) as bus:
        feed = CanLogFeed(log, channel, offset_ns=offset_ns)
        feed.start()
        got = []
        while len(got) < len(t_log):
            msg = bus.recv(timeout=2.0)
            assert msg is not None, f"only {len(got)} frames"
            got.append((time.time_ns(), msg))
        feed.stop()
    assert feed.done and feed.counters["feed_frames_sent"] == len(t_log)
    for (wall_ns, msg), t in zip(got, t_log, strict=True):
        stamped_ns = round(msg.timestamp * 1e9)
        assert abs(stamped_ns - (round(t * 1e9) + offset_ns)) < 1_000  # the log time moved onto the common clock
        assert -1_000_000 < wall_ns - stamped_ns < 30_000_000  # and delivered at that time, not before
    assert [m.data[0] for _, m in got] == list(range(len(t_log)))


def test_can_feed_stops_at_once_while_waiting(tmp_path: Path) -> None:
    log = tmp_path / "drive.log"
    with can.Logger(str(log)) as writer:
        writer.on_message_received(can.Message(timestamp=1_700_000_000.0, arbitration_id=0x100, data=b"\x01"))
    feed = CanLogFeed(log, f"feed_{free_tcp_port()}", offset_ns=time.time_ns() + 60_000_000_000 - 1_700_000_000 * 10**9)
    feed.start()
    time.sleep(0.1)
    t0 = time.monotonic()
    feed.stop(timeout_s=2.0)
    assert time.monotonic() - t0 < 0.5 and feed.done
    assert feed.counters["feed_frames_sent"] == 0


# --- several OBUs in one process, one session (as a load-test worker hosts them) -------------------------------------


def test_two_obus_share_one_session_and_bad_frames_do_not_stop_them() -> None:
    port = free_tcp_port()
    conf = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))
    channels = {vid: f"{vid}_{port}" for vid in ("v1", "v2")}
    stop = threading.Event()
    with zenoh.open(conf) as session:
        reports = Reports(session)  # local delivery: the same session
        daemons = []
        for vid, channel in channels.items():
            settings = load_settings(None, {"vehicle_id": vid, "report_rate_hz": 5.0, "can_silence_s": 0.2,
                                            "can": {"interface": "virtual", "channel": channel}})
            index, profile = load_resources(settings)
            daemons.append(ObuDaemon(settings, session, index, profile))
        threads = [threading.Thread(target=d.run, args=(stop,), daemon=True) for d in daemons]
        for t in threads:
            t.start()
        with can.Bus(interface="virtual", channel=channels["v1"]) as bus:
            time.sleep(0.3)
            bus.send(can.Message(arbitration_id=0x100, data=b"\x01\x02\x03", is_extended_id=False))  # DLC 3 of 8
            bus.send(can.Message(arbitration_id=0x110, data=b"\xff" * 8, is_extended_id=False))  # bad checksum
            bus.send(can.Message(arbitration_id=0x7FF, data=b"\x00" * 8, is_extended_id=False))  # not ours
            time.sleep(1.0)
        beats = {vid: decode_heartbeat(query_one(session, status_key("obu", vid))) for vid in channels}
        latest = {vid: decode_position_report(query_one(session, latest_key(vid))) for vid in channels}
        t0 = time.monotonic()
        stop.set()
        for t in threads:
            t.join(timeout=EXIT_WITHIN_S)
        took_s = time.monotonic() - t0
        got = reports.decoded()
    assert not any(t.is_alive() for t in threads) and took_s < EXIT_WITHIN_S, took_s
    for vid in channels:
        mine = [r for _, k, r in got if parse_position_key(k) == (None, vid)]
        assert 4 <= len(mine) <= 8, (vid, len(mine))  # 5 Hz from the clock for about 1.1 s
        assert latest[vid].vehicle_id == vid and latest[vid].status is PositionStatus.ACQUIRING
        assert beats[vid].daemon_id == vid
    c1, c2 = beats["v1"].counters, beats["v2"].counters
    # the ID filter kept 0x7FF out; the two bad frames were seen, counted and dropped
    assert c1["frames"] == 2 and c1["can_wrong_length"] == 1 and c1["can_checksum_errors"] == 1
    assert c1["can_callback_errors"] == 0 and c1["samples"] == 0
    assert c2["frames"] == 0 and c2["can_wrong_length"] == 0  # v2's bus is its own


# --- the state file of a daemon that never ran; bad lines in a replayed log -------------------------------------


def _obu_run_failing_on_its_bus(state: Path, vehicle_id: str) -> subprocess.CompletedProcess[str]:
    """``cvis obu run`` whose CAN bus cannot be opened (a socketcan channel that does not exist)."""
    return subprocess.run([sys.executable, "-m", "cvis", "obu", "run", "--vehicle-id", vehicle_id, "--mode", "peer",
                           "--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--can-interface", "socketcan",
                           "--can-channel", "nonexist0", "--state-file", str(state)],
                          capture_output=True, text=True, cwd=REPO, timeout=60)


def test_a_daemon_that_never_ran_leaves_the_state_file_as_it_was(tmp_path: Path) -> None:
    params = LearnedParams(speed_scale=1.01, steering_offset_rad=0.006, understeer_gradient_s2pm=0.003,
                           yaw_rate_bias_rps=-0.002, sigma_speed_scale=0.001, sigma_steering_offset_rad=0.001,
                           sigma_understeer_gradient_s2pm=0.0003, sigma_yaw_rate_bias_rps=0.0001)
    # another vehicle's file: kept, byte for byte, and said so
    other = tmp_path / "car1.json"
    save_state(other, params, vehicle_id="car1", profile="cvis_sim_car", saved_at_ns=1)
    before = other.read_bytes()
    proc = _obu_run_failing_on_its_bus(other, "car0")
    assert proc.returncode == 1, proc.stderr
    assert "error: settings: can: cannot open socketcan channel nonexist0" in proc.stderr, proc.stderr
    assert f"state file {other} is kept as it is" in proc.stderr and "Traceback" not in proc.stderr
    assert other.read_bytes() == before
    # its own file: nothing was learned, nothing is written
    own = tmp_path / "car0.json"
    save_state(own, params, vehicle_id="car0", profile="cvis_sim_car", saved_at_ns=1)
    before = own.read_bytes()
    assert _obu_run_failing_on_its_bus(own, "car0").returncode == 1
    assert own.read_bytes() == before
    # no file yet: none is made with the defaults
    none = tmp_path / "none.json"
    assert _obu_run_failing_on_its_bus(none, "car0").returncode == 1
    assert not none.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["car0.json", "car1.json"]


_BAD_LINES = (b"this is garbage\n", b"(1700000000.000000) can0 100#\xff\xfe00\n",
              b"(99999999999.000000) can0 100#0000000000000000\n")
"""Garbage, a byte that is not UTF-8, a time beyond int64 ns."""


def _spoiled_copy(log: Path, out: Path, after_line: int = 500) -> int:
    """``log`` with :data:`_BAD_LINES` after its line ``after_line`` (and one at the end), at ``out``; its frames."""
    lines = log.read_bytes().splitlines(keepends=True)
    out.write_bytes(b"".join(lines[:after_line]) + b"".join(_BAD_LINES) + b"".join(lines[after_line:])
                    + _BAD_LINES[0])
    return len(lines)


@pytest.mark.parametrize("via", ["bus", "virtual"])
def test_bad_lines_in_a_replayed_log_are_skipped_counted_and_the_rest_replayed(sim_run: SimRun, tmp_path: Path,
                                                                               via: str) -> None:
    from obu.can.source import read_log_samples

    log = tmp_path / "car0.log"
    n_frames = _spoiled_copy(sim_run.log, log)
    daemon, beat = replay_to_end(log, via=via)
    c = beat.counters
    assert c["feed_bad_lines"] == 4 and c["feed_read_errors"] == 0, c
    assert c["frames"] == c["feed_frames_sent"] == n_frames, c  # every good frame, those after the bad ones too
    assert c["samples"] == len(read_log_samples(daemon.profile, sim_run.log)), c
    assert "replay_done" in beat.flags and "can_log_damaged" in beat.flags  # the counter and a flag
    assert daemon.feed is not None and daemon.feed.error is not None
    assert f"{log}:501: not a candump frame: 'this is garbage'" in daemon.feed.error


def test_cvis_obu_run_says_at_the_end_of_a_replay_what_it_skipped(sim_run: SimRun, tmp_path: Path) -> None:
    log = tmp_path / "car0.log"
    _spoiled_copy(sim_run.log, log)
    proc = subprocess.run([sys.executable, "-m", "cvis", "obu", "run", "--vehicle-id", "car0", "--mode", "peer",
                           "--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--can-log", str(log), "--replay", "fast",
                           "--exit-at-end"], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert f"warning: CAN log: 4 bad lines skipped (the first: {log}:501: not a candump frame" in proc.stderr, \
        proc.stderr
    assert f"{log}:502: not a candump frame" in proc.stderr  # each logged (the first few)
    assert "Traceback" not in proc.stderr
