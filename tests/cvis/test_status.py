"""``cvis status``: the rows from tokens and heartbeats (pure), and the command against a live RSU."""

from __future__ import annotations

import json
import subprocess
import sys

from cvis.status import NO_REPLY, TWO_ANSWER, gather, rows_table
from protocol import keys
from protocol.codec import encode
from protocol.status import Heartbeat
from tests.conftest import REPO, free_tcp_port
from tests.rsu.daemon_procs import start_router, start_rsu


def _beat(role: str, daemon_id: str, flags: tuple[str, ...] = ()) -> bytes:
    return encode(Heartbeat(sender_id=daemon_id, seq=1, sent_at_ns=1, role=role, uptime_s=5.0,
                            counters={"messages_sent": 3}, flags=flags))


def test_two_answers_for_one_id_a_silent_token_and_a_bad_payload_are_all_shown() -> None:
    alive = [keys.alive_key("rsu", "r1"), keys.alive_key("obu", "car1"), keys.alive_key("obu", "hung"), "cvis/v1/x"]
    replies = [("aa", keys.status_key("obu", "car1"), _beat("obu", "car1")),
               ("bb", keys.status_key("obu", "car1"), _beat("obu", "car1", ("id_conflict",))),
               ("cc", keys.status_key("rsu", "r1"), _beat("rsu", "r1")),
               ("dd", keys.status_key("rsu", "r2"), b"{not json")]
    rows, problems = gather(alive, replies)
    assert [(r.role, r.daemon_id, r.zid, r.notes) for r in rows] == [
        ("obu", "car1", "aa", [TWO_ANSWER]), ("obu", "car1", "bb", [TWO_ANSWER]), ("obu", "hung", None, [NO_REPLY]),
        ("rsu", "r1", "cc", [])]
    assert all(r.alive for r in rows)
    assert len(problems) == 2 and problems[0].startswith("cvis/v1/x") and "session dd" in problems[1]
    assert rows_table(rows).row_count == 4


def _status(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cvis", "status", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=60)


def test_cvis_status_lists_a_live_rsu_and_says_when_nothing_matches() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(endpoint)
    rsu = None
    try:
        rsu = start_rsu(endpoint)
        for _ in range(20):  # the queryable's declaration takes a moment to reach the router
            done = _status("--connect", endpoint, "--json", "--timeout", "1")
            if done.returncode == 0 and '"heartbeat": {' in done.stdout:
                break
        assert done.returncode == 0, done.stderr
        (row,) = [json.loads(line) for line in done.stdout.splitlines()]
        assert row["role"] == "rsu" and row["id"] == "rsu_I1" and row["alive"] and row["notes"] == []
        assert row["heartbeat"]["counters"]["id_conflict_replies"] == 0 and len(row["zid"]) == 32
        table = _status("--connect", endpoint)
        assert table.returncode == 0 and "rsu_I1" in table.stdout and "messages_sent 0" in table.stdout
        none = _status("--connect", endpoint, "--role", "obu", "--timeout", "0.5")
        assert none.returncode == 1 and "no obu found on" in none.stderr
        bad = _status("--connect", endpoint, "--id", "a/b")
        assert bad.returncode == 2 and bad.stderr.startswith("error: --id:")
    finally:
        if rsu is not None:
            rsu.stop()
        router.stop()
