"""What the tests of an OBU daemon replaying a CAN log to its end share: run it on a loopback zenoh peer session
until the replay is over, and take its heartbeat."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import zenoh

from cvis.net import ZenohSettings, zenoh_config
from obu.daemon import ObuDaemon
from obu.settings import load_resources, load_settings
from protocol.status import Heartbeat
from tests.conftest import free_tcp_port


def replay_to_end(log: Path, *, via: str = "bus", prepare: Callable[[ObuDaemon], None] | None = None,
                  timeout_s: float = 30.0) -> tuple[ObuDaemon, Heartbeat]:
    """Vehicle ``car0`` replaying ``log`` as fast as it goes (``exit_at_end``; ``via``: ``bus`` or ``virtual``) in
    a thread, ``prepare`` called on the daemon before it runs; the daemon and its heartbeat at the end. Fails if the
    replay does not end within ``timeout_s``."""
    settings = load_settings(None, {"vehicle_id": "car0", "can": {"log_file": str(log), "replay": "fast",
                                                                  "exit_at_end": True, "replay_via": via}})
    index, profile = load_resources(settings)
    conf = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]))
    stop = threading.Event()
    with zenoh.open(conf) as session:
        daemon = ObuDaemon(settings, session, index, profile)
        if prepare is not None:
            prepare(daemon)
        thread = threading.Thread(target=daemon.run, args=(stop,), daemon=True)
        thread.start()
        thread.join(timeout_s)
        exited = not thread.is_alive()
        beat = daemon.heartbeat()
        stop.set()
        thread.join(5.0)
    assert exited, "the replay with exit_at_end did not end"
    return daemon, beat
