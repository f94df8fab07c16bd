"""Detector hygiene rules with plain numbers: each rule's verdict, counter and fault transitions."""

from __future__ import annotations

import pytest

from protocol.detector import LoopActuation
from rsu.hygiene import Fault, Hygiene, HygieneConfig, Reason

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
S = 1_000_000_000
LOOPS = ("L1", "L2", "L3")


def act(loop: str = "L1", on_ns: int = T0, off_ns: int | None = None, rsu: str = "R1",
        faults: tuple[str, ...] = ()) -> LoopActuation:
    return LoopActuation(sender_id="det", seq=0, sent_at_ns=on_ns, rsu_id=rsu, loop_id=loop, on_time_ns=on_ns,
                         off_time_ns=off_ns, faults=faults)


def hygiene(**cfg: int | None) -> Hygiene:
    return Hygiene(HygieneConfig(**cfg), "R1", LOOPS, start_ns=T0)  # type: ignore[arg-type]


def test_valid_actuations_on_several_loops_are_accepted() -> None:
    h = hygiene()
    for i, loop in enumerate(LOOPS):
        v = h.admit(act(loop, T0 + i * S, T0 + i * S + 200 * MS), now_ns=T0 + i * S)
        assert v.accepted and v.reason is None
    h.admit(act("L1", T0 + 5 * S), now_ns=T0 + 5 * S)
    assert h.counters["actuations_accepted"] == 4
    assert sum(v for k, v in h.counters.items() if k.startswith("rejected_")) == 0


def test_chatter_within_debounce_is_merged_and_a_real_follower_is_not() -> None:
    h = hygiene(debounce_ns=20 * MS)
    assert h.admit(act("L1", T0, T0 + 3 * MS), T0).accepted
    bounce = h.admit(act("L1", T0 + 8 * MS, T0 + 150 * MS), T0 + 8 * MS)  # off 3 ms, on again 5 ms later
    assert not bounce.accepted and bounce.reason is Reason.CHATTER
    second_bounce = h.admit(act("L1", T0 + 160 * MS), T0 + 160 * MS)  # 10 ms after the merged off at 150 ms
    assert second_bounce.reason is Reason.CHATTER
    follower = h.admit(act("L1", T0 + 800 * MS), T0 + 800 * MS)
    assert follower.accepted
    assert h.counters["merged_chatter"] == 2 and h.counters["actuations_accepted"] == 2


def test_chatter_without_off_times_is_measured_from_the_on_time() -> None:
    h = hygiene(debounce_ns=20 * MS)
    assert h.admit(act("L1", T0), T0).accepted
    assert h.admit(act("L1", T0 + 19 * MS), T0).reason is Reason.CHATTER
    assert h.admit(act("L2", T0 + 5 * MS), T0).accepted  # another loop is another vehicle
    assert h.admit(act("L1", T0 + 60 * MS), T0).accepted


def test_foreign_loop_and_wrong_rsu_are_rejected() -> None:
    h = hygiene()
    v = h.admit(act("L9"), T0)
    assert v.reason is Reason.FOREIGN_LOOP and "'L9'" in v.message and "R1" in v.message
    assert h.admit(act("L1", rsu="R2"), T0).reason is Reason.WRONG_RSU
    assert h.counters["rejected_foreign_loop"] == 1 and h.counters["rejected_wrong_rsu"] == 1
    assert h.counters["actuations_accepted"] == 0


@pytest.mark.parametrize(("skew_ns", "ok"), [(0, True), (2 * S, True), (-2 * S, True), (2 * S + 1, False),
                                             (-2 * S - 1, False), (-3600 * S, False)])
def test_on_time_far_from_the_clock_is_rejected(skew_ns: int, ok: bool) -> None:
    h = hygiene(max_skew_ns=2 * S)
    v = h.admit(act("L1", T0 + skew_ns), now_ns=T0)
    assert v.accepted is ok
    if not ok:
        assert v.reason is Reason.TIME_SKEW and "from the RSU clock" in v.message
        assert h.counters["rejected_time_skew"] == 1


def test_duplicates_out_of_order_and_off_updates() -> None:
    h = hygiene()
    assert h.admit(act("L1", T0 + S), T0 + S).accepted
    off_update = h.admit(act("L1", T0 + S, T0 + S + 300 * MS), T0 + S + 300 * MS)
    assert off_update.reason is Reason.OFF_UPDATE
    assert h.admit(act("L1", T0 + S, T0 + S + 300 * MS), T0 + S).reason is Reason.DUPLICATE
    assert h.admit(act("L1", T0 + S), T0 + S).reason is Reason.DUPLICATE
    assert h.admit(act("L1", T0 + S - 500 * MS), T0 + S).reason is Reason.OUT_OF_ORDER
    assert h.admit(act("L2", T0 + S - 500 * MS), T0 + S).accepted  # order is per loop
    c = h.counters
    assert (c["off_updates"], c["rejected_duplicate"], c["rejected_out_of_order"], c["actuations_accepted"]) == (
        1, 2, 1, 2)


def test_a_flickering_loop_is_chattering_until_a_window_passes_with_fewer_bounces() -> None:
    h = hygiene(debounce_ns=20 * MS, chatter_fault_count=4, chatter_window_ns=10 * S, max_skew_ns=100 * S)
    changes = []
    for k in range(6):  # a vehicle every 2 s, each with a bounce 10 ms after its off
        on = T0 + k * 2 * S
        assert h.admit(act("L1", on, on + 100 * MS), on).accepted
        bounce = h.admit(act("L1", on + 110 * MS, on + 150 * MS), on + 110 * MS)
        assert bounce.reason is Reason.CHATTER
        changes += [(c.loop_id, c.fault, c.active) for c in bounce.faults]
    assert changes == [("L1", Fault.CHATTERING, True)]  # at the fourth bounce within 10 s, once
    assert h.faults() == {"L1": ("chattering",)} and "chattering" in h.flags()
    assert h.check(T0 + 15 * S) == []  # 3 bounces in the last 10 s (6.1, 8.1, 10.1 s): not below half of 4
    assert h.check(T0 + 17 * S) == []  # 2 (8.1, 10.1 s)
    cleared = h.check(T0 + 19 * S)  # 1 (10.1 s)
    assert [(c.fault, c.active) for c in cleared] == [(Fault.CHATTERING, False)]
    assert "1 bounce(s) in the last 10 s" in cleared[0].message and h.faults() == {}
    assert h.counters["detector_faults"] == 1 and h.counters["merged_chatter"] == 6


def test_occasional_bounces_are_no_fault_and_zero_disables_it() -> None:
    h = hygiene(debounce_ns=20 * MS, chatter_fault_count=3, chatter_window_ns=10 * S, max_skew_ns=100 * S)
    for k in range(10):  # one bounce every 6 s: never 3 in 10 s
        on = T0 + k * 6 * S
        h.admit(act("L1", on, on + 100 * MS), on)
        assert h.admit(act("L1", on + 110 * MS), on + 110 * MS).faults == ()
    off = hygiene(debounce_ns=20 * MS, chatter_fault_count=0)
    for k in range(50):
        on = T0 + k * 25 * MS  # on again 15 ms after each off: all bounces of the first
        assert off.admit(act("L1", on, on + 10 * MS), on).faults == ()
    assert off.faults() == {} and off.counters["merged_chatter"] > 0


def test_stuck_on_is_flagged_and_cleared() -> None:
    h = hygiene(stuck_on_ns=60 * S, max_skew_ns=10 * S)
    v = h.admit(act("L2", T0, T0 + 90 * S), T0)
    assert v.accepted  # a fault never rejects the vehicle
    assert [(c.loop_id, c.fault, c.active) for c in v.faults] == [("L2", Fault.STUCK_ON, True)]
    assert "occupied 90.0 s" in v.faults[0].message
    assert h.faults() == {"L2": ("stuck_on",)}
    assert h.flags() == ("stuck_on",)  # "stuck_on_L2" is no flag name (upper case)
    again = h.admit(act("L2", T0 + 100 * S, T0 + 200 * S), T0 + 100 * S)
    assert again.faults == ()  # still stuck: no new transition
    cleared = h.admit(act("L2", T0 + 300 * S, T0 + 300 * S + 200 * MS), T0 + 300 * S)
    assert [(c.fault, c.active) for c in cleared.faults] == [(Fault.STUCK_ON, False)]
    assert h.faults() == {} and h.flags() == ()
    assert h.counters["detector_faults"] == 1


def test_stuck_on_reported_by_the_feed_and_by_an_off_update() -> None:
    h = hygiene(stuck_on_ns=60 * S, max_skew_ns=1000 * S)
    assert h.admit(act("L1", T0, faults=("stuck_on",)), T0).faults[0].fault is Fault.STUCK_ON
    assert h.counters["feed_faults"] == 1
    h2 = hygiene(stuck_on_ns=60 * S)  # the default skew limit (2 s): the off update is judged by its off time
    h2.admit(act("L3", T0), T0)
    v = h2.admit(act("L3", T0, T0 + 61 * S), T0 + 61 * S)
    assert v.reason is Reason.OFF_UPDATE and [c.active for c in v.faults] == [True]
    assert h2.counters["rejected_time_skew"] == 0


def test_an_off_update_long_after_the_on_is_no_clock_problem() -> None:
    """A car waiting 30 s on the loop at a red light: the off comes 30 s after the on, on a feed that reports them
    apart. Only the off time is compared with the clock (a far one is still time_skew)."""
    h = hygiene()
    assert h.admit(act("L1", T0), T0).accepted
    v = h.admit(act("L1", T0, T0 + 30 * S), T0 + 30 * S + 5 * MS)
    assert v.reason is Reason.OFF_UPDATE and v.faults == ()
    assert (h.counters["off_updates"], h.counters["rejected_time_skew"]) == (1, 0)
    assert h.admit(act("L2", T0 + 31 * S), T0 + 31 * S).accepted
    late = h.admit(act("L2", T0 + 31 * S, T0 + 32 * S), T0 + 40 * S)  # its off reported 8 s late
    assert late.reason is Reason.TIME_SKEW and "off time -8.000 s" in late.message


def test_an_occupancy_left_open_is_stuck_on_where_the_feed_reports_offs() -> None:
    h = hygiene(stuck_on_ns=60 * S)
    h.admit(act("L1", T0, T0 + 300 * MS), T0)  # the feed reports off times (here with the on)
    h.admit(act("L1", T0 + 10 * S), T0 + 10 * S)  # on ... and never off
    assert h.check(T0 + 60 * S) == []
    [change] = h.check(T0 + 71 * S)
    assert (change.loop_id, change.fault, change.active) == ("L1", Fault.STUCK_ON, True)
    assert "with no off time" in change.message and h.flags() == ("stuck_on",)
    assert h.check(T0 + 72 * S) == []  # no new transition
    cleared = h.admit(act("L1", T0 + 80 * S, T0 + 80 * S + 200 * MS), T0 + 80 * S)
    assert [(c.fault, c.active) for c in cleared.faults] == [(Fault.STUCK_ON, False)]
    # a feed that never reports off times leaves every occupancy open: no stuck_on from that
    on_only = hygiene(stuck_on_ns=60 * S)
    on_only.admit(act("L2", T0), T0)
    assert [c.fault for c in on_only.check(T0 + 600 * S)] == []


def test_per_loop_flags_use_valid_flag_names_only() -> None:
    h = Hygiene(HygieneConfig(stuck_on_ns=S), "R1", ["lp_a_0", "Loop-B"], T0)
    h.admit(act("lp_a_0", T0, T0 + 2 * S), T0)
    h.admit(act("Loop-B", T0, T0 + 2 * S), T0)
    assert h.flags() == ("stuck_on", "stuck_on_lp_a_0")  # "stuck_on_Loop-B" is not a flag name


def test_a_loop_silent_while_the_others_are_active_is_flagged_then_cleared() -> None:
    h = hygiene(silent_ns=60 * S, max_skew_ns=S)
    assert h.check(T0 + 100 * S) == []  # nobody active: quiet road, not a fault
    for t_s in range(100, 200, 10):
        h.admit(act("L1", T0 + t_s * S), T0 + t_s * S)
        h.admit(act("L2", T0 + t_s * S + S // 2), T0 + t_s * S + S // 2)
    changes = h.check(T0 + 200 * S)
    assert [(c.loop_id, c.fault, c.active) for c in changes] == [("L3", Fault.SILENT, True)]
    assert "no actuation for 200 s while other loops are active" in changes[0].message
    assert h.check(T0 + 201 * S) == []  # already flagged
    assert h.flags() == ("silent",)
    back = h.admit(act("L3", T0 + 202 * S), T0 + 202 * S)
    assert [(c.fault, c.active) for c in back.faults] == [(Fault.SILENT, False)]
    assert h.faults() == {}
    assert h.counters["detector_faults"] == 1


def test_absolute_silence_limit() -> None:
    h = hygiene(silent_ns=600 * S, silent_abs_ns=30 * S)
    assert h.check(T0 + 30 * S) == []
    changes = h.check(T0 + 31 * S)
    assert sorted(c.loop_id for c in changes) == list(LOOPS)
    assert set(h.faults()) == set(LOOPS)


def test_bad_config_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="debounce_ns must be >= 0"):
        HygieneConfig(debounce_ns=-1)
