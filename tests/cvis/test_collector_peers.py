"""The load test's session configs (:func:`cvis.collector.client_config`) with real zenoh sessions on loopback: as
peers, two sessions told of each other by a router connect directly, so their data no longer depends on the
router; as clients every message takes the router."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Literal

import zenoh

from cvis.collector import PEER_LISTEN, client_config
from cvis.net import ZenohSettings, zenoh_config
from cvis.system import free_port


@contextmanager
def _router() -> Iterator[tuple[str, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(ZenohSettings(mode="router", listen=[endpoint], connect=[]))) as router:
        yield endpoint, router


def _delivered(pub: zenoh.Session, sub: zenoh.Session, key: str, timeout_s: float = 3.0) -> bool:
    """True when a put on ``pub`` reaches a subscriber on ``sub`` within ``timeout_s`` (bounded retries)."""
    got = threading.Event()
    subscriber = sub.declare_subscriber(key, lambda _s: got.set())
    try:
        deadline = time.monotonic() + timeout_s
        for _ in range(int(timeout_s / 0.1) + 1):
            pub.put(key, b"x")
            if got.wait(0.1) or time.monotonic() > deadline:
                break
        return got.is_set()
    finally:
        subscriber.undeclare()  # type: ignore[no-untyped-call]


def _wait_peer(session: zenoh.Session, other: zenoh.Session, timeout_s: float = 5.0) -> bool:
    want = str(other.info.zid())
    for _ in range(int(timeout_s / 0.05)):
        if want in {str(z) for z in session.info.peers_zid()}:
            return True
        time.sleep(0.05)
    return False


def _pair(mode: Literal["client", "peer"], router_endpoint: str) -> tuple[zenoh.Session, zenoh.Session]:
    return zenoh.open(client_config(router_endpoint, mode)), zenoh.open(client_config(router_endpoint, mode))


def test_peers_listen_on_loopback_only_and_connect_to_each_other() -> None:
    conf = client_config("tcp/127.0.0.1:7447", "peer")
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == [PEER_LISTEN]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    with _router() as (endpoint, _router_session):
        a, b = _pair("peer", endpoint)
        with a, b:
            assert _wait_peer(a, b) and _wait_peer(b, a), "the peers did not connect to each other"
            assert _delivered(a, b, "cvis/test/peers")


def test_peer_data_flows_on_without_the_router_client_data_does_not() -> None:
    with _router() as (endpoint, router):
        a, b = _pair("peer", endpoint)
        c, d = _pair("client", endpoint)
        with a, b, c, d:
            assert _wait_peer(a, b)
            assert _delivered(a, b, "cvis/test/before") and _delivered(c, d, "cvis/test/before")
            router.close()  # type: ignore[no-untyped-call]
            assert _delivered(a, b, "cvis/test/after"), "peer data needed the router"
            assert not _delivered(c, d, "cvis/test/after", timeout_s=1.0), "client data went round the router?"
