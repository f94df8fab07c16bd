"""A loop fix taken during a lane change: the evidence in the reckoned heading of the last seconds (obu.fixes)."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from obu.fixes import FixConfig, HeadingEvidence, build_fix, heading_evidence, yaw_bias_sigma_rps
from obu.profile import builtin_profile_path, load_profile
from obu.reckoning.types import ReckonedState, YawSource
from protocol.calibration import CalibrationMessage
from protocol.detector import LoopActuation
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration

INDEX = RoadIndex.build(load_road_db(default_db_path()))
GEOMETRY = load_profile(builtin_profile_path("cvis_sim_car")).geometry
T_NS = 1_700_000_000_000_000_000
BIAS = yaw_bias_sigma_rps(YawSource.STEERING, 12.5, GEOMETRY.wheelbase_m, 0.002, 0.02)  # the prior: ~9 mrad/s


def history(heading_of_s: Callable[[float], float]) -> Callable[[int], ReckonedState | None]:
    """``state_at`` of a reckoner whose heading ``dt`` seconds before ``T_NS`` was ``heading_of_s(dt)`` (5 s kept)."""
    def state_at(t_ns: int) -> ReckonedState | None:
        dt_s = (T_NS - t_ns) * 1e-9
        if dt_s < 0.0 or dt_s > 5.0:
            return None
        return ReckonedState(t_ns, 0.0, 0.0, heading_of_s(dt_s), 12.5, 0.0, 0.0, (0.0,) * 9)
    return state_at


def lane_change(dt_s: float, started_s: float = 1.2, rate_rps: float = -0.07) -> float:
    """Lane keeping (heading 0.3 rad in the odometry frame), then turning at ``rate`` from ``started_s`` ago."""
    return 0.3 + rate_rps * max(started_s - dt_s, 0.0)


def test_a_change_from_a_steady_heading_is_evidence_of_a_lane_change() -> None:
    ev = heading_evidence(history(lane_change), T_NS, BIAS)
    assert ev is not None and ev.significance > FixConfig().manoeuvre_evidence_sigmas
    assert -0.07 * 1.2 - 0.005 < ev.change_rad < -0.06  # the most significant lookback covers most of the change
    # lane keeping with the unlearned bias (a slow drift) and the weave is no evidence
    drift = heading_evidence(history(lambda dt: 0.3 - BIAS * dt), T_NS, BIAS)
    assert drift is not None and drift.significance < 2.0


def test_the_end_of_a_turn_or_the_road_before_the_section_is_no_evidence() -> None:
    # out of a left turn: the heading was still changing before each lookback (not steady): no lookback counts
    turn = heading_evidence(history(lambda dt: 0.3 - 0.25 * dt), T_NS, BIAS)
    assert turn is None or turn.significance < FixConfig().manoeuvre_evidence_sigmas
    # a lane change begun 1.2 s ago, but the body has been on the loop's section for 0.4 s only: the heading before
    # may be the junction's, so no lookback reaches back to lane keeping on this road
    assert heading_evidence(history(lane_change), T_NS, BIAS, on_section_s=0.4) is None
    assert heading_evidence(lambda t_ns: None, T_NS, BIAS) is None


def _msg() -> CalibrationMessage:
    loop = INDEX.loop("lp_e_link_1")
    act = LoopActuation(sender_id="det", seq=0, sent_at_ns=T_NS, rsu_id=loop.rsu_id, loop_id=loop.id, on_time_ns=T_NS)
    return build_calibration(INDEX, act, sender_id=loop.rsu_id, seq=1, sent_at_ns=T_NS + 5_000_000)


def test_the_fix_heading_follows_the_evidence_and_its_sigma_covers_it() -> None:
    msg = _msg()
    plain = build_fix(INDEX, msg, GEOMETRY, speed_mps=12.5)
    lc = HeadingEvidence(-0.08, 0.015, 1.0)
    fix = build_fix(INDEX, msg, GEOMETRY, speed_mps=12.5, evidence=lc)
    assert fix.road_heading_rad == pytest.approx(plain.road_heading_rad - 0.08)
    assert fix.sigma_heading_rad == pytest.approx(math.hypot(plain.sigma_heading_rad, 0.015, 0.04))
    assert (fix.x_m, fix.y_m, fix.sigma_across_m) == (plain.x_m, plain.y_m, plain.sigma_across_m)
    # below the evidence threshold: the paper's "parallel at a loop"
    weak = build_fix(INDEX, msg, GEOMETRY, speed_mps=12.5, evidence=HeadingEvidence(-0.03, 0.015, 1.0))
    assert weak == plain
    # beyond a lane change's heading: a turn, the angle unknown (the lane's heading, a wide sigma)
    turn = build_fix(INDEX, msg, GEOMETRY, speed_mps=12.5, evidence=HeadingEvidence(0.4, 0.015, 1.0))
    assert turn.road_heading_rad == plain.road_heading_rad
    assert turn.sigma_heading_rad == FixConfig().max_lane_change_heading_rad


def test_the_bias_sigma_follows_the_yaw_source() -> None:
    assert yaw_bias_sigma_rps(YawSource.STEERING, 10.0, 2.5, 0.002, 0.02) == pytest.approx(0.008)
    assert yaw_bias_sigma_rps(YawSource.GYRO, 10.0, 2.5, 0.002, 0.02) == pytest.approx(0.02)
    assert yaw_bias_sigma_rps(YawSource.FUSED, 10.0, 2.5, 0.002, 0.005) == pytest.approx(0.005)
