"""The RSU daemon as a real process (``python -m cvis rsu run``) behind a real ``cvis router`` on loopback.

A test-side zenoh client publishes LoopActuations on the detector keys, subscribes to the calibration keys and
queries the status queryable; file replays are checked for timing; signals and a router restart for robustness.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher, is_matching
from protocol.calibration import CalibrationMessage
from protocol.codec import decode_calibration, decode_heartbeat, encode
from protocol.detector import LoopActuation
from protocol.keys import (
    DETECTOR_QOS,
    alive_key,
    calibration_all_selector,
    detector_key,
    status_key,
)
from protocol.status import Heartbeat
from road_db import default_db_path
from road_db.formats.json import load_road_db, save_road_db
from road_db.formats.sumo import import_sumo
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from rsu.daemon import RsuDaemon
from rsu.detector_files import SourcedActuation
from rsu.settings import SettingsError, load_settings
from rsu.sources import ReplaySource
from tests.conftest import REPO, free_tcp_port
from tests.processes import Proc, heartbeats
from tests.rsu.test_sources import make_sumo_world, start_sumo

MS = 1_000_000
S = 1_000_000_000
RSU = "rsu_I1"
INDEX = RoadIndex.build(load_road_db(default_db_path()))
MY_LOOPS = list(INDEX.rsu(RSU).loop_ids)
OTHER_LOOP = INDEX.rsu("rsu_I2").loop_ids[0]


def start(args: list[str], ready: str, env: dict[str, str] | None = None) -> Proc:
    proc = Proc(subprocess.Popen([sys.executable, "-m", "cvis", *args], stderr=subprocess.PIPE, text=True,
                                 cwd=REPO, env=None if env is None else {**os.environ, **env}))
    try:
        proc.wait_for(ready)
    except BaseException:
        proc.stop(signal.SIGKILL)
        raise
    return proc


def start_router(endpoint: str) -> Proc:
    return start(["router", "--listen", endpoint], "listening on")


def start_rsu(endpoint: str, *args: str, env: dict[str, str] | None = None) -> Proc:
    return start(["rsu", "run", "--rsu-id", RSU, "--connect", endpoint, *args], f"rsu {RSU} running", env)


def client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh_config(ZenohSettings(mode="client", connect=[endpoint]))
    conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500,
                                                   "period_increase_factor": 2}))
    return conf


@dataclass
class Received:
    t_ns: int
    key: str
    msg: CalibrationMessage


class Listener:
    """Calibrations seen by the test client (copied out of the callback, decoded later)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._raw: list[tuple[int, str, bytes]] = []
        self.sub = session.declare_subscriber(calibration_all_selector(), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self._raw.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    @property
    def got(self) -> list[Received]:
        return [Received(t, k, decode_calibration(p)) for t, k, p in list(self._raw)]

    def wait(self, n: int, timeout_s: float = 10.0) -> list[Received]:
        deadline = time.monotonic() + timeout_s
        while len(self._raw) < n and time.monotonic() < deadline:
            time.sleep(0.005)
        return self.got


def query_status(session: zenoh.Session, timeout_s: float = 10.0,
                 until: Callable[[Heartbeat], bool] = lambda hb: True) -> Heartbeat:
    """Ask the status queryable until it answers (and ``until`` holds): declarations take a moment to route."""
    deadline = time.monotonic() + timeout_s
    last: Heartbeat | None = None
    while time.monotonic() < deadline:
        for rep in session.get(status_key("rsu", RSU), timeout=1.0):
            if rep.ok is not None:
                last = decode_heartbeat(rep.ok.payload.to_bytes())
        if last is not None and until(last):
            return last
        time.sleep(0.05)
    raise AssertionError(f"no (satisfying) status reply after {timeout_s} s; last {last}")


def actuation(loop: str, on_ns: int, off_ns: int | None = None, rsu: str = RSU) -> LoopActuation:
    return LoopActuation(sender_id="card", seq=0, sent_at_ns=on_ns, rsu_id=rsu, loop_id=loop, on_time_ns=on_ns,
                         off_time_ns=off_ns, occupancy_s=None if off_ns is None else (off_ns - on_ns) / 1e9)


def expected(act: LoopActuation, got: CalibrationMessage) -> CalibrationMessage:
    """What the daemon must have sent for ``act`` (its seq and sent_at are the daemon's)."""
    return build_calibration(INDEX, act, sender_id=RSU, seq=got.seq, sent_at_ns=got.sent_at_ns)


# --- live feed -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live() -> Iterator[tuple[str, Proc]]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(endpoint)
    rsu = start_rsu(endpoint, "--debounce-ms", "20", "--max-skew-s", "2")
    try:
        yield endpoint, rsu
    finally:
        rsu.stop()
        router.stop()


def test_live_feed_every_valid_actuation_gives_exactly_one_calibration(live: tuple[str, Proc]) -> None:
    endpoint, rsu = live
    with zenoh.open(client_config(endpoint)) as session:
        listener = Listener(session)
        pubs = {loop: declare_publisher(session, detector_key(RSU, loop), DETECTOR_QOS)
                for loop in (*MY_LOOPS[:4], OTHER_LOOP)}
        deadline = time.monotonic() + 10
        while not all(is_matching(p) for p in pubs.values()):
            assert time.monotonic() < deadline, "the RSU's detector subscriber never matched"
            time.sleep(0.01)
        before = query_status(session)
        now = time.time_ns()
        valid = [
            actuation(MY_LOOPS[0], now, now + 3 * MS),
            actuation(MY_LOOPS[1], now + 1 * MS, now + 180 * MS),
            actuation(MY_LOOPS[2], now - 500 * MS),
            actuation(MY_LOOPS[3], now + 2 * MS),
            actuation(MY_LOOPS[0], now + 900 * MS, now + 1_100 * MS),  # a second vehicle on loop 0
        ]
        chatter = actuation(MY_LOOPS[0], now + 10 * MS, now + 150 * MS)  # 7 ms after the off of valid[0]
        foreign = actuation(OTHER_LOOP, now)  # rsu_I2's loop, sent to rsu_I1
        far = actuation(MY_LOOPS[2], now + 10 * S)
        duplicate = valid[1]
        for a in (valid[0], chatter, valid[1], valid[2], valid[3], foreign, far, duplicate, valid[4]):
            pubs[a.loop_id].put(encode(a))
        pubs[MY_LOOPS[1]].put(b'{"type": "loop_actuation"')  # truncated JSON
        pubs[MY_LOOPS[1]].put(encode(actuation(MY_LOOPS[2], now + 5 * MS)))  # payload loop != key loop
        got = listener.wait(len(valid))
        time.sleep(0.3)  # anything extra would have arrived by now
        got = listener.got
        status = query_status(session, until=lambda hb: hb.counters["actuations_seen"]
                              - before.counters["actuations_seen"] >= 9)
    assert len(got) == len(valid), [r.msg.loop_id for r in got]
    by_key = {(r.msg.loop_id, r.msg.actuate_time_ns): r for r in got}
    for a in valid:
        r = by_key[(a.loop_id, a.on_time_ns)]
        assert r.msg == expected(a, r.msg)
        assert r.key == f"cvis/v1/calibration/{r.msg.section_id}/{a.loop_id}"
        assert 0 <= r.t_ns - r.msg.sent_at_ns < 500 * MS
    seqs = [r.msg.seq for r in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert seqs[0] > 1_600_000_000_000_000  # time-derived base (us since the epoch): monotonic across restarts
    delta = {k: status.counters[k] - before.counters.get(k, 0) for k in status.counters}
    assert delta["actuations_seen"] == 9
    assert delta["messages_sent"] == 5
    assert delta["actuations_accepted"] == 5
    assert delta["merged_chatter"] == 1
    assert delta["rejected_foreign_loop"] == 1
    assert delta["rejected_time_skew"] == 1
    assert delta["rejected_duplicate"] == 1
    assert delta["rejected_bad_payload"] == 1
    assert delta["rejected_key_mismatch"] == 1
    assert delta["calibrations_expired"] == delta["publish_errors"] == delta.get("queue_overflow", 0) == 0
    assert status.role == "rsu" and status.daemon_id == RSU and status.uptime_s > 0
    assert status.seq > before.seq
    log = "".join(rsu.lines)
    assert "not a loop of RSU 'rsu_I1' [foreign_loop]" in log
    assert "from the RSU clock (limit 2 s) [time_skew]" in log
    assert "[bad_payload]" in log and "[key_mismatch]" in log


def test_liveliness_token_and_status_flags(live: tuple[str, Proc]) -> None:
    endpoint, _ = live
    with zenoh.open(client_config(endpoint)) as session:
        deadline = time.monotonic() + 10
        keys: list[str] = []
        while not keys and time.monotonic() < deadline:
            keys = [str(r.ok.key_expr) for r in session.liveliness().get(alive_key("rsu", RSU), timeout=1.0)
                    if r.ok is not None]
        status = query_status(session)
    assert keys == [alive_key("rsu", RSU)]
    assert "no_router" not in status.flags and "source_done" not in status.flags
    assert status.software_version is not None


def test_a_calibration_waits_for_its_first_subscriber(live: tuple[str, Proc]) -> None:
    """Nobody listens to the loop yet: the calibration is held (up to hold_max_age_s), not lost."""
    endpoint, _ = live
    with zenoh.open(client_config(endpoint)) as detector, zenoh.open(client_config(endpoint)) as obu:
        before = query_status(detector)
        pub = declare_publisher(detector, detector_key(RSU, MY_LOOPS[5]), DETECTOR_QOS)
        while not is_matching(pub):
            time.sleep(0.01)
        now = time.time_ns()
        a = actuation(MY_LOOPS[5], now)
        pub.put(encode(a))
        held = query_status(detector, until=lambda hb: hb.counters["calibrations_held"]
                            > before.counters["calibrations_held"])
        assert "holding" in held.flags
        time.sleep(0.5)
        listener = Listener(obu)
        got = listener.wait(1)
        after = query_status(detector)
    assert [r.msg for r in got] == [expected(a, got[0].msg)]
    assert got[0].t_ns - now > 500 * MS
    assert after.counters["messages_sent"] - before.counters["messages_sent"] == 1
    assert "holding" not in after.flags


def test_a_burst_sent_at_once_is_not_counted_as_held(live: tuple[str, Proc]) -> None:
    """``calibrations_held`` counts calibrations that had to wait (no router, settling, nobody listening), not the
    ones queued behind another of the same loop in one turn and sent with it (it used to count those)."""
    endpoint, _ = live
    loop = MY_LOOPS[7]
    with zenoh.open(client_config(endpoint)) as detector, zenoh.open(client_config(endpoint)) as obu:
        listener = Listener(obu)
        pub = declare_publisher(detector, detector_key(RSU, loop), DETECTOR_QOS)
        while not is_matching(pub):
            time.sleep(0.01)
        time.sleep(0.5)  # the listener's subscription reaches the RSU's publisher
        before = query_status(detector)
        now = time.time_ns()
        burst = [actuation(loop, now - 1_200 * MS + i * 40 * MS, now - 1_190 * MS + i * 40 * MS) for i in range(30)]
        for a in burst:  # faster than the RSU's turns: several arrive in one poll
            pub.put(encode(a))
        got = listener.wait(len(burst))
        after = query_status(detector, until=lambda hb: hb.counters["messages_sent"]
                             >= before.counters["messages_sent"] + len(burst))
    assert [r.msg.actuate_time_ns for r in got] == [a.on_time_ns for a in burst]
    assert after.counters["calibrations_held"] == before.counters["calibrations_held"]


# --- lifecycle -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_the_daemon_cleanly_and_quickly(sig: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(endpoint)
    try:
        rsu = start_rsu(endpoint)
        with zenoh.open(client_config(endpoint)) as session:
            sub = session.liveliness().declare_subscriber(alive_key("rsu", RSU), history=True)
            deadline = time.monotonic() + 10
            first = None
            while first is None and time.monotonic() < deadline:
                first = sub.try_recv()
                time.sleep(0.01)
            assert first is not None and first.kind == zenoh.SampleKind.PUT
            t0 = time.monotonic()
            rc = rsu.stop(sig)
            elapsed_s = time.monotonic() - t0
            gone = None
            deadline = time.monotonic() + 5
            while gone is None and time.monotonic() < deadline:
                gone = sub.try_recv()
                time.sleep(0.01)
    finally:
        router.stop()
    assert rc == 0, rsu.lines
    assert elapsed_s < 2.0
    assert gone is not None and gone.kind == zenoh.SampleKind.DELETE  # the token was undeclared


def _heartbeats(session: zenoh.Session) -> list[tuple[str, Heartbeat]]:
    return heartbeats(session, "rsu", RSU)


def test_two_rsus_with_one_id_both_raise_id_conflict_until_one_stops() -> None:
    """Both would publish every calibration of the loops twice, under one sender: each flags and logs it."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = {"CVIS_RSU_ID_CHECK_S": "0.2"}
    router = start_router(endpoint)
    first = second = None
    try:
        first = start_rsu(endpoint, env=env)
        second = start_rsu(endpoint, env=env)
        with zenoh.open(client_config(endpoint)) as session:
            deadline = time.monotonic() + 15
            beats = _heartbeats(session)
            while not (len(beats) == 2 and all("id_conflict" in hb.flags for _, hb in beats)):
                assert time.monotonic() < deadline, beats
                time.sleep(0.1)
                beats = _heartbeats(session)
            assert all(hb.counters["id_conflict_replies"] >= 1 for _, hb in beats)
            zids = {z for z, _ in beats}
            assert len(zids) == 2
            for proc in (first, second):  # each names the other's session
                line = proc.wait_for("another daemon answers as rsu 'rsu_I1'")
                assert "ERROR" in line and any(z in line for z in zids)
            assert second.stop() == 0
            deadline = time.monotonic() + 15
            while not ((beats := _heartbeats(session)) and len(beats) == 1 and "id_conflict" not in beats[0][1].flags):
                assert time.monotonic() < deadline, beats
                time.sleep(0.1)
            first.wait_for("is gone")
    finally:
        for proc in (first, second):
            if proc is not None:
                proc.stop()
        router.stop()


def test_one_rsu_alone_raises_no_id_conflict(live: tuple[str, Proc]) -> None:
    """Its own status queryable does not count: the check asks other sessions only."""
    endpoint, rsu = live
    with zenoh.open(client_config(endpoint)) as session:
        status = query_status(session)
    assert "id_conflict" not in status.flags and status.counters["id_conflict_replies"] == 0
    assert not any("another daemon answers" in line for line in rsu.lines)


def test_the_daemon_waits_for_a_router_that_starts_later() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    rsu = Proc(subprocess.Popen([sys.executable, "-m", "cvis", "rsu", "run", "--rsu-id", RSU, "--connect", endpoint],
                                stderr=subprocess.PIPE, text=True, cwd=REPO))
    router: Proc | None = None
    try:
        rsu.wait_for("retrying")
        router = start_router(endpoint)
        rsu.wait_for(f"rsu {RSU} running", timeout_s=10)
        with zenoh.open(client_config(endpoint)) as session:
            assert query_status(session).daemon_id == RSU
    finally:
        rc = rsu.stop(signal.SIGINT)
        if router is not None:
            router.stop()
    assert rc == 0


def test_invalid_settings_are_clear_errors(tmp_path: Path) -> None:
    bad = tmp_path / "rsu.toml"
    bad.write_text('rsu_id = "rsu_I1"\n[source]\nkind = "jsonl"\nspeed = -1\n')
    out = subprocess.run([sys.executable, "-m", "cvis", "rsu", "run", "--config", str(bad)], capture_output=True,
                         text=True, timeout=30, cwd=REPO)
    assert out.returncode == 2
    assert f"error: {bad}: source.speed: Input should be greater than 0" in out.stderr
    out = subprocess.run([sys.executable, "-m", "cvis", "rsu", "run", "--rsu-id", "rsu_X"], capture_output=True,
                         text=True, timeout=30, cwd=REPO)
    assert out.returncode == 2
    assert "error: settings: rsu_id: unknown RSU 'rsu_X' in the road database" in out.stderr


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cvis", *args], capture_output=True, text=True, timeout=30,
                          cwd=REPO)


@pytest.mark.parametrize(("line", "field", "message"), [
    ("stuck_on_s = inf", "hygiene.stuck_on_s", "Input should be a finite number"),
    ("silent_s = nan", "hygiene.silent_s", "Input should be a finite number"),
    ("silent_abs_s = inf", "hygiene.silent_abs_s", "Input should be a finite number"),
    ("max_skew_s = inf", "hygiene.max_skew_s", "Input should be a finite number"),
    ("stuck_on_s = 1e300", "hygiene.stuck_on_s", "Input should be less than or equal to 86400"),
    ("silent_s = 86400.5", "hygiene.silent_s", "Input should be less than or equal to 86400"),
    ("silent_abs_s = 1e12", "hygiene.silent_abs_s", "Input should be less than or equal to 86400"),
    ("max_skew_s = 1e19", "hygiene.max_skew_s", "Input should be less than or equal to 86400"),
])
def test_hygiene_durations_must_be_finite_and_bounded(tmp_path: Path, line: str, field: str, message: str) -> None:
    conf = tmp_path / "rsu.toml"
    conf.write_text(f'rsu_id = "rsu_I1"\n[hygiene]\n{line}\n')
    with pytest.raises(SettingsError) as err:
        load_settings(conf)
    assert f"{conf}: {field}: {message}" in str(err.value)
    ok = load_settings(None, {"rsu_id": RSU, "hygiene": {field.split(".")[1]: 86_400.0}})
    assert getattr(ok.hygiene, field.split(".")[1]) == 86_400.0


def test_an_infinite_threshold_on_the_command_line_is_a_clear_error() -> None:
    """Used to be an OverflowError traceback (round(inf * 1e9)) when the daemon was built."""
    out = _cli("rsu", "run", "--rsu-id", RSU, "--max-skew-s", "inf")
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert "error: settings: hygiene.max_skew_s: Input should be a finite number" in out.stderr
    out = _cli("rsu", "run", "--rsu-id", RSU, "--epoch-ns", str(2**63))
    assert out.returncode == 2 and "source.epoch_ns: Input should be less than or equal to 9223372036854775807" in (
        out.stderr)


def test_loops_must_not_be_empty_and_the_mode_is_client_or_peer(tmp_path: Path) -> None:
    conf = tmp_path / "rsu.toml"
    conf.write_text('rsu_id = "rsu_I1"\nloops = []\n')
    with pytest.raises(SettingsError, match=r"rsu\.toml: loops: an empty list: give at least one loop of the RSU, "
                       "or leave loops out for all of them"):
        load_settings(conf)
    conf.write_text('rsu_id = "rsu_I1"\n[zenoh]\nmode = "router"\n')
    with pytest.raises(SettingsError, match=r"rsu\.toml: zenoh: mode 'router': the RSU joins the zenoh network as "
                       "a 'client' or a 'peer'"):
        load_settings(conf)
    assert load_settings(conf, {"zenoh": {"mode": "peer"}}).zenoh.mode == "peer"
    out = _cli("rsu", "run", "--rsu-id", RSU, "--mode", "router")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "error: settings: zenoh: mode 'router': the RSU joins the zenoh network as a 'client' or a 'peer'" in (
        out.stderr)


def _retry_max_ms(conf: Path, overrides: dict[str, object] | None = None) -> int:
    settings = load_settings(conf, overrides)
    return int(json.loads(zenoh_config(settings.session_settings()).get_json("connect/retry"))["period_max_ms"])


def test_the_users_zenoh_reconnect_cap_is_honoured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``[zenoh] reconnect_period_max_s`` used to be overwritten by ``delivery``'s default (1 s) without a word."""
    conf = tmp_path / "rsu.toml"
    conf.write_text('rsu_id = "rsu_I1"\n')
    assert _retry_max_ms(conf) == 1000  # the default
    conf.write_text('rsu_id = "rsu_I1"\n[zenoh]\nreconnect_period_max_s = 3.0\n')
    assert _retry_max_ms(conf) == 3000
    conf.write_text('rsu_id = "rsu_I1"\n[delivery]\nreconnect_period_max_s = 2.5\n')
    assert _retry_max_ms(conf) == 2500
    conf.write_text('rsu_id = "rsu_I1"\n[zenoh]\nreconnect_period_max_s = 2.0\n'
                    '[delivery]\nreconnect_period_max_s = 2.0\n')  # both, the same value: fine
    assert _retry_max_ms(conf) == 2000
    monkeypatch.setenv("CVIS_RSU_DELIVERY__RECONNECT_PERIOD_MAX_S", "4")
    with pytest.raises(SettingsError, match=r"delivery: reconnect_period_max_s 4 but zenoh\.reconnect_period_max_s "
                       "2: the same setting, give one of them"):
        load_settings(conf)


def test_settings_precedence_cli_over_environment_over_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    conf = tmp_path / "rsu.toml"
    conf.write_text('rsu_id = "rsu_I1"\nroad_db = "db.json"\n[source]\nkind = "jsonl"\npath = "a.jsonl"\n'
                    'speed = 2.0\nlead_s = 3.0\n[zenoh]\nconnect = ["tcp/127.0.0.1:1234"]\n')
    monkeypatch.setenv("CVIS_RSU_SOURCE__SPEED", "4.0")
    monkeypatch.setenv("CVIS_RSU_SOURCE__LEAD_S", "5.0")
    monkeypatch.setenv("CVIS_RSU_HYGIENE__MAX_SKEW_S", "0.5")
    s = load_settings(conf, {"source": {"lead_s": 7.0, "epoch_ns": None}, "loops": None})
    assert (s.source.kind, s.source.speed, s.source.lead_s, s.source.epoch_ns) == ("jsonl", 4.0, 7.0, None)
    assert s.source.path == tmp_path / "a.jsonl" and s.road_db == tmp_path / "db.json"  # relative to the file
    assert s.zenoh.connect == ["tcp/127.0.0.1:1234"] and s.zenoh.mode == "client"
    assert s.hygiene.max_skew_s == 0.5 and s.hygiene.debounce_ms == 20.0
    with pytest.raises(SettingsError, match=r"rsu\.toml \(with environment .*\): source\.traci_port: "):
        load_settings(conf, {"source": {"kind": "traci", "traci_port": 0}})
    conf.write_text('rsu_id = "rsu_I1"\nsourse = 1\n')
    with pytest.raises(SettingsError, match="sourse: Extra inputs are not permitted"):
        load_settings(conf)
    conf.write_text('rsu_id = "rsu_I1\n')
    with pytest.raises(SettingsError, match="invalid TOML"):
        load_settings(conf)


def test_a_list_in_the_environment_not_in_json_names_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    """pydantic-settings' own error named no variable and did not say lists are JSON there."""
    monkeypatch.setenv("CVIS_RSU_ZENOH__CONNECT", "tcp/127.0.0.1:1")
    with pytest.raises(SettingsError, match=r"environment CVIS_RSU_ZENOH__CONNECT: .*is JSON, e\.g\. "
                       r"CVIS_RSU_ZENOH__CONNECT='\[\"tcp/127\.0\.0\.1:7447\"\]'"):
        load_settings(None, {"rsu_id": "rsu_I1"})
    monkeypatch.setenv("CVIS_RSU_ZENOH__CONNECT", '["tcp/127.0.0.1:1"]')
    assert load_settings(None, {"rsu_id": "rsu_I1"}).zenoh.connect == ["tcp/127.0.0.1:1"]


def test_the_example_config_is_valid() -> None:
    s = load_settings(REPO / "rsu" / "examples" / "rsu_I1.toml")
    assert s.rsu_id == "rsu_I1" and s.source.kind == "zenoh"


# --- file replay in real time ------------------------------------------------------------------------------------


def _write_jsonl(path: Path, acts: list[LoopActuation]) -> None:
    path.write_bytes(b"".join(encode(a) + b"\n" for a in acts))


def test_jsonl_replay_in_real_time(tmp_path: Path) -> None:
    t_file = 1_500_000_000_000_000_000
    offsets_ms = [0, 250, 400, 1000]
    acts = [actuation(MY_LOOPS[i], t_file + off * MS) for i, off in enumerate(offsets_ms)]
    path = tmp_path / "acts.jsonl"
    _write_jsonl(path, acts)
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
    _write_jsonl(path, acts)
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
    t_file = 1_500_000_000_000_000_000
    offsets_ms = [0, 1_200, 1_700, 5_000]  # the router is down from 0.5 s to ~3 s after the epoch
    acts = [actuation(MY_LOOPS[i], t_file + off * MS) for i, off in enumerate(offsets_ms)]
    path = tmp_path / "acts.jsonl"
    _write_jsonl(path, acts)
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
