"""One CAN feeder for many OBUs (:class:`obu.can_feed.FeedHub`) and the candump reader it shares with
:class:`obu.can_feed.CanLogFeed`, on real python-can ``virtual`` buses; and OBU daemons that poll their bus
(``poll_can``) fed by a hub from one thread, as a load-test worker runs them."""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest
import zenoh

from cvis.net import ZenohSettings, zenoh_config
from obu.can_feed import FeedHub, first_frame_t_ns, iter_log_frames
from obu.daemon import ObuDaemon
from obu.settings import load_resources, load_settings
from tests.conftest import free_tcp_port
from tests.obu.polling import check_polled_counters, simulate_two_car_platoon

T0_S = 1_700_000_000.0


def _log(path: Path, frames: list[tuple[float, int, bytes]], *, error_at: int | None = None) -> Path:
    with can.Logger(str(path)) as writer:
        for k, (t, ident, data) in enumerate(frames):
            if k == error_at:
                writer.on_message_received(can.Message(timestamp=t, is_error_frame=True))
            writer.on_message_received(can.Message(timestamp=t, arbitration_id=ident, data=data,
                                                   is_extended_id=ident > 0x7FF))
    return path


def test_the_candump_reader_agrees_with_python_can_on_every_kind_of_frame(tmp_path: Path) -> None:
    path = tmp_path / "mixed.log"
    with can.Logger(str(path)) as writer:
        for msg in (can.Message(timestamp=T0_S + 0.000001, arbitration_id=0x100, data=bytes(range(8)),
                                is_extended_id=False),
                    can.Message(timestamp=T0_S + 0.5, arbitration_id=0x18FEF100, data=b"\x01\x02", is_extended_id=True),
                    can.Message(timestamp=T0_S + 0.75, arbitration_id=0x123, is_remote_frame=True, dlc=4,
                                is_extended_id=False),
                    can.Message(timestamp=T0_S + 1.0, is_error_frame=True),
                    can.Message(timestamp=T0_S + 1.25, arbitration_id=0x7FF, data=b"", is_extended_id=False)):
            writer.on_message_received(msg)
    ours = list(iter_log_frames(path))
    theirs = list(can.LogReader(path))
    assert len(ours) == len(theirs) == 5
    for (t_ns, a), b in zip(ours, theirs, strict=True):
        assert abs(t_ns - round(b.timestamp * 1e9)) < 1_000
        assert (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.dlc, bytes(a.data)) == \
            (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_error_frame, b.dlc, bytes(b.data))
    assert ours[0][0] == 1_700_000_000_000_001_000  # exact to the nanosecond, no float rounding
    (tmp_path / "bad.log").write_text("(1700000000.000000) can0 100#0102\n(17000 garbage\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"bad.log:2: not a candump frame"):
        list(iter_log_frames(tmp_path / "bad.log"))


def test_the_hub_sends_every_due_frame_in_time_order_onto_its_own_channel(tmp_path: Path) -> None:
    """Three logs, merged; the clock is injected, so what is due at each pump is exact."""
    port = free_tcp_port()
    logs = {name: _log(tmp_path / f"{name}.log", [(T0_S + 0.02 * i + dt, 0x100 + k, bytes([k, i]))
                                                  for i in range(10)], error_at=3 if name == "b" else None)
            for k, (name, dt) in enumerate((("a", 0.0), ("b", 0.005), ("c", 0.011)))}
    now = [0]
    hub = FeedHub(clock_ns=lambda: now[0], late_after_ns=15_000_000)
    epoch = 5_000_000_000_000
    buses = {n: can.Bus(interface="virtual", channel=f"hub_{n}_{port}") for n in logs}
    try:
        feeds = {n: hub.open_feed(p, f"hub_{n}_{port}", epoch_ns=epoch, lead_s=0.0, file_t0_ns=round(T0_S * 1e9),
                                  realtime=True) for n, p in logs.items()}
        for f in feeds.values():
            f.start()
        assert hub.next_due_ns == epoch
        now[0] = epoch + 30_000_000  # 30 ms: a 0, 20 ms; b 5, 25 ms; c 11 ms
        assert hub.pump() == 5 and hub.fed == {feeds["a"], feeds["b"], feeds["c"]}
        got = {n: [] for n in logs}
        for n, bus in buses.items():
            while (m := bus.recv(0.0)) is not None:
                got[n].append((round(m.timestamp * 1e9) - epoch, m.data[1], m.channel))
        assert [t for t, _, _ in got["a"]] == [0, 20_000_000] and [t for t, _, _ in got["b"]] == [5_000_000, 25_000_000]
        assert got["c"] == [(11_000_000, 0, f"hub_c_{port}")]
        assert hub.pump() == 0  # nothing more is due yet
        now[0] = epoch + 1_000_000_000  # everything is due, some of it late
        assert hub.pump() == 25 and hub.done
    finally:
        hub.close()
        for bus in buses.values():
            bus.shutdown()
    for n, f in feeds.items():
        assert f.done and f.error is None and f.counters["feed_frames_sent"] == 10, (n, f.counters)
        assert f.counters["feed_late_frames"] > 0 and f.counters["feed_late_max_us"] >= 800_000
    assert feeds["b"].counters["feed_send_errors"] == 0  # its error frame was skipped, not sent


def test_a_broken_log_stops_its_own_feed_only(tmp_path: Path) -> None:
    good = _log(tmp_path / "good.log", [(T0_S + 0.01 * i, 0x100, b"\x00" * 8) for i in range(5)])
    bad = tmp_path / "bad.log"
    bad.write_text("(1700000000.000000) can0 100#0000000000000000\n(1700000000.010000) can0 10Z#00\n",
                   encoding="utf-8")
    hub = FeedHub(clock_ns=lambda: 10**18)
    port = free_tcp_port()
    with can.Bus(interface="virtual", channel=f"g{port}") as rx_good, \
            can.Bus(interface="virtual", channel=f"b{port}") as rx_bad:
        fg = hub.open_feed(good, f"g{port}", epoch_ns=0, lead_s=0.0, file_t0_ns=None, realtime=True)
        fb = hub.open_feed(bad, f"b{port}", epoch_ns=0, lead_s=0.0, file_t0_ns=None, realtime=True)
        fg.start()
        fb.start()
        assert hub.pump() == 6
        assert rx_good.recv(0.0) is not None and rx_bad.recv(0.0) is not None
    assert fg.done and fg.error is None and fg.counters["feed_frames_sent"] == 5
    assert fb.done and fb.error is not None and "bad.log:2" in fb.error and fb.counters["feed_frames_sent"] == 1


def test_polling_obus_fed_by_one_hub_read_only_their_own_frames(tmp_path: Path) -> None:
    """Two OBU daemons on one session, no Notifier threads, one hub: the host's loop as a load-test worker's."""
    out = tmp_path / "sim"
    first_ns = simulate_two_car_platoon(out)
    port = free_tcp_port()
    conf = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))
    hub = FeedHub(late_after_ns=500_000_000)  # a loop of 20 ms turns on a busy machine
    epoch = time.time_ns() + 300_000_000
    with zenoh.open(conf) as session:
        daemons = []
        for vid in ("car0", "car1"):
            settings = load_settings(None, {"vehicle_id": vid, "report_rate_hz": 10.0, "can": {
                "log_file": str(out / "can" / f"{vid}.log"), "epoch_ns": epoch, "file_t0_ns": first_ns,
                "channel": f"{vid}_{port}", "replay_via": "virtual"}})
            index, profile = load_resources(settings)
            daemons.append(ObuDaemon(settings, session, index, profile, feed_opener=hub.open_feed, poll_can=True))
        for d in daemons:
            d.start()
        try:
            deadline = time.monotonic() + 8.0
            while time.monotonic() < deadline and not hub.done:
                hub.pump()
                for d in daemons:
                    d.step(0.0, poll_bus=d.feed in hub.fed)
                time.sleep(0.02)
            for d in daemons:
                d.step(0.0)
            counters = {d.vehicle_id: d.all_counters() for d in daemons}
        finally:
            for d in daemons:
                d.close()
            hub.close()
    assert hub.done
    check_polled_counters(counters)


_SPOILED = (b"(1700000000.000000) can0 100#01\n"
            b"not a frame at all\n"
            b"(1700000000.010000) can0 100#\xff\xfe\n"  # bytes that are not UTF-8
            b"(1700000000.020000) can0 100#02\n"
            b"(99999999999.000000) can0 100#03\n"  # beyond int64 ns
            b"(1700000000.030000) can0 1G0#04\n"
            b"(1700000000.040000) can0 100#05\n")


def test_the_reader_skips_and_tells_bad_lines_when_asked(tmp_path: Path) -> None:
    path = tmp_path / "s.log"
    path.write_bytes(_SPOILED)
    told: list[str] = []
    frames = list(iter_log_frames(path, on_bad_line=told.append))
    assert [m.data[0] for _, m in frames] == [1, 2, 5]
    assert [t.split(": not a candump frame")[0] for t in told] == [f"{path}:{n}" for n in (2, 3, 5, 6)]
    with pytest.raises(ValueError, match=r"s.log:2: not a candump frame"):  # not asked: the first one raises
        list(iter_log_frames(path))
    late_start = tmp_path / "late.log"
    late_start.write_bytes(_SPOILED[_SPOILED.index(b"not a frame"):])
    assert first_frame_t_ns(late_start) == 1_700_000_000_020_000_000  # where a replay of it starts


def test_both_feeders_skip_bad_lines_count_them_and_send_the_frames_after(tmp_path: Path) -> None:
    from obu.can_feed import CanLogFeed

    path = tmp_path / "s.log"
    path.write_bytes(_SPOILED)
    port = free_tcp_port()
    hub = FeedHub(clock_ns=lambda: 10**18)
    with can.Bus(interface="virtual", channel=f"h{port}") as rx_hub, \
            can.Bus(interface="virtual", channel=f"t{port}") as rx_thread:
        hub_feed = hub.open_feed(path, f"h{port}", epoch_ns=0, lead_s=0.0, file_t0_ns=None, realtime=True)
        hub_feed.start()
        assert hub.pump() == 3 and hub.done
        thread_feed = CanLogFeed(path, f"t{port}", offset_ns=0, realtime=False)
        thread_feed.start()
        deadline = time.monotonic() + 5.0
        while not thread_feed.done and time.monotonic() < deadline:
            time.sleep(0.01)
        for feed, rx in ((hub_feed, rx_hub), (thread_feed, rx_thread)):
            got = []
            while (m := rx.recv(0.2)) is not None:
                got.append(m.data[0])
            assert got == [1, 2, 5], feed
            assert feed.done and feed.counters["feed_frames_sent"] == 3
            assert feed.counters["feed_bad_lines"] == 4 and feed.counters["feed_read_errors"] == 0
            assert feed.error is not None and f"{path}:2: not a candump frame" in feed.error
    hub.close()
