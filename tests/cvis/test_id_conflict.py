"""The bookkeeping of another daemon answering for one's ID (:class:`cvis.id_conflict.IdConflictWatch`)."""

from __future__ import annotations

from cvis.id_conflict import IdConflictWatch

S = 1_000_000_000


def test_asks_at_once_then_once_a_period_and_never_with_period_zero() -> None:
    w = IdConflictWatch("rsu", "r1", 10 * S)
    assert [w.due(t * S) for t in (100, 101, 109, 110, 111, 120)] == [True, False, False, True, False, True]
    off = IdConflictWatch("rsu", "r1", 0)
    assert not any(off.due(t * S) for t in range(0, 100, 7))


def test_a_conflict_starts_with_the_first_reply_and_ends_two_rounds_and_a_half_after_the_last() -> None:
    w = IdConflictWatch("obu", "car1", 10 * S)
    message = w.heard("aaaa", 5 * S)
    assert message is not None and "obu 'car1'" in message and "aaaa" in message
    assert w.heard("aaaa", 15 * S) is None  # the same conflict goes on: logged once
    assert w.heard("bbbb", 16 * S) is not None  # a third daemon with the ID: its own message
    assert w.conflicting == ("aaaa", "bbbb") and w.replies == 3
    assert w.expire(40 * S) == []  # 25 s after aaaa's last reply: one round lost is not the end
    gone = w.expire(40 * S + 1)
    assert len(gone) == 1 and "aaaa" in gone[0] and "is gone" in gone[0]
    assert w.conflicting == ("bbbb",)
    assert w.heard("aaaa", 50 * S) is not None  # back again: a new conflict, logged again
