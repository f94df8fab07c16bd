"""CAN sources: settings, buses opened by interface name, and log replay (several formats) fast and in recorded
time with an injected clock."""

from __future__ import annotations

import re
import uuid
from pathlib import Path

import can
import pydantic
import pytest

from obu.can.checksum import apply_checksum
from obu.can.decoder import FrameDecoder
from obu.can.source import (
    CanSettings,
    can_filters_for,
    iter_log_messages,
    iter_log_samples,
    message_t_ns,
    open_bus,
    read_log_samples,
    send_log,
)
from obu.profile import builtin_profile_path, load_dbc, load_profile

RAV4_LOG = Path(__file__).parents[2] / ".." / "shared" / "data" / "comma2k19-rav4-i280" / "can0.log"
SIM = load_profile(builtin_profile_path("cvis_sim_car"))
DB = load_dbc(SIM)
T0_S = 1_700_000_000.0


def _sim_messages(n_cycles: int = 25) -> list[can.Message]:
    """n_cycles 20 ms cycles of steering + wheel speeds (+ an unused ID), timestamps on a 1 ms grid."""
    steering = DB.get_message_by_name("STEERING")
    wheels = DB.get_message_by_name("WHEEL_SPEEDS")
    out = []
    for i in range(n_cycles):
        t = T0_S + 0.02 * i
        data = steering.encode(
            {"STEER_ANGLE": 5.0, "STEER_RATE": 0, "STEER_FAULT": 0, "COUNTER": i % 16, "CHECKSUM": 0}
        )
        data = apply_checksum("toyota", steering.frame_id, data)
        out.append(can.Message(timestamp=t, arbitration_id=steering.frame_id, data=data, is_extended_id=False))
        speeds = {f"WHEEL_SPEED_{w}": 36.0 + i for w in ("FL", "FR", "RL", "RR")}
        out.append(
            can.Message(
                timestamp=t + 0.001, arbitration_id=wheels.frame_id, data=wheels.encode(speeds), is_extended_id=False
            )
        )
        out.append(can.Message(timestamp=t + 0.002, arbitration_id=0x400, data=b"\x01" * 8, is_extended_id=False))
    return out


def _write_log(path: Path, messages: list[can.Message]) -> Path:
    with can.Logger(path) as writer:
        for msg in messages:
            writer.on_message_received(msg)
    return path


class FakeClock:
    """A monotonic clock that only moves when slept on."""

    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.slept.append(seconds)
        self.now += seconds


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_log_formats_replay_fast(tmp_path: Path, suffix: str) -> None:
    path = _write_log(tmp_path / f"drive{suffix}", _sim_messages())
    samples = list(iter_log_samples(SIM, path))
    assert len(samples) == 25
    # receive time: exact in candump logs, to the ms in ASC; python-can's BLF reader gives relative times only
    if suffix != ".blf":
        tolerance_ns = 1_000 if suffix == ".log" else 1_000_000
        assert samples[0].t_ns == pytest.approx((T0_S + 0.001) * 1e9, abs=tolerance_ns)
    assert samples[-1].t_ns - samples[0].t_ns == pytest.approx(0.48e9, abs=1_000)
    assert samples[3].wheel_speed_rl_mps == pytest.approx(39.0 / 3.6)
    assert all(s.steering_wheel_angle_rad == pytest.approx(0.0872665, abs=1e-6) for s in samples)


def test_read_log_samples_and_decoder_counters(tmp_path: Path) -> None:
    path = _write_log(tmp_path / "drive.log", _sim_messages())
    assert read_log_samples(SIM, path) == list(iter_log_samples(SIM, path))
    dec = FrameDecoder(SIM)
    list(iter_log_samples(SIM, path, decoder=dec))
    assert dec.counters["frames_seen"] == 75 and dec.counters["frames_skipped"] == 25 and dec.counters["samples"] == 25


@pytest.mark.skipif(not RAV4_LOG.is_file(), reason=f"real RAV4 log absent: {RAV4_LOG}")
def test_read_log_samples_rav4() -> None:
    samples = read_log_samples(load_profile(builtin_profile_path("toyota_rav4_2017")), RAV4_LOG)
    assert len(samples) == 4974


def test_realtime_replay_follows_recorded_time(tmp_path: Path) -> None:
    messages = _sim_messages()
    path = _write_log(tmp_path / "drive.log", messages)
    fake = FakeClock()
    start = fake.now
    yielded = []
    for msg in iter_log_messages(path, realtime=True, clock=fake.clock, sleep=fake.sleep):
        yielded.append((fake.now, msg.timestamp))
    assert len(yielded) == len(messages)
    for now, ts in yielded:
        assert now - start == pytest.approx(ts - T0_S, abs=1e-6)  # delivered at its recorded offset
    assert sum(fake.slept) == pytest.approx(messages[-1].timestamp - T0_S, abs=1e-6)
    assert [ts for _, ts in yielded] == pytest.approx([m.timestamp for m in messages], abs=1e-6)  # kept as recorded


def test_realtime_replay_speed_and_late_consumer(tmp_path: Path) -> None:
    path = _write_log(tmp_path / "drive.log", _sim_messages())
    fake = FakeClock()
    samples = list(iter_log_samples(SIM, path, realtime=True, speed=4.0, clock=fake.clock, sleep=fake.sleep))
    assert len(samples) == 25
    assert sum(fake.slept) == pytest.approx(0.482 / 4.0, abs=1e-6)
    # a consumer slower than the log: no sleeping at all, nothing skipped
    late = FakeClock()
    count = 0
    for _ in iter_log_messages(path, realtime=True, clock=late.clock, sleep=late.sleep):
        late.now += 0.05  # each frame takes 50 ms to process
        count += 1
    assert count == 75 and late.slept == []


def test_fast_replay_never_sleeps(tmp_path: Path) -> None:
    path = _write_log(tmp_path / "drive.log", _sim_messages())
    fake = FakeClock()
    assert len(list(iter_log_messages(path, clock=fake.clock, sleep=fake.sleep))) == 75
    assert fake.slept == []


def test_missing_log(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.log: no such file"):
        list(iter_log_messages(tmp_path / "nope.log"))


@pytest.mark.parametrize("name", ["frames.txt", "frames"])
def test_a_file_of_no_known_log_format_is_named(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_text("not a log\n", encoding="utf-8")
    with pytest.raises(ValueError, match=rf"CAN log {re.escape(str(path))}: .* not a log format python-can reads "
                                         r"\(it goes by the file name: .*\.asc, .*\.log"):
        list(iter_log_messages(path))


def test_can_settings_validation(tmp_path: Path) -> None:
    assert CanSettings(interface="socketcan", channel="can0", bitrate=500_000).interface == "socketcan"
    assert CanSettings(log_file=tmp_path / "x.log", replay="realtime").replay == "realtime"
    with pytest.raises(pydantic.ValidationError, match="either interface"):
        CanSettings()
    with pytest.raises(pydantic.ValidationError, match="not both"):
        CanSettings(interface="virtual", channel="x", log_file=tmp_path / "x.log")
    with pytest.raises(pydantic.ValidationError, match="replay"):
        CanSettings(log_file=tmp_path / "x.log", replay="slow")
    with pytest.raises(pydantic.ValidationError, match="bitrate"):
        CanSettings(interface="socketcan", channel="can0", bitrate=0)
    with pytest.raises(ValueError, match="log file"):
        open_bus(CanSettings(log_file=tmp_path / "x.log"))


def test_open_bus_virtual_with_profile_filters() -> None:
    channel = f"test-{uuid.uuid4().hex}"
    settings = CanSettings(interface="virtual", channel=channel)
    with (
        open_bus(settings) as tx,
        open_bus(settings, can_filters=can_filters_for(FrameDecoder(SIM))) as rx,
    ):
        for msg in _sim_messages(3):
            tx.send(msg)
        got = []
        while (msg := rx.recv(timeout=0.2)) is not None:
            got.append(msg)
    assert [m.arbitration_id for m in got] == [0x110, 0x100] * 3  # 0x400 filtered out
    assert all(abs(message_t_ns(m) / 1e9 - m.timestamp) < 1e-6 for m in got)


def test_send_log_onto_a_virtual_bus(tmp_path: Path) -> None:
    path = _write_log(tmp_path / "drive.log", _sim_messages(5))
    channel = f"test-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as tx, can.Bus(interface="virtual", channel=channel) as rx:
        fake = FakeClock()
        assert send_log(path, tx, realtime=True, clock=fake.clock, sleep=fake.sleep) == 15
        assert sum(fake.slept) == pytest.approx(0.082, abs=1e-6)
        got = [m for _ in range(15) if (m := rx.recv(timeout=1.0)) is not None]
    assert [m.arbitration_id for m in got] == [0x110, 0x100, 0x400] * 5


def _spoiled_log(path: Path) -> Path:
    """A candump log of the sim car's frames with a garbage line, bytes that are not UTF-8 and a time beyond int64 ns
    among them (lines 4, 8, 12)."""
    lines = _write_log(path, _sim_messages(5)).read_bytes().splitlines(keepends=True)
    lines.insert(3, b"this is garbage\n")
    lines.insert(7, b"(1700000000.5) can0 100#\xff\xfe\n")
    lines.insert(11, b"(1e30) can0 100#0000000000000000\n")
    path.write_bytes(b"".join(lines))
    return path


def test_a_bad_candump_line_is_an_error_naming_file_and_line_or_skipped_when_asked(tmp_path: Path) -> None:
    from obu.can.source import LogReadError

    path = _spoiled_log(tmp_path / "drive.log")
    with pytest.raises(LogReadError, match=rf"CAN log {re.escape(str(path))}:4: not a candump frame: "
                                           r"'this is garbage' \(ValueError: "):
        list(iter_log_messages(path))
    told: list[str] = []
    msgs = list(iter_log_messages(path, on_bad_line=told.append))
    assert len(msgs) == 15  # every frame, those after the bad lines too
    assert [t.split(": not a candump frame")[0] for t in told] == [f"CAN log {path}:{n}" for n in (4, 8, 12)]
    assert "int64" in told[2]
    samples = list(iter_log_samples(SIM, path, on_bad_line=told.append))
    assert len(samples) == 5
    import gzip

    gz = tmp_path / "drive.log.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    assert len(list(iter_log_messages(gz, on_bad_line=lambda _p: None))) == 15
    with pytest.raises(LogReadError, match=r"drive.log.gz:4: not a candump frame"):
        list(iter_log_messages(gz))


def test_a_broken_log_of_another_format_is_an_error_naming_the_file_never_the_readers_own(tmp_path: Path) -> None:
    from obu.can.source import LogReadError

    blf = tmp_path / "bad.blf"
    blf.write_bytes(b"not a blf at all")
    with pytest.raises(LogReadError, match=rf"CAN log {re.escape(str(blf))}: cannot read \(after 0 frames\): "
                                           r"struct.error: "):
        list(iter_log_messages(blf))
    asc = _write_log(tmp_path / "drive.asc", _sim_messages(3))
    text = asc.read_text().replace(" 400 ", " 4G0 ", 1)
    asc.write_text(text)
    bad_no = next(n for n, line in enumerate(text.splitlines(), 1) if " 4G0 " in line)
    with pytest.raises(LogReadError, match=rf"CAN log {re.escape(str(asc))}:{bad_no}: cannot read \(after 2 frames\)"):
        list(iter_log_messages(asc))
