"""A CAN log as a python-can bus (:class:`obu.can.replay_bus.ReplayBus`): pacing by an injected clock, ID filters
before a frame is built, a broken log, python-can's Notifier and interface registry, and OBU daemons reading it
(``can.replay_via = "bus"``) on a real zenoh session, as a load-test worker runs them."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import pytest
import zenoh

from cvis.net import ZenohSettings, zenoh_config
from obu.can.replay_bus import ReplayBus
from obu.can_feed import FeedError
from tests.conftest import free_tcp_port
from tests.obu.polling import check_polled_counters, replay_bus_daemons, simulate_two_car_platoon

T0_NS = 1_700_000_000 * 10**9


def _log(path: Path, frames: list[tuple[int, int, bytes]], *, error_at: int | None = None) -> Path:
    """A candump log of ``(t_ns, id, data)`` frames (an error frame before index ``error_at``)."""
    with can.Logger(str(path)) as writer:
        for k, (t_ns, ident, data) in enumerate(frames):
            if k == error_at:
                writer.on_message_received(can.Message(timestamp=t_ns / 1e9, is_error_frame=True))
            writer.on_message_received(can.Message(timestamp=t_ns / 1e9, arbitration_id=ident, data=data,
                                                   is_extended_id=ident > 0x7FF))
    return path


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def test_frames_come_when_the_clock_reaches_their_time_and_late_ones_are_counted(tmp_path: Path) -> None:
    path = _log(tmp_path / "a.log", [(T0_NS + 20_000_000 * i, 0x100 + i % 2, bytes([i])) for i in range(10)],
                error_at=4)
    now = [0]
    offset = 5 * 10**12 - T0_NS
    with ReplayBus(path, offset_ns=offset, clock_ns=lambda: now[0], late_after_ns=15_000_000) as bus:
        assert bus.recv(0.0) is None  # not started
        bus.start()
        now[0] = 5 * 10**12 - 1
        assert bus.recv(0.0) is None  # nothing due yet
        now[0] = 5 * 10**12 + 30_000_000
        got = _drain(bus)
        assert [(round(m.timestamp * 1e9) - 5 * 10**12, m.data[0]) for m in got] == [(0, 0), (20_000_000, 1)]
        assert got[0].channel == str(path) and not bus.done
        assert bus.counters["feed_late_frames"] == 1  # the first was read 30 ms after its time
        now[0] = 5 * 10**12 + 10**9
        rest = _drain(bus)
        assert [m.data[0] for m in rest] == list(range(2, 10))  # the error frame is skipped
        assert bus.done and bus.error is None
        assert bus.counters["feed_frames_sent"] == 10 and bus.counters["feed_late_max_us"] >= 800_000
        with pytest.raises(can.CanOperationError, match="receive-only"):
            bus.send(can.Message(arbitration_id=0x1, data=b""))


def test_fast_replay_ignores_the_clock(tmp_path: Path) -> None:
    path = _log(tmp_path / "a.log", [(T0_NS + 10**9 * i, 0x100, b"\x01") for i in range(5)])
    with ReplayBus(path, realtime=False, clock_ns=lambda: 0) as bus:
        bus.start()
        assert len(_drain(bus)) == 5 and bus.done and bus.counters["feed_late_frames"] == 0


def test_exact_id_filters_skip_frames_on_their_id_and_masked_ones_still_filter(tmp_path: Path) -> None:
    ids = [0x100, 0x200, 0x101, 0x18FEF100]
    frames = [(T0_NS + 1_000_000 * i, ident, b"\x00\x01") for i, ident in enumerate(ids)]
    path = _log(tmp_path / "a.log", frames)
    exact = [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False},
             {"can_id": 0x18FEF100, "can_mask": 0x1FFFFFFF, "extended": True}]
    with ReplayBus(path, can_filters=exact, realtime=False) as bus:
        bus.start()
        assert [m.arbitration_id for m in _drain(bus)] == [0x100, 0x18FEF100]
        assert bus.counters["feed_frames_filtered"] == 2
    masked = [{"can_id": 0x100, "can_mask": 0x700}]  # ID bits 8-10 = 1: python-can's software filter
    with ReplayBus(path, can_filters=masked, realtime=False) as bus:
        bus.start()
        assert [m.arbitration_id for m in _drain(bus)] == [0x100, 0x101, 0x18FEF100]
        assert bus.counters["feed_frames_filtered"] == 1  # 0x200, by the software filter


def test_a_broken_log_ends_the_replay_without_raising_and_a_missing_one_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.log"
    bad.write_text("(1700000000.000000) can0 100#0000000000000000\n(1700000000.010000) can0 10Z#00\n",
                   encoding="utf-8")
    with ReplayBus(bad, realtime=False) as bus:
        bus.start()
        assert len(_drain(bus)) == 1
        assert bus.recv(0.0) is None and bus.done
        assert bus.error is not None and "bad.log:2" in bus.error
    with pytest.raises(FeedError, match=r"nope.log: no such file"):
        ReplayBus(tmp_path / "nope.log")


def test_a_notifier_reads_it_and_stop_ends_a_waiting_receive(tmp_path: Path) -> None:
    start = time.time_ns()
    path = _log(tmp_path / "a.log", [(T0_NS + 10_000_000 * i, 0x100, bytes([i])) for i in range(20)])
    got: list[int] = []
    done = threading.Event()

    class _Collect(can.Listener):
        def on_message_received(self, msg: can.Message) -> None:
            got.append(msg.data[0])
            if len(got) == 20:
                done.set()

    bus = ReplayBus(path, offset_ns=start + 50_000_000 - T0_NS)
    notifier = can.Notifier(bus, [_Collect()], timeout=0.1)
    try:
        bus.start()
        assert done.wait(5.0)
    finally:
        notifier.stop(timeout=1.0)
        bus.shutdown()
    assert got == list(range(20))
    # a receive waiting for a frame far in the future returns as soon as the replay is stopped
    with ReplayBus(path, offset_ns=time.time_ns() + 10**12 - T0_NS) as bus:  # due in 1000 s
        bus.start()
        threading.Timer(0.1, bus.stop).start()
        t0 = time.monotonic()
        assert bus.recv(timeout=5.0) is None
        assert time.monotonic() - t0 < 2.0


def test_python_can_finds_it_by_interface_name(tmp_path: Path) -> None:
    path = _log(tmp_path / "a.log", [(T0_NS, 0x100, b"\x07")])
    with can.Bus(interface="cvis_replay", channel=str(path), realtime=False) as bus:
        assert isinstance(bus, ReplayBus)
        bus.start()
        msg = bus.recv(0.0)
        assert msg is not None and msg.data == b"\x07" and round(msg.timestamp * 1e9) == T0_NS


def test_polling_obus_read_their_logs_as_buses(tmp_path: Path) -> None:
    """Two OBU daemons on one session, no Notifier threads, no feeder: the load-test worker's loop."""
    out = tmp_path / "sim"
    first_ns = simulate_two_car_platoon(out)
    port = free_tcp_port()
    conf = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))
    epoch = time.time_ns() + 300_000_000
    with zenoh.open(conf) as session:
        daemons = replay_bus_daemons(session, out, first_ns, epoch)
        for d in daemons:
            d.start()
        try:
            deadline = time.monotonic() + 8.0
            while time.monotonic() < deadline and not all(d.feed is not None and d.feed.done for d in daemons):
                for d in daemons:
                    d.step(0.0)
                time.sleep(0.02)
            for d in daemons:
                d.step(0.0)
            counters = {d.vehicle_id: d.all_counters() for d in daemons}
        finally:
            for d in daemons:
                d.close()
    check_polled_counters(counters)


def test_bad_lines_are_skipped_and_counted_and_the_frames_after_them_replayed(tmp_path: Path,
                                                                              caplog: pytest.LogCaptureFixture
                                                                              ) -> None:
    path = tmp_path / "bad.log"
    path.write_bytes(b"(1700000000.000000) can0 100#01\n"
                     b"garbage\n"
                     b"(1700000000.010000) can0 100#\xff02\n"
                     b"(1700000000.020000) can0 100#03\n"
                     b"(99999999999999.000000) can0 100#04\n"
                     b"(1700000000.030000) can0 100#05\n")
    with ReplayBus(path, realtime=False) as bus:
        bus.start()
        got = _drain(bus)
        assert [m.data[0] for m in got] == [1, 3, 5]
        assert bus.done and bus.counters["feed_bad_lines"] == 3 and bus.counters["feed_read_errors"] == 0
        assert bus.counters["feed_frames_sent"] == 3
        assert bus.error is not None and f"{path}:2: not a candump frame: 'garbage'" in bus.error
    assert f"{path}:3: not a candump frame" in caplog.text and f"{path}:5: not a candump frame" in caplog.text


def test_a_log_whose_reader_fails_part_way_is_replayed_to_there_and_counted(tmp_path: Path) -> None:
    path = _log(tmp_path / "a.asc", [(T0_NS + 10_000_000 * i, 0x100, bytes([i])) for i in range(5)])
    lines = path.read_text().splitlines(keepends=True)
    at = [i for i, line in enumerate(lines) if " Rx " in line][2]  # the third frame's ID is not hex
    lines[at] = lines[at].replace(" 100 ", " 1G0 ")
    path.write_text("".join(lines))
    with ReplayBus(path, realtime=False) as bus:
        bus.start()
        got = _drain(bus)
        assert [m.data[0] for m in got] == [0, 1]
        assert bus.done and bus.counters["feed_read_errors"] == 1
        assert bus.error is not None and "1G0" in bus.error and str(path) in bus.error
