"""SampleListener on real python-can `virtual` buses with a Notifier: frames sent from another bus instance on the
same channel become samples, and nothing raised inside the listener or by the bus stops the Notifier."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator

import can
import pytest
from can.interfaces.virtual import VirtualBus

from obu.can.checksum import apply_checksum
from obu.can.decoder import FrameDecoder
from obu.can.listener import SampleListener
from obu.profile import builtin_profile_path, load_dbc, load_profile
from obu.sample import MotionSample

SIM = load_profile(builtin_profile_path("cvis_sim_car"))
DB = load_dbc(SIM)


def _frames(n_cycles: int, kmh: float = 72.0) -> list[can.Message]:
    steering = DB.get_message_by_name("STEERING")
    wheels = DB.get_message_by_name("WHEEL_SPEEDS")
    out = []
    for i in range(n_cycles):
        data = steering.encode(
            {"STEER_ANGLE": -45.0, "STEER_RATE": 0, "STEER_FAULT": 0, "COUNTER": i % 16, "CHECKSUM": 0}
        )
        out.append(
            can.Message(
                arbitration_id=steering.frame_id, data=apply_checksum("toyota", 0x110, data), is_extended_id=False
            )
        )
        speeds = {f"WHEEL_SPEED_{w}": kmh for w in ("FL", "FR", "RL", "RR")}
        out.append(can.Message(arbitration_id=wheels.frame_id, data=wheels.encode(speeds), is_extended_id=False))
    return out


def _wait_for(predicate: Callable[[], object], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return bool(predicate())


@pytest.fixture
def channel() -> str:
    return f"cvis-test-{uuid.uuid4().hex}"


@pytest.fixture
def buses(channel: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    with can.Bus(interface="virtual", channel=channel) as rx, can.Bus(interface="virtual", channel=channel) as tx:
        yield rx, tx


def test_listener_turns_frames_from_another_bus_into_samples(buses: tuple[can.BusABC, can.BusABC]) -> None:
    rx, tx = buses
    samples: list[MotionSample] = []
    lock = threading.Lock()

    def on_sample(s: MotionSample) -> None:
        with lock:
            samples.append(s)

    listener = SampleListener(FrameDecoder(SIM), on_sample)
    t_before_ns = time.time_ns()
    with can.Notifier(rx, [listener], timeout=0.05):
        for msg in _frames(20):
            tx.send(msg)
        assert _wait_for(lambda: len(samples) == 20)
    assert listener.frames == 40 and listener.callback_errors == 0 and listener.decoder_errors == 0
    assert all(s.wheel_speed_rl_mps == pytest.approx(20.0) for s in samples)
    assert all(s.steering_wheel_angle_rad == pytest.approx(-0.785398, abs=1e-6) for s in samples)
    # t_ns is the bus receive time (the virtual bus stamps time.time() on send)
    assert t_before_ns - 10**6 <= samples[0].t_ns <= time.time_ns()
    assert listener.counters()["samples"] == 20 and listener.counters()["listener_frames"] == 40


def test_raising_callback_does_not_stop_the_notifier(buses: tuple[can.BusABC, can.BusABC]) -> None:
    rx, tx = buses
    calls = []

    def broken(s: MotionSample) -> None:
        calls.append(s.t_ns)
        raise RuntimeError("consumer bug")

    listener = SampleListener(FrameDecoder(SIM), broken)
    other = can.BufferedReader()
    with can.Notifier(rx, [listener, other], timeout=0.05) as notifier:
        for msg in _frames(10):
            tx.send(msg)
        assert _wait_for(lambda: listener.callback_errors == 10)
        for msg in _frames(5):  # still running after ten failures
            tx.send(msg)
        assert _wait_for(lambda: listener.callback_errors == 15)
        received: list[can.Message] = []
        while len(received) < 31 and (m := other.get_message(0.3)) is not None:
            received.append(m)
        assert notifier.exception is None
    assert len(calls) == 15
    assert len(received) == 30  # the second listener got every frame
    assert listener.last_error == "RuntimeError: consumer bug"


def test_garbage_frames_do_not_stop_the_notifier(buses: tuple[can.BusABC, can.BusABC]) -> None:
    rx, tx = buses
    samples: list[MotionSample] = []
    listener = SampleListener(FrameDecoder(SIM), samples.append)
    with can.Notifier(rx, [listener], timeout=0.05):
        tx.send(can.Message(arbitration_id=0x100, data=b"\x01\x02", is_extended_id=False))  # wrong length
        tx.send(can.Message(arbitration_id=0x110, data=b"\xff" * 8, is_extended_id=False))  # bad checksum
        tx.send(can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False))
        tx.send(can.Message(is_error_frame=True))
        for msg in _frames(3):
            tx.send(msg)
        assert _wait_for(lambda: len(samples) == 3)
    c = listener.counters()
    assert c["wrong_length"] == 1 and c["checksum_errors"] == 1 and c["listener_ignored"] == 2


class _FlakyBus(VirtualBus):
    """A real virtual bus whose first read fails, as a driver error would."""

    failures = 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.failures:
            self.failures -= 1
            raise can.CanOperationError("driver hiccup")
        result: tuple[can.Message | None, bool] = super()._recv_internal(timeout)
        return result


def test_bus_error_is_counted_and_the_notifier_goes_on(channel: str) -> None:
    samples: list[MotionSample] = []
    listener = SampleListener(FrameDecoder(SIM), samples.append)
    with (
        _FlakyBus(channel=channel) as rx,
        can.Bus(interface="virtual", channel=channel) as tx,
        can.Notifier(rx, [listener], timeout=0.05),
    ):
        assert _wait_for(lambda: listener.bus_errors == 1)
        for msg in _frames(4):
            tx.send(msg)
        assert _wait_for(lambda: len(samples) == 4)
    assert listener.last_error == "CanOperationError: driver hiccup"


def test_a_bus_that_keeps_failing_does_not_spin_the_notifier(channel: str) -> None:
    pauses: list[float] = []

    def pause(seconds: float) -> None:  # a real pause, recorded
        pauses.append(seconds)
        time.sleep(seconds)

    samples: list[MotionSample] = []
    listener = SampleListener(FrameDecoder(SIM), samples.append, sleep=pause, error_backoff_s=(0.01, 0.08))
    bus = _FlakyBus(channel=channel)
    bus.failures = 10**9  # unplugged: every read fails
    with bus, can.Notifier(bus, [listener], timeout=0.05):
        time.sleep(0.6)
    # without the pause python-can retries at once: hundreds of thousands of errors a second
    assert 3 <= listener.bus_errors <= 15, listener.bus_errors
    assert pauses[:4] == [0.01, 0.02, 0.04, 0.08] and max(pauses) == 0.08  # doubling, capped


def test_a_good_frame_ends_the_error_streak(channel: str) -> None:
    pauses: list[float] = []
    listener = SampleListener(FrameDecoder(SIM), lambda _s: None, sleep=pauses.append)
    for _ in range(3):
        listener.on_error(can.CanOperationError("down"))
    listener.on_message_received(_frames(1)[0])
    listener.on_error(can.CanOperationError("down again"))
    listener.record_bus_error(can.CanOperationError("polled: counted, no pause"))
    assert pauses == [0.01, 0.02, 0.04, 0.01] and listener.bus_errors == 5
