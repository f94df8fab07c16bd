"""SIGTERM as an exception in the main thread, for commands that start processes or write temporary files: a
``kill PID`` (or ``timeout``) then runs every ``finally`` -- children stopped, temporary directories removed --
instead of ending the interpreter where it stands and leaving the children to init."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

__all__ = ["Terminated", "sigterm_raises", "terminated"]

_received: list[int] = []


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (a :class:`KeyboardInterrupt`, so code that cleans up after Ctrl-C does after it too)."""


def _raise(signum: int, _frame: FrameType | None) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: a second SIGTERM must not interrupt the cleanup
    _received.append(signum)
    raise Terminated(f"terminated by {signal.Signals(signum).name}")


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread; the previous handler is restored
    after it. Outside the main thread (where no handler can be set) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def terminated() -> bool:
    """Whether :class:`Terminated` was raised in this process (the CLI then exits 143, however the command's
    framework reported the interruption: typer turns it into exit code 130)."""
    return bool(_received)
