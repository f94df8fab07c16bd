"""examples/lane_neighbours.py against a real router: it lists the cars of its section per lane, ahead first."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import zenoh

from cvis.demo import router_process
from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher, is_matching
from protocol import keys
from protocol.codec import encode
from protocol.position import PositionReport, PositionStatus
from tests.conftest import free_tcp_port

REPO = Path(__file__).resolve().parents[1]


def _report(vid: str, section: str, lane: str | None, s_m: float, status: PositionStatus, seq: int) -> PositionReport:
    now = time.time_ns()
    positioned = status is not PositionStatus.ACQUIRING
    return PositionReport(sender_id=vid, seq=seq, sent_at_ns=now, vehicle_id=vid, t_ns=now, status=status,
                          section_id=section if positioned else None, lane_id=lane if positioned else None,
                          s_m=s_m if positioned else None,
                          distance_to_stop_line_m=276.6 - s_m if positioned else None)


def test_lane_neighbours_lists_the_cars_of_its_section_per_lane() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cars = [("a", "e_link", "e_link_1", 100.0, PositionStatus.TRACKING),
            ("b", "e_link", "e_link_1", 88.0, PositionStatus.DEGRADED),      # on the section, lane not lane-level
            ("c", "e_link", "e_link_2", 95.0, PositionStatus.TRACKING),
            ("d", "e_link", "e_link_0", 50.0, PositionStatus.LOST),        # no usable lane: left out
            ("e", "e_link", None, 0.0, PositionStatus.ACQUIRING),           # off the map: another key, left out
            ("f", "e_drop", "e_drop_1", 20.0, PositionStatus.TRACKING)]     # another section: not subscribed
    with router_process(endpoint):
        proc = subprocess.Popen([sys.executable, str(REPO / "examples" / "lane_neighbours.py"), "--connect",
                                 endpoint, "--section", "e_link", "--duration", "4", "--every", "0.5"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        try:
            conf = zenoh_config(ZenohSettings(mode="client", connect=[endpoint]))
            with zenoh.open(conf) as session:
                pubs: dict[str, zenoh.Publisher] = {}
                probe = declare_publisher(session, keys.position_key("e_link", "probe"), keys.POSITION_QOS)
                deadline = time.monotonic() + 30.0
                while not is_matching(probe):  # the example has subscribed (a second or more on a busy machine)
                    assert time.monotonic() < deadline and proc.poll() is None, "the example never subscribed"
                    time.sleep(0.05)
                for seq in range(25):  # 2.5 s at 10 Hz, fresh t_ns each time
                    for vid, section, lane, s_m, status in cars:
                        r = _report(vid, section, lane, s_m, status, seq)
                        key = keys.position_key_for(r)
                        if key not in pubs:
                            pubs[key] = declare_publisher(session, key, keys.POSITION_QOS)
                        pubs[key].put(encode(r))
                    time.sleep(0.1)
            out, err = proc.communicate(timeout=15)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, err
    lines = [line for line in out.splitlines() if line.startswith("e_link:")]
    assert lines, out
    full = "e_link: e_link_1: a 176.6 m; e_link_2: c 181.6 m; lane unknown: b 188.6 m"
    assert full in lines, out
    assert "f " not in out and " d " not in out and " e " not in out


def test_lane_neighbours_without_a_router_says_so_after_its_connect_timeout() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"  # nothing listens there
    out = subprocess.run([sys.executable, str(REPO / "examples" / "lane_neighbours.py"), "--connect", endpoint,
                          "--connect-timeout", "1", "--duration", "1"], capture_output=True, text=True, timeout=60,
                         cwd=REPO)
    assert out.returncode == 1
    assert f"error: cannot join the zenoh network ({endpoint}) within 1 s" in out.stderr
    assert "Traceback" not in out.stderr


def test_gitignore_covers_what_the_documented_commands_write() -> None:
    """`cvis obu run --config obu/examples/obu.toml` writes its state file beside the config (``path`` in it) and
    `cvis sim run ... --out run/` writes run/: neither belongs in the checkout."""
    import fnmatch
    import tomllib

    patterns = (REPO / ".gitignore").read_text(encoding="utf-8").split()
    config = tomllib.loads((REPO / "obu" / "examples" / "obu.toml").read_text(encoding="utf-8"))
    state = [v["path"] for v in config.values() if isinstance(v, dict) and "path" in v]
    assert state == ["obu_state_car0.json"]
    assert any(fnmatch.fnmatch(f"obu/examples/{state[0]}", p) for p in patterns)
    assert "/run/" in patterns
