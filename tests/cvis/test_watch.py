"""`cvis watch` as a real subprocess against a real router: JSON output, section filter, bad payloads counted."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest
import zenoh

from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher, is_matching
from protocol import keys
from protocol.codec import encode
from protocol.position import PositionReport, PositionStatus
from tests.conftest import free_tcp_port


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "cvis", "router", "--listen", endpoint],
                            stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None and "listening on" in proc.stderr.readline()
    yield endpoint
    proc.terminate()
    proc.wait(timeout=10)


def _report(vehicle: str, section: str, seq: int) -> PositionReport:
    return PositionReport(sender_id=vehicle, seq=seq, sent_at_ns=10 + seq, vehicle_id=vehicle, t_ns=10 + seq,
                          status=PositionStatus.TRACKING, section_id=section, lane_id=f"{section}_1", s_m=5.0 + seq)


def _wait_matching(pub: zenoh.Publisher, timeout_s: float = 30.0) -> None:
    """Until a subscriber matches ``pub`` (the watcher has started: a second or more on a busy machine)."""
    deadline = time.monotonic() + timeout_s
    while not is_matching(pub):
        assert time.monotonic() < deadline, "the subscriber never came"
        time.sleep(0.05)


def test_watch_positions_json_with_section_filter(router: str) -> None:
    watcher = subprocess.Popen(
        [sys.executable, "-m", "cvis", "watch", "positions", "--json", "--section", "e_link", "--count", "3",
         "--duration", "30", "--connect", router],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        with zenoh.open(zenoh_config(ZenohSettings(mode="client", connect=[router]))) as session:
            pub = declare_publisher(session, keys.position_key("e_link", "car1"), keys.POSITION_QOS)
            _wait_matching(pub)  # the watcher's subscription must reach the router first
            other = _report("car2", "w_link", 0)
            declare_publisher(session, keys.position_key_for(other), keys.POSITION_QOS).put(encode(other))
            pub.put(b"{not json")
            for seq in range(3):
                pub.put(encode(_report("car1", "e_link", seq)))
            out, err = watcher.communicate(timeout=30)
    finally:
        watcher.kill()
    assert watcher.returncode == 0, err
    rows = [json.loads(line) for line in out.splitlines()]
    assert [r["seq"] for r in rows] == [0, 1, 2]
    assert {r["vehicle_id"] for r in rows} == {"car1"}
    assert all(r["key"] == "cvis/v1/position/e_link/car1" for r in rows)
    assert "1 bad payload" in err


def test_watch_without_a_router_is_a_clear_error_after_its_connect_timeout() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"  # nothing listens there
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "cvis", "watch", "calibrations", "--connect", endpoint,
                          "--connect-timeout", "1"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1, out.stderr  # as the daemons: bad input is 2
    assert f"error: cannot join the zenoh network ({endpoint}) within 1 s" in out.stderr
    assert "Traceback" not in out.stderr
    assert time.monotonic() - t0 >= 1.0  # it kept trying for the timeout first (a router may start after it)


def test_the_positions_table_shows_status_and_lane_in_full_in_80_columns() -> None:
    """At 80 columns (``docker compose attach``) the compact table: no status or lane cut to ``deg…``."""
    from rich.console import Console

    from cvis.watch import WatchState, positions_table

    state = WatchState()
    for i, (status, lane) in enumerate([(PositionStatus.DEGRADED, "e_link_0"), (PositionStatus.TRACKING, "e_link_2"),
                                        (PositionStatus.ACQUIRING, None)]):
        section = None if lane is None else "e_link"
        state.latest[f"car{i}"] = PositionReport(
            sender_id=f"car{i}", seq=1, sent_at_ns=10, vehicle_id=f"car{i}", t_ns=10, status=status,
            section_id=section, lane_id=lane, s_m=None if lane is None else 120.5, sigma_across_m=0.31,
            distance_to_stop_line_m=None if lane is None else 156.1, flags=("can_timeout",) if i == 0 else ())
    for width, wide_header in ((80, False), (160, True)):
        console = Console(width=width, record=True)
        console.print(positions_table(state, 10, width))
        text = console.export_text()
        assert max(len(line) for line in text.splitlines()) <= width
        for word in ("car0", "degraded", "e_link_0", "tracking", "e_link_2", "acquiring", "120.5", "156.1", "0.31"):
            assert word in text, (width, word, text)
        assert ("last calibration" in text) is wide_header
