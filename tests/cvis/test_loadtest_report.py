"""Pure parts of the load-test report (cvis.loadtest_report)."""

from __future__ import annotations

from cvis.loadtest_report import position_loss
from cvis.scoring import calibration_counts
from protocol.status import Heartbeat


def test_reports_put_after_the_status_answer_do_not_hide_a_loss() -> None:
    # car0 put seqs 1..10 by its status answer (10 reports), one of them (5) never arrived; 11 and 12 came later
    received = [("car0", s) for s in range(1, 13) if s != 5] + [("car1", s) for s in (1, 2, 3)]
    loss = position_loss({"car0": 10, "car1": 3}, {"car0": 10, "car1": 3}, received)
    assert loss["published"] == 13 and loss["received"] == 12 and loss["lost"] == 1
    assert loss["vehicles_with_loss"] == ["car0"] and loss["loss_pct"] == 100.0 / 13
    # counting every received report, as before, the two late ones made up for the lost one
    blind = position_loss({"car0": 10, "car1": 3}, {}, received)
    assert blind["lost"] == 0 and blind["received"] == 14


def test_the_last_report_seq_is_the_newest_over_a_daemons_runs_not_their_sum() -> None:
    def beat(published: int, last_seq: int) -> Heartbeat:
        return Heartbeat(sender_id="car0", seq=1, sent_at_ns=1, role="obu", uptime_s=1.0,
                         counters={"reports_published": published, "last_report_seq": last_seq})

    counts = calibration_counts({"car0": beat(5, 900)}, {"car0": [beat(7, 700)]})  # restarted once
    assert counts.obu["car0"]["reports_published"] == 12 and counts.obu["car0"]["last_report_seq"] == 900
