"""The RSU daemon as a real process (``python -m cvis rsu run``) behind a real ``cvis router`` on loopback: the live
feed, the lifecycle, two RSUs with one ID, the settings.

A test-side zenoh client publishes LoopActuations on the detector keys, subscribes to the calibration keys and
queries the status queryable; signals for robustness.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from cvis.net import zenoh_config
from cvis.pubsub import declare_publisher, is_matching
from protocol.codec import encode
from protocol.keys import (
    DETECTOR_QOS,
    alive_key,
    detector_key,
)
from protocol.status import Heartbeat
from rsu.settings import SettingsError, load_settings
from tests.conftest import REPO, free_tcp_port
from tests.processes import Proc, heartbeats
from tests.rsu.daemon_procs import (
    MS,
    MY_LOOPS,
    OTHER_LOOP,
    RSU,
    Listener,
    S,
    actuation,
    client_config,
    expected,
    query_status,
    start_router,
    start_rsu,
)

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
