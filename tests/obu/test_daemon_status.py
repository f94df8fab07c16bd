"""The OBU daemon's counters and heartbeat flags, assembled from their parts (obu.daemon_status)."""

from __future__ import annotations

from obu.daemon_status import counter_name, gather_counters, heartbeat_flags
from protocol.status import MAX_COUNTERS

DAEMON = {"bad_payloads": 2, "key_mismatches": 1, "reports_published": 7}
LISTENER = {"listener_frames": 100, "decoded": 90, "time_steps_back": 1}
TRACKER = {"bad_messages": 4, "samples": 50, "accepted.start_hint": 1, "rejected.no_state": 2}


def test_counters_are_named_flat_and_bad_messages_summed() -> None:
    c = gather_counters(daemon=DAEMON, listener=LISTENER, tracker=TRACKER, feed={"feed_frames_sent": 100},
                        state=None)
    assert c["frames"] == 100 and c["can_decoded"] == 90 and c["can_time_steps_back"] == 1
    assert c["decision_accepted_start_hint"] == 1 and c["decision_rejected_no_state"] == 2
    assert c["bad_messages"] == 4 + 2 + 1 and c["reports_published"] == 7 and c["feed_frames_sent"] == 100
    assert "listener_frames" not in c and "accepted.start_hint" not in c


def test_counters_are_capped_and_never_negative() -> None:
    many = {f"c{k}": -k for k in range(2 * MAX_COUNTERS)}
    c = gather_counters(daemon={**DAEMON, **many}, listener=LISTENER, tracker=TRACKER, feed=None, state=None)
    assert len(c) == MAX_COUNTERS and min(c.values()) == 0
    assert counter_name("Decision.Accepted-Start hint" * 5) == ("decision_accepted_start_hint" * 5)[:64]


def test_flags_follow_the_counters_and_the_state() -> None:
    quiet = heartbeat_flags({}, status=None, link_up=True, can_silent=False, replay_done=False, listening_all=False)
    assert quiet == ()
    loud = heartbeat_flags({"feed_bad_lines": 1, "can_time_outliers": 2, "can_time_steps_back": 1},
                           status="tracking", link_up=False, can_silent=True, replay_done=True, listening_all=True)
    assert loud == ("status_tracking", "no_router", "can_silent", "replay_done", "listening_all", "can_log_damaged",
                    "can_time_outliers", "can_time_stepped_back")
