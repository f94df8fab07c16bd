"""A daemon subprocess under test: its stderr read by a thread (so a full pipe never blocks it); the heartbeats of
the daemons answering for one ID."""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field

import zenoh

from protocol.codec import decode_heartbeat
from protocol.keys import status_key
from protocol.status import Heartbeat


@dataclass
class Proc:
    """A subprocess whose stderr lines are collected in :attr:`lines`."""

    popen: subprocess.Popen[str]
    lines: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.popen.stderr is not None
        for line in self.popen.stderr:
            self.lines.append(line)

    def wait_for(self, text: str, timeout_s: float = 20.0) -> str:
        """The first stderr line containing ``text``; AssertionError (with the output) on exit or time-out."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if text in line:
                    return line
            if self.popen.poll() is not None:
                time.sleep(0.1)
                for line in list(self.lines):
                    if text in line:
                        return line
                raise AssertionError(f"exited {self.popen.returncode} before {text!r}: {''.join(self.lines)}")
            time.sleep(0.01)
        raise AssertionError(f"no {text!r} after {timeout_s} s: {''.join(self.lines)}")

    def stop_timed(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> tuple[int, float]:
        """Send ``sig``; return the exit code and the seconds it took to exit."""
        t0 = time.monotonic()
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        rc = self.popen.wait(timeout=timeout_s)
        return rc, time.monotonic() - t0

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Send ``sig``; return the exit code."""
        return self.stop_timed(sig, timeout_s)[0]

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()


def heartbeats(session: zenoh.Session, role: str, daemon_id: str) -> list[tuple[str, Heartbeat]]:
    """Every daemon answering for ``role`` / ``daemon_id`` (consolidation off: two with one ID both answer), each
    with its session's zenoh id."""
    out = []
    for rep in session.get(status_key(role, daemon_id), consolidation=zenoh.ConsolidationMode.NONE, timeout=1.0):
        if rep.ok is not None and rep.replier_id is not None:
            out.append((str(rep.replier_id.zid), decode_heartbeat(rep.ok.payload.to_bytes())))
    return out
