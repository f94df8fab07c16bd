"""The RSU daemon under test as a real process behind a real ``cvis router``: starting them, a test-side
listener of the calibrations, status queries, actuations (shared by ``test_daemon*.py`` and other packages' tests)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from cvis.net import ZenohSettings, zenoh_config
from protocol.calibration import CalibrationMessage
from protocol.codec import decode_calibration, decode_heartbeat, encode
from protocol.detector import LoopActuation
from protocol.keys import (
    calibration_all_selector,
    status_key,
)
from protocol.status import Heartbeat
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from tests.conftest import REPO
from tests.processes import Proc

MS = 1_000_000
S = 1_000_000_000
RSU = "rsu_I1"
INDEX = RoadIndex.build(load_road_db(default_db_path()))
MY_LOOPS = list(INDEX.rsu(RSU).loop_ids)
OTHER_LOOP = INDEX.rsu("rsu_I2").loop_ids[0]


def start(args: list[str], ready: str, env: dict[str, str] | None = None) -> Proc:
    proc = Proc(subprocess.Popen([sys.executable, "-m", "cvis", *args], stderr=subprocess.PIPE, text=True,
                                 cwd=REPO, env=None if env is None else {**os.environ, **env}))
    try:
        proc.wait_for(ready)
    except BaseException:
        proc.stop(signal.SIGKILL)
        raise
    return proc


def start_router(endpoint: str) -> Proc:
    return start(["router", "--listen", endpoint], "listening on")


def start_rsu(endpoint: str, *args: str, env: dict[str, str] | None = None) -> Proc:
    return start(["rsu", "run", "--rsu-id", RSU, "--connect", endpoint, *args], f"rsu {RSU} running", env)


def client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh_config(ZenohSettings(mode="client", connect=[endpoint]))
    conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500,
                                                   "period_increase_factor": 2}))
    return conf


@dataclass
class Received:
    t_ns: int
    key: str
    msg: CalibrationMessage


class Listener:
    """Calibrations seen by the test client (copied out of the callback, decoded later)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._raw: list[tuple[int, str, bytes]] = []
        self.sub = session.declare_subscriber(calibration_all_selector(), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self._raw.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    @property
    def got(self) -> list[Received]:
        return [Received(t, k, decode_calibration(p)) for t, k, p in list(self._raw)]

    def wait(self, n: int, timeout_s: float = 10.0) -> list[Received]:
        deadline = time.monotonic() + timeout_s
        while len(self._raw) < n and time.monotonic() < deadline:
            time.sleep(0.005)
        return self.got


def query_status(session: zenoh.Session, timeout_s: float = 10.0,
                 until: Callable[[Heartbeat], bool] = lambda hb: True) -> Heartbeat:
    """Ask the status queryable until it answers (and ``until`` holds): declarations take a moment to route."""
    deadline = time.monotonic() + timeout_s
    last: Heartbeat | None = None
    while time.monotonic() < deadline:
        for rep in session.get(status_key("rsu", RSU), timeout=1.0):
            if rep.ok is not None:
                last = decode_heartbeat(rep.ok.payload.to_bytes())
        if last is not None and until(last):
            return last
        time.sleep(0.05)
    raise AssertionError(f"no (satisfying) status reply after {timeout_s} s; last {last}")


def actuation(loop: str, on_ns: int, off_ns: int | None = None, rsu: str = RSU) -> LoopActuation:
    return LoopActuation(sender_id="card", seq=0, sent_at_ns=on_ns, rsu_id=rsu, loop_id=loop, on_time_ns=on_ns,
                         off_time_ns=off_ns, occupancy_s=None if off_ns is None else (off_ns - on_ns) / 1e9)


def expected(act: LoopActuation, got: CalibrationMessage) -> CalibrationMessage:
    """What the daemon must have sent for ``act`` (its seq and sent_at are the daemon's)."""
    return build_calibration(INDEX, act, sender_id=RSU, seq=got.seq, sent_at_ns=got.sent_at_ns)


def write_jsonl(path: Path, acts: list[LoopActuation]) -> None:
    path.write_bytes(b"".join(encode(a) + b"\n" for a in acts))
