from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import zenoh
from pydantic import ValidationError

from cvis.net import ZenohSettings, zenoh_config


def _get(conf: zenoh.Config, key: str) -> object:
    return json.loads(conf.get_json(key))


def test_multicast_scouting_is_off_by_default() -> None:
    conf = zenoh_config(ZenohSettings())
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]


def test_router_settings_listen() -> None:
    conf = zenoh_config(ZenohSettings(mode="router", listen=["tcp/127.0.0.1:17000"], connect=[]))
    assert _get(conf, "mode") == "router"
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:17000"]


def test_bad_endpoint_is_rejected_with_its_name() -> None:
    with pytest.raises(ValidationError, match=r"127\.0\.0\.1:7447"):
        ZenohSettings(connect=["127.0.0.1:7447"])


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:99999", "tcp/127.0.0.1", "udp/127.0.0.1:0", "tcp/host:port"])
def test_an_endpoint_without_a_valid_port_is_bad_input(endpoint: str) -> None:
    """It used to pass, and the daemon then retried it as an unreachable router for 30 s (exit 1, not 2)."""
    with pytest.raises(ValidationError, match="the address must end in :<port>, a port from 1 to 65535"):
        ZenohSettings(connect=[endpoint])
    if not endpoint.endswith(":0"):  # listening on port 0 is any free port
        with pytest.raises(ValidationError, match="port from 0 to 65535"):
            ZenohSettings(listen=[endpoint])


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1", "udp/10.0.0.1:65535",
                                      "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/zenoh.sock"])
def test_valid_endpoints_pass(endpoint: str) -> None:
    assert ZenohSettings(connect=[endpoint]).connect == [endpoint]


def test_config_file_then_fields_on_top(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } }, queries_default_timeout: 1234 }')
    conf = zenoh_config(ZenohSettings(mode="client", config_file=f))
    assert _get(conf, "mode") == "client"
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "queries_default_timeout") == 1234


def test_unreadable_config_file_names_the_file(tmp_path: Path) -> None:
    f = tmp_path / "broken.json5"
    f.write_text("{ this is not json5")
    with pytest.raises(ValueError, match=r"broken\.json5"):
        zenoh_config(ZenohSettings(config_file=f))


def test_open_session_retrying_names_the_endpoint_when_no_router_answers() -> None:
    import threading

    from cvis.net import open_session_retrying
    from tests.conftest import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    settings = ZenohSettings(mode="client", connect=[endpoint])
    with pytest.raises(ConnectionError, match=re.escape(endpoint)):
        open_session_retrying(settings, threading.Event(), timeout_s=0.3, retry_s=0.1)
    stop = threading.Event()
    stop.set()
    assert open_session_retrying(settings, stop, timeout_s=10.0, retry_s=0.1) is None


def test_zenoh_error_reason_drops_the_rust_source_location() -> None:
    from cvis.net import zenoh_error_reason

    with pytest.raises(zenoh.ZError) as info:  # a real zenoh error: an unresolvable listen address
        zenoh.open(zenoh_config(ZenohSettings(mode="router", listen=["tcp/999.0.0.1:1"])))
    reason = zenoh_error_reason(info.value)
    assert reason and ".rs:" not in reason and "/root/" not in reason, reason
    assert reason == zenoh_error_reason(Exception(str(info.value)))


def test_a_peer_given_nothing_to_listen_on_listens_on_no_interface() -> None:
    conf = zenoh_config(ZenohSettings(mode="peer", connect=["tcp/127.0.0.1:7447"]))
    assert _get(conf, "listen/endpoints") == []  # zenoh's own default would be tcp/[::]:0, every interface
    told = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=["tcp/127.0.0.1:0"]))
    assert _get(told, "listen/endpoints") == ["tcp/127.0.0.1:0"]
