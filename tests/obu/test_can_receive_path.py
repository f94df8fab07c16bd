"""The receive path's fast paths build exactly what the plain constructors build: the ReplayBus's frames (slots set
directly) against ``can.Message`` and against the bus's software-filter path, the decoder's samples (built as a
twin, :func:`obu.can.fastdecode.motion_sample_twin`) against ``MotionSample`` itself."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import can
import pytest

from obu.can.checksum import apply_checksum
from obu.can.decoder import FrameDecoder
from obu.can.listener import SampleListener
from obu.can.replay_bus import ReplayBus
from obu.profile import builtin_profile_path, load_dbc, load_profile
from obu.sample import MotionSample

SIM = load_profile(builtin_profile_path("cvis_sim_car"))
DB = load_dbc(SIM)
_SLOTS = [s for s in can.Message.__slots__ if s != "__weakref__"]


def _log(path: Path) -> Path:
    wheels = DB.get_message_by_name("WHEEL_SPEEDS")
    steering = DB.get_message_by_name("STEERING")
    lines = []
    for i in range(20):
        t = f"(1700000000.{i * 20_000 + 1:06d})"
        w = wheels.encode({f"WHEEL_SPEED_{k}": 50.0 + i for k in ("FL", "FR", "RL", "RR")})
        s = apply_checksum("toyota", 0x110, steering.encode(
            {"STEER_ANGLE": -12.5 * i, "STEER_RATE": 0, "STEER_FAULT": 0, "COUNTER": i % 16, "CHECKSUM": 0}))
        lines += [f"{t} can0 110#{s.hex().upper()} R", f"{t} can0 100#{w.hex().upper()} R",
                  f"{t} can0 12345678#0102 R", f"{t} can0 7E8#01 T"]  # extended; transmitted (kept whole)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _received(bus: ReplayBus) -> list[can.Message]:
    bus.start()
    out = []
    while (msg := bus.recv(0.0)) is not None:
        out.append(msg)
    bus.shutdown()
    return out


def _fields(msg: can.Message) -> dict[str, object]:
    return {s: getattr(msg, s) for s in _SLOTS}


def test_replayed_frames_are_the_messages_python_can_builds(tmp_path: Path) -> None:
    log = _log(tmp_path / "run.log")
    fast = _received(ReplayBus(log, realtime=False, offset_ns=123))
    # a masked filter is applied in software: the other path (_pop_due, _build, _take)
    slow = _received(ReplayBus(log, realtime=False, offset_ns=123, can_filters=[{"can_id": 0, "can_mask": 0}]))
    assert len(fast) == len(slow) == 80
    for a, b in zip(fast, slow, strict=True):
        assert _fields(a) == _fields(b)
        built = can.Message(timestamp=a.timestamp, arbitration_id=a.arbitration_id, is_extended_id=a.is_extended_id,
                            channel=a.channel, dlc=len(a.data), data=bytes(a.data), is_rx=a.is_rx)
        assert _fields(a) == _fields(built)
        assert type(a.data) is bytearray and a.equals(built)
    assert fast[2].is_extended_id and not fast[0].is_extended_id and not fast[3].is_rx
    assert fast[0].timestamp == (1_700_000_000_000_001_000 + 123) / 1e9
    fast[0].data[0] ^= 0xFF  # each frame its own payload
    assert fast[0].data != slow[0].data


def test_samples_are_motion_samples_equal_to_the_constructed_ones(tmp_path: Path) -> None:
    samples: list[MotionSample] = []
    listener = SampleListener(FrameDecoder(SIM), samples.append)
    bus = ReplayBus(_log(tmp_path / "run.log"), realtime=False)
    for msg in _received(bus):
        listener.on_message_received(msg)
    assert len(samples) == 20 and listener.counters()["samples"] == 20
    slow_samples: list[MotionSample] = []
    slow = FrameDecoder(SIM, fast=False)  # cantools decode: the same values
    for msg in _received(ReplayBus(tmp_path / "run.log", realtime=False)):
        if (s := slow.feed(msg.arbitration_id, msg.data, round(msg.timestamp * 1e9))) is not None:
            slow_samples.append(s)
    for s, other in zip(samples, slow_samples, strict=True):
        assert type(s) is MotionSample
        again = MotionSample(*(getattr(s, f.name) for f in dataclasses.fields(MotionSample)))
        assert s == again == other and hash(s) == hash(again) and repr(s) == repr(again)
        assert dataclasses.replace(s) == s
        with pytest.raises(dataclasses.FrozenInstanceError):
            s.flags = 0  # type: ignore[misc]
    assert samples[0].steering_wheel_angle_rad == 0.0 and samples[-1].steering_wheel_angle_rad < 0.0
