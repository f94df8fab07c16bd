"""The OBU daemon's inbox (:mod:`obu.daemon_inbox`) and calibration subscriptions
(:mod:`obu.daemon_subscriptions`) on real zenoh sessions over loopback."""

from __future__ import annotations

import time

import zenoh

from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher, is_matching
from obu.daemon_inbox import BadInput, Inbox, QueuedCalibration
from obu.daemon_subscriptions import CalibrationSubscriptions
from obu.sample import MotionSample
from obu.settings import SubscriptionSettings
from protocol.codec import encode
from protocol.detector import LoopActuation
from protocol.keys import CALIBRATION_QOS, calibration_all_selector, calibration_key, calibration_section_selector
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from tests.conftest import free_tcp_port

INDEX = RoadIndex.build(load_road_db(default_db_path()))


def _sample(t_ns: int) -> MotionSample:
    return MotionSample(t_ns=t_ns, vehicle_speed_mps=10.0, steering_wheel_angle_rad=0.0)


def test_a_full_inbox_drops_and_counts_and_polled_samples_come_first() -> None:
    inbox = Inbox(maxsize=2, clock_ns=lambda: 0, max_batch=100)
    for k in range(5):
        inbox.put(_sample(k))
    assert inbox.overflow == 3
    inbox.begin_poll()
    inbox.put_sample(_sample(10))  # the main loop polls: kept aside, not queued
    got = inbox.drain(0.0)
    assert [s.t_ns for s in got if isinstance(s, MotionSample)] == [10, 0, 1]
    assert inbox.high_water == 3 and inbox.empty() and inbox.drain(0.0) == []
    inbox.put_sample(_sample(11))  # not polling: queued
    assert [s.t_ns for s in inbox.drain(0.0) if isinstance(s, MotionSample)] == [11]


def test_the_high_water_mark_is_the_queue_depth_not_the_batch() -> None:
    inbox = Inbox(maxsize=100, clock_ns=lambda: 0, max_batch=10)
    for k in range(150):
        inbox.put(_sample(k))
    assert inbox.overflow == 50
    assert len(inbox.drain(0.0)) == 10  # a batch is capped...
    assert inbox.high_water == 100  # ...but 100 waited


def test_calibrations_are_stamped_decoded_and_checked_against_their_key() -> None:
    port = free_tcp_port()
    listen = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))
    connect = zenoh_config(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], listen=[]))
    inbox = Inbox(maxsize=100, clock_ns=lambda: 42)
    counters: dict[str, int] = {}
    act = LoopActuation(sender_id="rsu_I1", seq=1, sent_at_ns=1_000, rsu_id="rsu_I1", loop_id="lp_e_link_1",
                        on_time_ns=1_000)
    msg = build_calibration(INDEX, act, sender_id="rsu_I1", seq=1, sent_at_ns=1_000)
    with zenoh.open(listen) as obu_session, zenoh.open(connect) as rsu_session:
        subs = CalibrationSubscriptions(obu_session, INDEX, SubscriptionSettings(), inbox.on_calibration, counters,
                                        "car0")
        subs.start(None)  # no start section: every calibration
        assert subs.listening_all and subs.selectors == (calibration_all_selector(),)
        good = declare_publisher(rsu_session, calibration_key("e_link", "lp_e_link_1"), CALIBRATION_QOS)
        wrong = declare_publisher(rsu_session, calibration_key("e_drop", "lp_e_drop_0"), CALIBRATION_QOS)
        deadline = time.monotonic() + 5.0
        while not (is_matching(good) and is_matching(wrong)) and time.monotonic() < deadline:
            time.sleep(0.01)
        good.put(b"\x00 not a calibration {")
        wrong.put(encode(msg))  # lp_e_link_1's message on lp_e_drop_0's key
        good.put(encode(msg))
        items: list[object] = []
        while len(items) < 3 and time.monotonic() < deadline:
            items += inbox.drain(0.05)
        # on the map: around e_link now, new subscribers first, the catch-all gone
        subs.follow("e_link")
        assert not subs.listening_all and calibration_section_selector("e_link") in subs.selectors
        assert counters["subscription_changes"] == 2
        subs.follow("e_link")  # the same section: nothing changes
        assert counters["subscription_changes"] == 2
        subs.undeclare_all()
        assert subs.selectors == ()
    assert [type(i) for i in items] == [BadInput, BadInput, QueuedCalibration]
    bad, mismatch, cal = items
    assert isinstance(bad, BadInput) and bad.code == "bad_payload"
    assert isinstance(mismatch, BadInput) and mismatch.code == "key_mismatch" and "lp_e_link_1" in mismatch.reason
    assert isinstance(cal, QueuedCalibration) and cal.msg == msg and cal.received_at_ns == 42
    assert inbox.rx_latencies_ns == [42 - msg.actuate_time_ns]  # the calibration taken; not the two refused
