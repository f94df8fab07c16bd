"""The OBU's report outbox (:mod:`obu.report_outbox`) on real zenoh sessions over loopback, and a polled OBU daemon
whose reports wait for its host's flush (the load-test worker's loop)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh

from cvis.net import ZenohSettings, zenoh_config
from obu.report_outbox import ReportOutbox
from protocol.codec import decode_position_report, encode
from protocol.keys import position_all_selector, position_key
from protocol.position import PositionReport, PositionStatus
from tests.conftest import free_tcp_port
from tests.obu.polling import replay_bus_daemons, simulate_two_car_platoon


def _report(seq: int, section_id: str | None) -> PositionReport:
    return PositionReport(sender_id="car0", seq=seq, sent_at_ns=seq, vehicle_id="car0", t_ns=seq,
                          status=PositionStatus.ACQUIRING, section_id=section_id)


def _pair(port: int) -> tuple[zenoh.Config, zenoh.Config]:
    listen = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))
    connect = zenoh_config(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], listen=[]))
    return listen, connect


def _wait(pred: object, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if callable(pred) and pred():
            return True
        time.sleep(0.01)
    return False


def test_reports_wait_for_the_flush_and_leave_in_order_on_their_keys() -> None:
    listen, connect = _pair(free_tcp_port())
    got: list[tuple[str, int]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        rep = decode_position_report(sample.payload.to_bytes())
        with lock:
            got.append((str(sample.key_expr), rep.seq))

    warnings: list[tuple[str, str]] = []
    with zenoh.open(listen) as pub_session, zenoh.open(connect) as sub_session:
        sub = sub_session.declare_subscriber(position_all_selector(), on_sample)
        counters: dict[str, int] = {}
        outbox = ReportOutbox(pub_session, counters, lambda code, msg: warnings.append((code, msg)))
        # the subscriber's declaration reaches the publishing session first (a probe put until one arrives)
        probe = _report(0, "e_link")
        assert _wait(lambda: (outbox.add(probe, encode(probe)), outbox.flush(), bool(got))[-1])
        time.sleep(0.2)
        with lock:
            got.clear()
        published0 = counters["reports_published"]
        reports = [_report(1, "e_link"), _report(2, "e_link"), _report(3, None), _report(4, "n_link")]
        for rep in reports:
            outbox.add(rep, encode(rep))
        assert outbox.pending == 4
        time.sleep(0.3)
        with lock:
            assert got == []  # nothing leaves before the flush
        assert counters["last_report_seq"] == probe.seq  # queued is not put
        assert outbox.flush() == 4
        assert counters["last_report_seq"] == max(r.seq for r in reports)
        assert outbox.pending == 0 and outbox.flush() == 0
        assert _wait(lambda: len(got) == 4)
        sub.undeclare()
        outbox.undeclare_all()
    assert got == [(position_key(r.section_id, "car0"), r.seq) for r in reports]
    assert counters["reports_published"] - published0 == 4
    assert counters["publish_errors"] == 0 and counters["reports_dropped_unflushed"] == 0 and warnings == []


def test_a_host_that_never_flushes_keeps_only_the_newest_reports() -> None:
    listen, _ = _pair(free_tcp_port())
    with zenoh.open(listen) as session:
        counters: dict[str, int] = {}
        outbox = ReportOutbox(session, counters, lambda code, msg: None, max_pending=3)
        for seq in range(1, 6):
            rep = _report(seq, "e_link")
            outbox.add(rep, encode(rep))
        assert outbox.pending == 3 and counters["reports_dropped_unflushed"] == 2
        assert outbox.flush() == 3 and counters["reports_published"] == 3


def test_a_polled_daemon_puts_its_reports_when_its_host_flushes(tmp_path: Path) -> None:
    """Two OBUs stepped with ``flush=False``: reports are made but not put until ``flush_reports``; a subscriber
    then receives every one of them (the load-test worker flushes all its OBUs at the end of each turn)."""
    out = tmp_path / "sim"
    first_ns = simulate_two_car_platoon(out)
    listen, connect = _pair(free_tcp_port())
    received: list[str] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            received.append(decode_position_report(sample.payload.to_bytes()).vehicle_id)

    epoch = time.time_ns() + 300_000_000
    with zenoh.open(listen) as session, zenoh.open(connect) as sub_session:
        sub = sub_session.declare_subscriber(position_all_selector(), on_sample)
        daemons = replay_bus_daemons(session, out, first_ns, epoch)
        for d in daemons:
            d.start()
        unflushed_seen = 0
        try:
            deadline = time.monotonic() + 8.0
            while time.monotonic() < deadline and not all(d.feed is not None and d.feed.done for d in daemons):
                before = [d.counters["reports_published"] for d in daemons]
                for d in daemons:
                    d.step(0.0, flush=False)
                # made this turn, not yet put
                assert [d.counters["reports_published"] for d in daemons] == before
                unflushed_seen += sum(d._outbox.pending for d in daemons)
                for d in daemons:
                    d.flush_reports()
                    assert d._outbox.pending == 0
                time.sleep(0.02)
            published = {d.vehicle_id: d.counters["reports_published"] for d in daemons}
            made = {d.vehicle_id: d.tracker.counters["reports"] for d in daemons}
        finally:
            for d in daemons:
                d.close()
        assert _wait(lambda: len(received) >= sum(published.values()))
        sub.undeclare()
    assert unflushed_seen > 0
    assert published == made and min(published.values()) >= 30  # ~5 s of CAN at 10 Hz each
    assert {v: received.count(v) for v in published} == published
