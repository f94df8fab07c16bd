"""``cvis router``: a Zenoh router in-process (Python zenoh in router mode, without zenohd's plugins)."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from types import FrameType

import zenoh

from cvis.net import ZenohSettings, zenoh_config, zenoh_error_reason

log = logging.getLogger(__name__)


def run_router(settings: ZenohSettings, on_ready: Callable[[str], None] | None = None) -> int:
    """Run a router until SIGINT or SIGTERM; close the session cleanly. Returns the exit code (0). Raises
    ``ConnectionError`` when zenoh cannot open it (an endpoint taken or not resolvable)."""
    if settings.mode != "router":
        settings = settings.model_copy(update={"mode": "router"})
    stop = threading.Event()

    def _handler(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping router", signum)
        stop.set()

    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            opened = zenoh.open(zenoh_config(settings))
        except zenoh.ZError as exc:  # e.g. the port is taken: a clear error, not a traceback
            raise ConnectionError(f"cannot start the router on {', '.join(settings.listen) or '(no endpoint)'}: "
                                  f"{zenoh_error_reason(exc)}") from None
        with opened as session:
            zid = str(session.zid())
            if on_ready is not None:
                on_ready(zid)
            while not stop.wait(0.2):
                pass
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    return 0
