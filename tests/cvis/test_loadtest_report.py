"""Pure parts of the load-test report (cvis.loadtest_report)."""

from __future__ import annotations

import json
from collections import deque
from typing import Any

from cvis.loadtest_report import WORST_VEHICLES, build_report, late_share_pct, position_loss
from cvis.scoring import (
    AcceptedCrossing,
    Actuation,
    AssociationScore,
    RunScore,
    calibration_counts,
    latency_stats,
    score_association,
    score_run,
)
from protocol.calibration import CalibrationMessage, DetectionZone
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


# --- the whole report, from hand-built inputs ------------------------------------------------------------------------

T0 = 1_700_000_000_000_000_000
OFFSET = 97_000_000_000
S = 1_000_000_000


def _beat(sender: str, role: str, **counters: int) -> Heartbeat:
    return Heartbeat(sender_id=sender, seq=1, sent_at_ns=1, role=role, uptime_s=1.0, counters=counters)


def _report(score: RunScore, final: dict[str, Heartbeat | None], reports: list[tuple[int, int, str, int]],
            actuations: list[Actuation], calibrations: list[tuple[str, int]]) -> dict[str, Any]:
    return build_report(config={"obus": 1, "duration_s": 60.0}, score=score, actuations=actuations,
                        calibrations_received=calibrations, reports=reports, final_status=final, processes=[],
                        offset_ns=OFFSET)


def _score(association: dict[str, AssociationScore], final: dict[str, Heartbeat | None],
           by_rsu: dict[str, int]) -> RunScore:
    none = latency_stats([])
    return RunScore(errors={}, accuracy=[], association=association, counts=calibration_counts(final, {}),
                    calibration_latency=none, rsu_latency=none, delivery_latency=none, fix_latency=none,
                    actuations=0, calibrations_received=sum(by_rsu.values()), reports_received=0,
                    calibrations_by_rsu=by_rsu)


def test_the_association_counts_never_show_more_correct_than_crossings() -> None:
    # "a" accepted both its crossings, the second after decided_before (the run's last 2.5 s)
    acts = [Actuation("lp_a", T0 + 10 * S, ("a",)), Actuation("lp_b", T0 + 50 * S, ("a",)),
            Actuation("lp_c", T0 + 55 * S, ("a",))]
    accepted = {"a": [AcceptedCrossing("rsu_I1", "lp_a", T0 + OFFSET + 10 * S),
                      AcceptedCrossing("rsu_I1", "lp_b", T0 + OFFSET + 50 * S)]}
    assoc = score_association(["a"], accepted, acts, OFFSET, t0_ns=T0, decided_before_ns=T0 + 40 * S)
    final: dict[str, Heartbeat | None] = {"obu_a": _beat("a", "obu", calibrations_accepted=2)}
    report = _report(_score(assoc, final, {}), final, [], acts, [])["association"]
    assert report["crossings"] == 2 and report["correct"] == 2 and report["missed"] == 0
    assert report["undecided"] == 1 and report["missed_pct"] == 0.0
    assert report["correct"] + report["missed"] == report["crossings"]


def test_loss_is_broken_down_per_rsu_per_vehicle_and_per_daemon_kind() -> None:
    final: dict[str, Heartbeat | None] = {
        "rsu_I1": _beat("rsu_I1", "rsu", messages_sent=5), "rsu_I2": _beat("rsu_I2", "rsu", messages_sent=3),
        "rsu_I3": None,
        "obu_a": _beat("a", "obu", reports_published=10, last_report_seq=10),
        "obu_b": _beat("b", "obu", reports_published=4, last_report_seq=4), "obu_c": None}
    reports = [(0, 0, "a", s) for s in range(1, 11) if s not in (3, 4, 5)] + [(0, 0, "b", s) for s in (1, 2, 3, 4)]
    reports += [(0, 0, "c", 1)]  # c gave no status: its loss is unknown
    loss = _report(_score({}, final, {"rsu_I1": 4, "rsu_I2": 3, "rsu_I3": 1}), final, reports, [], [])["loss"]
    assert loss["calibrations"]["per_rsu"] == {"rsu_I1": {"sent": 5, "received": 4, "lost": 1},
                                               "rsu_I2": {"sent": 3, "received": 3, "lost": 0},
                                               "rsu_I3": {"sent": None, "received": 1, "lost": None}}
    pos = loss["positions"]
    assert pos["published"] == 14 and pos["received"] == 11 and pos["lost"] == 3  # the totals as before
    assert pos["vehicles_with_loss"] == ["a"]
    per = pos["per_vehicle"]
    assert per["vehicles"] == 2 and per["with_loss"] == 1 and per["lost_max"] == 3 and per["loss_pct_max"] == 30.0
    assert per["worst"] == [{"vehicle_id": "a", "published": 10, "received": 7, "lost": 3, "loss_pct": 30.0}]
    assert per["received_unpublished"] == ["c"]
    assert loss["status"] == {"obu": {"asked": 3, "answered": 2, "unanswered": ["obu_c"]},
                              "rsu": {"asked": 3, "answered": 2, "unanswered": ["rsu_I3"]}}
    assert loss["unanswered_status"] == ["obu_c", "rsu_I3"]


def test_the_loss_section_stays_small_at_200_vehicles() -> None:
    vids = [f"veh{k:03d}" for k in range(200)]
    final: dict[str, Heartbeat | None] = {f"obu_{v}": _beat(v, "obu", reports_published=600, last_report_seq=600)
                                          for v in vids}
    final |= {f"rsu_I{k}": _beat(f"rsu_I{k}", "rsu", messages_sent=400) for k in range(8)}
    reports = [(0, 0, v, s) for v in vids for s in range(1, 601) if s % 50]  # every vehicle lost 12
    report = _report(_score({}, final, {f"rsu_I{k}": 390 for k in range(8)}), final, reports, [], [])
    pos = report["loss"]["positions"]
    assert pos["per_vehicle"]["with_loss"] == 200 and len(pos["per_vehicle"]["worst"]) == WORST_VEHICLES
    assert len(json.dumps(report["loss"], indent=2)) < 30_000
    assert len(json.dumps(report, indent=2)) < 30_000


def test_score_run_counts_distinct_calibrations_per_rsu() -> None:
    def msg(rsu: str, loop: str, t_ns: int) -> CalibrationMessage:
        return CalibrationMessage(sender_id=rsu, seq=1, sent_at_ns=t_ns + 1000, rsu_id=rsu, actuate_time_ns=t_ns,
                                  section_id="e_link", loop_id=loop, lane_id="e_link_1",
                                  zone=DetectionZone(start_s_m=10.0, length_m=2.0))

    t = T0 + OFFSET + 10 * S
    received = [(t + 5_000_000, msg("rsu_I1", "lp_a", t)), (t + 6_000_000, msg("rsu_I1", "lp_a", t)),  # twice
                (t + 5_000_000, msg("rsu_I1", "lp_b", t)), (t + 5_000_000, msg("rsu_I2", "lp_c", t + S))]
    score = score_run(reports=[], calibrations=received, truth={}, actuations=[], offset_ns=OFFSET, t0_ns=T0,
                      final_status={}, retired_status={})
    assert score.calibrations_by_rsu == {"rsu_I1": 2, "rsu_I2": 1} and score.calibrations_received == 4


def test_the_progress_lines_late_share_is_over_the_last_seconds_not_the_whole_run() -> None:
    window: deque[tuple[float, int, int]] = deque()
    assert late_share_pct(deque(), 0.0, (400, 100)) == 25.0  # a first call: the share so far, not 0
    assert late_share_pct(window, 0.0, (0, 0)) is None  # no frame yet
    assert late_share_pct(window, 1.0, (1000, 500)) == 50.0  # a late start's backlog
    assert late_share_pct(window, 2.0, (2000, 500)) == 25.0
    for k in range(3, 12):  # caught up: no frame late from here on
        share = late_share_pct(window, float(k), (1000 * k, 500))
    assert share == 0.0  # the backlog is out of the 5 s window
    assert late_share_pct(window, 12.0, (12_000, 510)) == 10 / 5000 * 100  # 10 late of the last 5 s's frames
    assert len(window) <= 7  # the window is bounded
    assert late_share_pct(window, 13.0, (12_000, 510)) == 10 / 4000 * 100  # no frame this second: 8 s to 13 s
