"""A CAN log whose receive clock was an hour ahead and is set back to the right time 3 s into the drive (the log of
``test_replay_cli``: 12 s east at 12 m/s in lane 1 of Main Rd, its own crossing of lp_e_link_1 at 5.4 s, on the
RSUs' clock, which is the new line's): ``obu replay`` and the daemon both go on on the new time line, and the
crossing after the step calibrates."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import zenoh

from cvis.net import ZenohSettings, zenoh_config
from obu.daemon import ObuDaemon
from obu.sample import MotionSample
from obu.settings import load_resources, load_settings
from obu.tracker import Tracker
from protocol.codec import decode_position_report
from protocol.position import PositionStatus
from road_db import default_db_path
from tests.conftest import free_tcp_port
from tests.obu.replayed_daemon import replay_to_end
from tests.obu.test_replay_cli import T0_S, _calibration_line, _crossing_ns, _obu, _write_can_log, true_x

HOUR_S = 3600
STEP_S = 3.0
"""Seconds into the drive at which the clock is set back (before the crossing at 5.4 s)."""
_STAMP = re.compile(rb"^\((\d+\.\d+)\)")


@pytest.fixture(scope="module")
def stepped(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("time_line")
    plain = d / "plain.log"
    n = _write_can_log(plain)
    out = []
    for line in plain.read_bytes().splitlines(keepends=True):
        m = _STAMP.match(line)
        assert m is not None, line
        t = float(m.group(1))
        if t < T0_S + STEP_S:  # an hour ahead until the step
            line = b"(%.6f)" % (t + HOUR_S) + line[m.end():]
        out.append(line)
    log = d / "stepped.log"
    log.write_bytes(b"".join(out))
    cal = d / "cal.jsonl"
    cal.write_text(_calibration_line("lp_e_link_1", _crossing_ns(25.0), 0) + "\n")
    assert n > 1500
    return {"dir": d, "can": log, "cal": cal}


def test_obu_replay_goes_on_on_the_new_time_line_and_calibrates_there(stepped: dict[str, Path]) -> None:
    out = stepped["dir"] / "positions.jsonl"
    proc = _obu("replay", "--profile", "cvis_sim_car", "--can", str(stepped["can"]), "--road-db",
                str(default_db_path()), "--calibrations", str(stepped["cal"]), "--out", str(out), "--start-section",
                "e_link")
    assert proc.returncode == 0, proc.stderr
    assert "1 accepted, 1 rejected" in proc.stderr, proc.stderr  # on the old line (no state) and the new
    assert "1 calibrations delivered early on the old time line were offered again" in proc.stderr, proc.stderr
    reports = [decode_position_report(line.encode()) for line in out.read_text().splitlines()]
    old = [r for r in reports if r.t_ns >= round((T0_S + HOUR_S) * 1e9)]
    new = [r for r in reports if r.t_ns < round((T0_S + 20.0) * 1e9)]
    assert len(old) == 29 and len(new) == 89 and len(old) + len(new) == len(reports)  # 10 Hz on both lines
    assert "time_line_restarted" in new[0].flags
    tracked = [r for r in new if r.t_ns > _crossing_ns(25.0) + 2_100_000_000]
    assert len(tracked) > 30
    assert tracked[0].status is PositionStatus.TRACKING  # as on the log without the step (test_replay_cli)
    for r in tracked:
        assert r.status is not PositionStatus.ACQUIRING
        assert (r.section_id, r.lane_id) == ("e_link", "e_link_1")
        assert r.x_m == pytest.approx(true_x(r.t_ns), abs=0.3)


def test_the_daemon_restarts_its_time_line_says_so_and_reports_on(stepped: dict[str, Path]) -> None:
    _, beat = replay_to_end(stepped["can"])
    c = beat.counters
    assert c["can_time_steps_back"] == 1 and c["time_line_restarts"] == 1, c
    assert c["samples"] == 599, c  # every sample but the one held at the step
    # the steering, yaw rate and vehicle speed frames between the held speed frame and the one confirming the new
    # line are still the old line's: 2 + 2 + 1 (without the restart: every frame after the step, ~1,600)
    assert c["can_out_of_order"] == 5, c
    assert c["reports_published"] >= 118, c  # both lines' reports (without the restart: 30)
    assert "can_time_stepped_back" in beat.flags


def test_a_tracker_that_raises_is_restarted_and_the_daemon_goes_on(stepped: dict[str, Path],
                                                                   caplog: pytest.LogCaptureFixture) -> None:
    """Fault injection: the tracker raises on its 100th sample (a defect of ours, not the input's). The daemon
    counts it, says so, starts a fresh tracker and goes on with every later sample (the plain half of the log)."""
    faulty: list[Tracker] = []

    def inject(daemon: ObuDaemon) -> None:
        tracker = daemon.tracker
        faulty.append(tracker)
        real_on_sample = tracker.on_sample

        def on_sample(sample: MotionSample) -> None:
            if tracker.counters["samples"] == 99:
                tracker.counters["samples"] += 1
                raise ZeroDivisionError("injected")
            real_on_sample(sample)

        tracker.on_sample = on_sample  # type: ignore[method-assign]

    daemon, beat = replay_to_end(stepped["can"], prepare=inject)
    c = beat.counters
    assert c["internal_errors"] == 1 and "internal_errors" in beat.flags, c
    assert daemon.tracker is not faulty[0]
    assert c["samples"] == 599 and c["reports_published"] >= 118, c  # the counters went on, nothing else was lost
    assert "internal error (1): ZeroDivisionError: injected -- the tracker restarts" in caplog.text


@pytest.mark.parametrize("batch", [1, 10])
def test_a_calibration_of_the_new_line_in_the_batch_of_the_step_waits_for_the_new_line(batch: int) -> None:
    """The daemon's batching (its inbox drained into ``_process``, here fed directly, no bus): a batch holding old-
    line samples, the step and a calibration received on the new line gives the calibration to the new line (fed
    to the old one it was rejected as older than its fix and the car stayed acquiring)."""
    from obu.association import AssociationConfig
    from obu.daemon_inbox import QueuedCalibration
    from obu.sample import FLAG_TIME_STEP
    from obu.tracker import Tracker, TrackerConfig
    from tests.obu import test_tracker as drive  # the synthetic drive: its car, database and crossings

    hour = HOUR_S * 10**9
    second = drive.calibration("lp_e_drop_1", drive.cross_ns(341.6) - hour, seq=1)  # the RSUs' clock: the new line's
    settings = load_settings(None, {"vehicle_id": "veh1", "can": {"interface": "virtual", "channel": "tl_batch"}})
    index, profile = load_resources(settings)
    conf = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]))
    with zenoh.open(conf) as session:
        d = ObuDaemon(settings, session, index, profile, clock_ns=lambda: 0)
        hint = AssociationConfig(start_section_id="e_link", start_lane_id="e_link_1", acquire_window_s=0.5)
        d.tracker = Tracker(drive.INDEX, drive.PROFILE, vehicle_id="veh1", params=drive.LEARNED,
                            config=TrackerConfig(fixes=drive.FIXES, reckoner=drive.PRECISE, association=hint))
        step_true = second.sent_at_ns + hour - 60_000_000  # 60 ms before the calibration arrives
        due = [(drive.OWN[0].sent_at_ns, QueuedCalibration(drive.OWN[0], drive.OWN[0].sent_at_ns)),
               (second.sent_at_ns + hour, QueuedCalibration(second, second.sent_at_ns))]
        items: list[MotionSample | QueuedCalibration] = []
        for k in range(round((420 - drive.X0) / drive.SPEED * 1e9 / drive.SAMPLE_NS) + 1):
            tt = drive.T0 + k * drive.SAMPLE_NS
            while due and due[0][0] <= tt:
                items.append(due.pop(0)[1])
            s = drive.sample(tt - hour if tt >= step_true else tt)
            if tt >= step_true and not any(isinstance(i, MotionSample) and i.flags for i in items):
                s = dataclasses.replace(s, flags=FLAG_TIME_STEP)
            items.append(s)
        ci = next(i for i, it in enumerate(items) if isinstance(it, QueuedCalibration) and it.msg is second)
        si = next(i for i, it in enumerate(items) if isinstance(it, MotionSample) and it.flags & FLAG_TIME_STEP)
        lo = si - 3 if batch > 1 else ci  # one batch: 3 old-line samples, the step sample, ..., the calibration
        for chunk in ([[it] for it in items[:lo]] + [items[lo:ci + 2]] + [[it] for it in items[ci + 2:]]):
            d._process(chunk)  # (its outcomes are logged and drained; the counters keep them)
    c = d.tracker.counters
    assert c["calibrations_accepted"] == 2 and c["fixes_applied"] == 2 and c["calibrations_rejected"] == 0, c
    assert d.tracker.calibrated and d.counters["calibrations_dropped_time_line"] == 0
