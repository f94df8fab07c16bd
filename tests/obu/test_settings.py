"""OBU settings: the start pose ([start] x_m / y_m / heading_deg, or section_id / lane_id / s_m) and its use by the
tracker (acquire = "pose": the first crossing is gated on the reckoned position)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pydantic import ValidationError

from obu.association import AcquireMode, Decision
from obu.sample import MotionSample
from obu.settings import (
    SettingsError,
    StartHint,
    apply_start_pose,
    load_resources,
    load_settings,
    start_pose,
    tracker_config,
)
from obu.tracker import Tracker
from protocol.calibration import CalibrationMessage
from protocol.detector import LoopActuation
from road_db.index import RoadIndex
from rsu.calibration import build_calibration

T0 = 1_700_000_000_000_000_000
SPEED = 12.0
X0 = -100.0  # front bumper at T0: e_west (x = -220 .. -20) at s = 120, lane 1 (y = -5.25)
BASE = 'vehicle_id = "car0"\n[can]\ninterface = "virtual"\n'


def _settings(tmp_path: Path, start: str, extra: str = "") -> Path:
    config = tmp_path / "obu.toml"
    config.write_text(BASE.replace("[can]", extra + "[can]") + "[start]\n" + start)
    return config


def _calibration(index: RoadIndex, loop_id: str, on_ns: int, seq: int = 0) -> CalibrationMessage:
    loop = index.loop(loop_id)
    act = LoopActuation(sender_id="det", seq=seq, sent_at_ns=on_ns, rsu_id=loop.rsu_id, loop_id=loop_id,
                        on_time_ns=on_ns)
    return build_calibration(index, act, sender_id=loop.rsu_id, seq=seq, sent_at_ns=on_ns + 5_000_000)


def _drive(tracker: Tracker, msgs: list[CalibrationMessage], until_x_m: float) -> None:
    msgs = sorted(msgs, key=lambda m: m.sent_at_ns)
    for k in range(round((until_x_m - X0) / SPEED / 0.02) + 1):
        t = T0 + k * 20_000_000
        while msgs and msgs[0].sent_at_ns <= t:
            m = msgs.pop(0)
            tracker.on_calibration(m, m.sent_at_ns)
        tracker.on_sample(MotionSample(t_ns=t, wheel_speed_fl_mps=SPEED, wheel_speed_fr_mps=SPEED,
                                       wheel_speed_rl_mps=SPEED, wheel_speed_rr_mps=SPEED, vehicle_speed_mps=SPEED,
                                       steering_wheel_angle_rad=0.0, yaw_rate_rps=0.0))


def test_a_start_pose_on_a_lane_gates_the_first_crossing_on_the_position(tmp_path: Path) -> None:
    config = _settings(tmp_path, 'section_id = "e_west"\nlane_id = "e_west_1"\ns_m = 120.0\nsigma_along_m = 1.0\n')
    settings = load_settings(config)
    index, profile = load_resources(settings)
    assert settings.start.mode is AcquireMode.POSE
    assert tracker_config(settings).association.acquire is AcquireMode.POSE
    tracker = Tracker(index, profile, vehicle_id="car0", config=tracker_config(settings))
    assert apply_start_pose(tracker, settings.start, index, T0)
    own = _calibration(index, "lp_e_link_1", T0 + round((125.0 / SPEED + 0.005) * 1e9))
    beside = _calibration(index, "lp_e_link_2", own.actuate_time_ns + 100_000_000, 1)  # beside, 0.1 s later
    behind = _calibration(index, "lp_e_link_1", own.actuate_time_ns + 1_000_000_000, 2)  # 1 s behind
    _drive(tracker, [own, beside, behind], until_x_m=90.0)
    got = {(o.loop_id, o.actuate_time_ns): o for o in tracker.drain_outcomes()}
    first = got[(own.loop_id, own.actuate_time_ns)]
    # acquiring (a hint) would have called the 1 s follower's crossing of the same loop ambiguous
    assert first.decision is Decision.ACCEPTED and first.reason == "in_gate"
    assert got[(beside.loop_id, beside.actuate_time_ns)].decision is Decision.REJECTED
    assert got[(behind.loop_id, behind.actuate_time_ns)].decision is Decision.REJECTED
    # without the pose the OBU never acquires in mode "pose"
    bare = Tracker(index, profile, vehicle_id="car0", config=tracker_config(settings))
    _drive(bare, [own], until_x_m=60.0)
    assert [o.reason for o in bare.drain_outcomes()] == ["no_start_pose"]


def test_the_two_ways_of_giving_a_pose_agree_and_name_the_front_bumper(tmp_path: Path) -> None:
    settings = load_settings(_settings(tmp_path, 'x_m = -100.0\ny_m = -5.25\nheading_deg = 0.0\n'))
    index, profile = load_resources(settings)
    by_xy = start_pose(settings.start, index, profile.geometry)
    by_lane = start_pose(StartHint(section_id="e_west", lane_id="e_west_1", s_m=120.0), index, profile.geometry)
    assert by_xy is not None and by_lane is not None
    lever = profile.geometry.wheelbase_m + profile.geometry.front_overhang_m
    assert by_xy.x_m == pytest.approx(-100.0 - lever) and by_xy.y_m == pytest.approx(-5.25)
    assert (by_lane.x_m, by_lane.y_m, by_lane.heading_rad) == pytest.approx((by_xy.x_m, by_xy.y_m, 0.0), abs=1e-6)
    assert by_xy.sigma_heading_rad == pytest.approx(math.radians(5.0))
    assert start_pose(StartHint(section_id="e_west"), index, profile.geometry) is None  # a hint, no pose
    assert StartHint(section_id="e_west").mode is AcquireMode.HINT and StartHint().mode is AcquireMode.FIRST


@pytest.mark.parametrize(
    ("start", "expect"),
    [
        ('x_m = 1.0\ny_m = 2.0\n', "needs all of start.x_m, start.y_m, start.heading_deg"),
        ('section_id = "e_west"\ns_m = 10.0\n', "needs start.section_id and start.lane_id"),
        ('acquire = "pose"\nsection_id = "e_west"\n', "start.acquire 'pose' needs a pose"),
        ('acquire = "hint"\nsection_id = "e_west"\nlane_id = "e_west_1"\ns_m = 10.0\n', "not 'hint'"),
        ('section_id = "e_west"\nlane_id = "e_west_1"\ns_m = 10.0\nx_m = 1.0\ny_m = 2.0\nheading_deg = 0.0\n',
         "not both"),
        ('x_m = 1.0\ny_m = 2.0\nheading_deg = 0.0\nsigma_across_m = 0.0\n', "start.sigma_across_m"),
    ],
)
def test_bad_start_poses_are_named(tmp_path: Path, start: str, expect: str) -> None:
    with pytest.raises(SettingsError) as err:
        load_settings(_settings(tmp_path, start))
    assert expect in str(err.value), err.value


def test_start_poses_are_checked_against_the_database_and_the_method(tmp_path: Path) -> None:
    settings = load_settings(_settings(tmp_path, 'section_id = "e_west"\nlane_id = "e_west_1"\ns_m = 250.0\n'))
    with pytest.raises(SettingsError, match=r"start\.s_m: 250 m is beyond the end of section 'e_west'"):
        load_resources(settings)
    with pytest.raises(SettingsError, match="needs method 'ours'"):
        load_settings(_settings(tmp_path, 'x_m = 1.0\ny_m = 2.0\nheading_deg = 0.0\n', 'method = "paper"\n'))
    with pytest.raises(ValidationError):
        StartHint(x_m=1.0, y_m=2.0, heading_deg=0.0, acquire="first")


# --- the start pose on the command line (`cvis obu run --start-pose / --start-s`) -----------------------------------


@pytest.mark.parametrize("flags, expect", [
    (["--start-pose", "1,2"], "error: --start-pose '1,2': expected X,Y,HEADING_DEG"),
    (["--start-pose", "1,2,nan"], "error: --start-pose '1,2,nan': expected X,Y,HEADING_DEG"),
    (["--start-pose", "a,b,c"], "error: --start-pose 'a,b,c': expected X,Y,HEADING_DEG"),
    (["--start-s", "10", "--start-section", "e_link"], "start.s_m (a pose on a lane) needs start.section_id and "
                                                         "start.lane_id"),
    (["--start-pose", "1,2,3", "--start-s", "10", "--start-section", "e_link", "--start-lane", "e_link_1"],
     "either as x_m/y_m/heading_deg or as a lane's s_m, not both"),
])
def test_start_pose_flags_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str],
                                      expect: str) -> None:
    from cvis.cli import main as cvis_main

    config = tmp_path / "obu.toml"
    config.write_text('vehicle_id = "car0"\n[can]\ninterface = "virtual"\n')
    assert cvis_main(["obu", "run", "--config", str(config), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and expect in err, err


def test_start_pose_flag_becomes_the_start_settings(tmp_path: Path) -> None:
    from obu.cli import _pose_overrides

    config = tmp_path / "obu.toml"
    config.write_text('vehicle_id = "car0"\n[can]\ninterface = "virtual"\n')
    s = load_settings(config, {"start": {"section_id": "e_link", **_pose_overrides("12.5,-3,90")}})
    assert (s.start.x_m, s.start.y_m, s.start.heading_deg) == (12.5, -3.0, 90.0)
    assert s.start.has_pose and s.start.mode.value == "pose"
