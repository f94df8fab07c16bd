"""`cvis router` as a real subprocess: clients exchange data through it; it exits cleanly on SIGINT/SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from cvis.net import ZenohSettings, zenoh_config
from tests.conftest import free_tcp_port


def _start_router(endpoint: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "cvis", "router", "--listen", endpoint],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    line = proc.stderr.readline()  # "router <zid> listening on ..." once the session is open
    assert "listening on" in line, line
    return proc


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_router_relays_between_clients_and_stops_on_signal(sig: signal.Signals) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = _start_router(endpoint)
    try:
        got: list[bytes] = []
        arrived = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            got.append(sample.payload.to_bytes())
            if len(got) == 3:
                arrived.set()

        conf = ZenohSettings(mode="client", connect=[endpoint])
        with zenoh.open(zenoh_config(conf)) as a, zenoh.open(zenoh_config(conf)) as b:
            b.declare_subscriber("cvis/v1/test/**", on_sample)
            time.sleep(0.3)  # let the subscription reach the router
            pub = a.declare_publisher("cvis/v1/test/x", congestion_control=zenoh.CongestionControl.BLOCK)
            for i in range(3):
                pub.put(f"m{i}".encode())
            assert arrived.wait(5.0), got
        assert got == [b"m0", b"m1", b"m2"]
    finally:
        proc.send_signal(sig)
        rc = proc.wait(timeout=10)
    assert rc == 0


def test_router_bad_endpoint_is_a_clear_error() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "cvis", "router", "--listen", "127.0.0.1:1"], capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 2
    assert "error:" in out.stderr and "127.0.0.1:1" in out.stderr


def test_router_on_a_taken_port_is_a_clear_error() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    first = _start_router(endpoint)
    try:
        out = subprocess.run([sys.executable, "-m", "cvis", "router", "--listen", endpoint],
                             capture_output=True, text=True, timeout=30)
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=10)
    assert out.returncode == 1, out.stderr  # not bad input (2): the environment
    assert f"error: cannot start the router on {endpoint}: " in out.stderr
    assert "Address already in use" in out.stderr and "Traceback" not in out.stderr
