"""The first warnings of a kind in every window, then a count (:class:`cvis.log_budget.LogBudget`)."""

from __future__ import annotations

import logging

from cvis.log_budget import LogBudget

S = 1_000_000_000


def test_the_first_of_every_window_are_warnings_and_the_next_window_says_how_many_were_quieted() -> None:
    b = LogBudget(per_window=3, window_ns=60 * S)
    lines = [b.line("bad_payload", f"m{i}", i * S) for i in range(10)]
    assert [lv for lv, _ in lines] == [logging.WARNING] * 3 + [logging.DEBUG] * 7
    assert lines[0][1] == "m0 [bad_payload]"
    assert lines[2][1] == "m2 [bad_payload] (further bad_payload logged at debug level for 1 min)"
    assert b.line("other", "x", 11 * S)[0] == logging.WARNING  # kinds are counted apart
    level, text = b.line("bad_payload", "m60", 60 * S)  # a new window: a warning again, with the count
    assert level == logging.WARNING
    assert text == "m60 [bad_payload] (7 more bad_payload since its last warning, logged at debug level)"
    assert b.line("bad_payload", "m61", 61 * S) == (logging.WARNING, "m61 [bad_payload]")  # told once


def test_a_long_quiet_daemon_warns_again_at_the_next_bad_input() -> None:
    b = LogBudget(per_window=1, window_ns=60 * S)
    assert b.line("k", "a", 0)[0] == logging.WARNING
    assert b.line("k", "b", 1 * S)[0] == logging.DEBUG
    assert b.line("k", "c", 3600 * S) == (logging.WARNING, "c [k] (1 more k since its last warning, logged at debug "
                                                              "level) (further k logged at debug level for 1 min)")
