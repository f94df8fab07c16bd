"""The collector of :mod:`cvis.system`: an in-process zenoh client recording every position report and calibration
message with its receive time (UTC ns), and asking daemons for their status. Wiring only.
"""

from __future__ import annotations

import contextlib
import json
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import zenoh

from cvis.net import ZenohSettings, zenoh_config
from cvis.sim_run import SystemRunError
from protocol import keys
from protocol.calibration import CalibrationMessage
from protocol.codec import decode_calibration, decode_heartbeat, decode_position_report
from protocol.errors import ProtocolError
from protocol.position import PositionReport
from protocol.status import Heartbeat

__all__ = ["Collector", "ReceivedCalibration", "ReceivedReport", "client_config"]


# --- the collector -------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ReceivedReport:
    """A position report and when the collector got it (UTC ns, the collector's clock)."""

    received_ns: int
    key: str
    report: PositionReport


@dataclass(frozen=True, slots=True)
class ReceivedCalibration:
    """A calibration message and when the collector got it (UTC ns)."""

    received_ns: int
    key: str
    message: CalibrationMessage


def _call(entity: Any, method: str) -> None:
    """Call a zenoh entity's untyped method (``undeclare``, ``close``)."""
    getattr(entity, method)()


PEER_LISTEN = "tcp/127.0.0.1:0"
"""Where a load test's peers listen (any free loopback port: the router's gossip tells the others)."""


def client_config(endpoint: str, mode: Literal["client", "peer"] = "client") -> zenoh.Config:
    """A client of ``endpoint`` that retries its router every 100-500 ms (so it is back soon after a restart).

    ``mode="peer"``: a peer instead, listening on a free loopback port (:data:`PEER_LISTEN`) and connecting to
    ``endpoint``; through the router's gossip it finds the other peers and connects to each directly, so data
    between peers takes no router hop."""
    conf = zenoh_config(ZenohSettings(mode=mode, connect=[endpoint], listen=[PEER_LISTEN] if mode == "peer" else []))
    conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500,
                                                   "period_increase_factor": 2}))
    return conf


class Collector:
    """Subscribes to ``cvis/v1/position/**`` and ``cvis/v1/calibration/**`` and records everything.

    The zenoh callbacks only stamp the arrival time and put the payload on a queue (never blocking, never calling
    zenoh); :meth:`drain` (any other thread) moves it into the record. Calibration messages are decoded there;
    position reports -- 2,000 a second at 200 vehicles -- are kept as received bytes (a tenth of a decoded report's
    memory) and decoded when :attr:`reports` or :attr:`latest` is read (each once): during a load test nothing
    reads them but the progress line, which reads only the newest report of each vehicle. Undecodable payloads are
    counted in :attr:`bad` (read it after the reports). At most ``max_items`` are kept (then counted in
    :attr:`dropped`), so memory is bounded.
    """

    def __init__(self, endpoint: str, clock_ns: Callable[[], int] = time.time_ns, max_items: int = 2_000_000,
                 mode: Literal["client", "peer"] = "client") -> None:
        self.endpoint = endpoint
        self.mode: Literal["client", "peer"] = mode
        self._clock_ns = clock_ns
        self.max_items = max_items
        self._inbox: queue.SimpleQueue[tuple[int, str, bytes, bool]] = queue.SimpleQueue()
        self._reports: list[ReceivedReport] = []
        self._raw: list[tuple[int, str, bytes]] = []
        self._raw_latest: dict[str, tuple[int, str, bytes]] = {}
        self._latest: dict[str, PositionReport] = {}
        self._fresh_lags_ns: dict[str, int] = {}  # vehicle -> its newest decoded report's lag: bounded
        self.calibrations: list[ReceivedCalibration] = []
        self._bad = 0
        self._last_bad = ""
        self.dropped = 0
        self.session: zenoh.Session | None = None
        self._subs: list[zenoh.Subscriber[None]] = []

    def __enter__(self) -> Collector:
        self.session = zenoh.open(client_config(self.endpoint, self.mode))
        self._subs = [
            self.session.declare_subscriber(keys.position_all_selector(), self._on_position),
            self.session.declare_subscriber(keys.calibration_all_selector(), self._on_calibration),
        ]
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                _call(sub, "undeclare")
        self._subs.clear()
        if self.session is not None:
            _call(self.session, "close")
            self.session = None
        self.drain()

    def _on_position(self, sample: zenoh.Sample) -> None:  # a zenoh thread: stamp and queue, nothing else
        self._inbox.put((self._clock_ns(), str(sample.key_expr), sample.payload.to_bytes(), True))

    def _on_calibration(self, sample: zenoh.Sample) -> None:
        self._inbox.put((self._clock_ns(), str(sample.key_expr), sample.payload.to_bytes(), False))

    def drain(self, max_items: int = 1_000_000) -> int:
        """Move what arrived into the record (at most ``max_items`` per call); returns how many."""
        n = 0
        while n < max_items:
            try:
                t_ns, key, data, is_report = self._inbox.get_nowait()
            except queue.Empty:
                break
            n += 1
            if len(self._reports) + len(self._raw) + len(self.calibrations) >= self.max_items:
                self.dropped += 1
            elif is_report:
                item = (t_ns, key, data)
                self._raw.append(item)
                self._raw_latest[key.rpartition("/")[2]] = item
            else:
                try:
                    self.calibrations.append(ReceivedCalibration(t_ns, key, decode_calibration(data)))
                except ProtocolError as exc:
                    self._note_bad(key, exc)
        return n

    def _note_bad(self, key: str, exc: ProtocolError) -> None:
        self._bad += 1
        self._last_bad = f"{key}: {exc}"

    @property
    def report_count(self) -> int:
        """Position reports received so far (drained), decoded or not: no decoding."""
        return len(self._reports) + len(self._raw)

    @property
    def reports(self) -> list[ReceivedReport]:
        """Every position report received (drained) so far, in arrival order (decoded now if not yet)."""
        if self._raw:
            for t_ns, key, data in self._raw:
                try:
                    self._reports.append(ReceivedReport(t_ns, key, decode_position_report(data)))
                except ProtocolError as exc:
                    self._note_bad(key, exc)
            self._raw = []
        return self._reports

    @property
    def latest(self) -> dict[str, PositionReport]:
        """The newest report of each vehicle (by ``vehicle_id``)."""
        for rx_ns, _key, data in self._raw_latest.values():
            try:
                rep = decode_position_report(data)
            except ProtocolError:
                continue  # counted when the reports are decoded
            self._latest[rep.vehicle_id] = rep
            self._fresh_lags_ns[rep.vehicle_id] = rx_ns - rep.t_ns
        self._raw_latest = {}
        return self._latest

    def take_fresh_lags_ns(self) -> list[int]:
        """Arrival minus computation time (ns, common clock) of each vehicle's newest report that :attr:`latest`
        decoded since the previous call: a sample of the current report lag for a progress line, at no decoding
        cost beyond :attr:`latest`'s."""
        self.latest  # noqa: B018 -- decodes what arrived since
        lags, self._fresh_lags_ns = list(self._fresh_lags_ns.values()), {}
        return lags

    @property
    def bad(self) -> int:
        """Undecodable payloads so far (every report decoded first)."""
        self.reports  # noqa: B018 -- decodes the pending reports, counting the bad ones
        return self._bad

    @property
    def last_bad(self) -> str:
        """The key and error of the last undecodable payload."""
        self.reports  # noqa: B018
        return self._last_bad

    def query_status(self, role: str, daemon_id: str, timeout_s: float = 5.0, attempts: int = 10) -> Heartbeat | None:
        """The daemon's :class:`Heartbeat`, asking again until it answers (zenoh 1.10 may route a query before the
        queryable's declaration has reached the router); None when it never does within ``timeout_s``."""
        if self.session is None:
            raise SystemRunError("Collector.query_status: the collector is not open")
        key = keys.status_key(role, daemon_id)
        deadline = time.monotonic() + timeout_s
        for _ in range(attempts):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            for reply in self.session.get(key, timeout=min(left, 1.5)):
                if reply.ok is not None:
                    try:
                        return decode_heartbeat(reply.ok.payload.to_bytes())
                    except ProtocolError:
                        continue
            time.sleep(0.1)
        return None
