"""Map aiding: the reckoner's generic pose measurement and start pose, the vehicle's understeer prior, and the
lane-keeping pseudo-measurements through the OBU core on a drive along Main Rd with a steering-sensor offset."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from obu.association import AcquireMode, AssociationConfig
from obu.map_aiding import MapAidConfig, _inflation
from obu.matching import front_bumper_cov, sigma_across_m
from obu.profile import builtin_profile_path, load_profile
from obu.reckoning.ekf import Reckoner
from obu.reckoning.types import FixStatus, LoopFix
from obu.sample import MotionSample
from obu.tracker import Tracker, TrackerConfig
from obu.vehicle import VehicleGeometry
from protocol.detector import LoopActuation
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from sim.closed_loop import VehicleRun, run_closed_loop
from sim.driver import LaneChangeSpec
from sim.ecu import REALISTIC
from sim.route import plan_route
from sim.scenarios import Scenario
from sim.world import VehicleSpec

GEOM = VehicleGeometry(wheelbase_m=2.65, track_m=1.57, front_overhang_m=0.95, steering_ratio_table=[(0.0, 16.9)])
LEVER = 2.65 + 0.95
SPEED = 12.0


def sample(t_ns: int, steering_rad: float = 0.0, speed_mps: float = SPEED) -> MotionSample:
    v = speed_mps
    return MotionSample(t_ns=t_ns, wheel_speed_fl_mps=v, wheel_speed_fr_mps=v, wheel_speed_rl_mps=v,
                        wheel_speed_rr_mps=v, steering_wheel_angle_rad=steering_rad)


def driven(rk: Reckoner, seconds: float, steering_rad: float = 0.0, t0_ns: int = 0) -> int:
    n = round(seconds * 50)
    for i in range(n + 1):
        rk.step(sample(t0_ns + i * 20_000_000, steering_rad))
    return t0_ns + n * 20_000_000


# -- the reckoner's generic measurement ------------------------------------------------------------------------
def test_a_lateral_measurement_pulls_the_bumper_onto_the_line_and_only_across() -> None:
    rk = Reckoner(GEOM)
    rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=2.0, sigma_across_m=1.0, sigma_heading_rad=0.01)
    t = driven(rk, 2.0)
    before = rk.state()
    assert before is not None
    bx, by = before.front_bumper_xy(GEOM)
    # "the front bumper is on the line y = 0.6" (heading 0): only the across component is measured
    res = rk.update_pose(t, bx + 5.0, 0.6, 0.0, sigma_across_m=0.1)
    assert res.status is FixStatus.APPLIED
    assert res.innovation_across_m == pytest.approx(0.6 - by, abs=1e-9)
    assert math.isnan(res.innovation_along_m) and math.isnan(res.innovation_heading_rad)
    after = rk.state()
    assert after is not None
    ax, ay = after.front_bumper_xy(GEOM)
    assert 0.5 < ay < 0.6  # sigma 1 m before, 0.1 m measured: most of the way
    assert ax == pytest.approx(bx, abs=0.05)  # the along position is not measured
    assert sigma_across_m(front_bumper_cov(after, GEOM), 0.0) < 0.1


def test_the_gate_rejects_and_leaves_the_state_alone() -> None:
    rk = Reckoner(GEOM)
    rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=0.2, sigma_across_m=0.2, sigma_heading_rad=0.005)
    t = driven(rk, 1.0)
    before = rk.state()
    res = rk.update_pose(t, 20.0, 3.0, 0.0, sigma_across_m=0.1, gate_mahalanobis=3.0)
    assert res.status is FixStatus.REJECTED_GATE and res.mahalanobis > 3.0
    assert rk.state() == before


def test_bad_measurements_are_named() -> None:
    rk = Reckoner(GEOM)
    with pytest.raises(ValueError, match="not initialised"):
        rk.update_pose(0, 0.0, 0.0, 0.0, sigma_across_m=0.1)
    rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=1.0, sigma_across_m=1.0, sigma_heading_rad=0.01)
    t = driven(rk, 0.5)
    with pytest.raises(ValueError, match="current time"):
        rk.update_pose(t - 1, 0.0, 0.0, 0.0, sigma_across_m=0.1)
    with pytest.raises(ValueError, match="no component"):
        rk.update_pose(t, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="together"):
        rk.update_pose(t, 0.0, 0.0, 0.0, heading_rad=0.1)
    with pytest.raises(ValueError, match="point"):
        rk.update_pose(t, 0.0, 0.0, 0.0, sigma_across_m=0.1, point="roof")
    with pytest.raises(ValueError, match="sigma_across_m"):
        rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=1.0, sigma_across_m=0.0, sigma_heading_rad=0.01)


def test_a_measurement_survives_the_replay_of_an_older_loop_fix() -> None:
    """A loop fix applied late rewinds to its actuation time; the pose measurements made since are re-applied."""
    results = []
    for with_update in (False, True):
        rk = Reckoner(GEOM)
        rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=1.0, sigma_across_m=0.5, sigma_heading_rad=0.01)
        t = driven(rk, 3.0)
        if with_update:
            st = rk.state()
            assert st is not None
            bx, _ = st.front_bumper_xy(GEOM)
            assert rk.update_pose(t, bx, 0.4, 0.0, sigma_across_m=0.05).applied
        t_fix = t - 1_000_000_000  # the crossing was 1 s ago
        d = SPEED * t_fix * 1e-9 + LEVER
        assert rk.apply_fix(LoopFix(t_fix, d, 0.0, 0.0, sigma_along_m=0.1, sigma_across_m=1.0)).applied
        driven(rk, 0.5, t0_ns=t + 20_000_000)
        st = rk.state()
        assert st is not None
        results.append(st.front_bumper_xy(GEOM)[1])
    assert abs(results[0]) < 0.05  # nothing moved it across
    assert results[1] == pytest.approx(0.4, abs=0.05)  # the measurement made after the fix time still holds


def test_added_pose_noise_widens_the_covariance() -> None:
    rk = Reckoner(GEOM)
    rk.step(sample(0))
    rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=0.1, sigma_across_m=0.1, sigma_heading_rad=0.001)
    rk.add_pose_noise(sigma_xy_m=0.3, sigma_heading_rad=0.02)
    st = rk.state()
    assert st is not None
    assert st.cov_xy_h[0] == pytest.approx(0.1**2 + 0.3**2)
    assert st.cov_xy_h[8] == pytest.approx(0.001**2 + 0.02**2)


# -- vehicle priors --------------------------------------------------------------------------------------------
def test_the_profile_understeer_gradient_is_the_reckoners_prior() -> None:
    sim_car = load_profile(builtin_profile_path("cvis_sim_car")).geometry
    assert sim_car.understeer_gradient_s2pm == pytest.approx(0.00326)
    learned = Reckoner(sim_car).learned()
    assert learned.understeer_gradient_s2pm == pytest.approx(0.00326)
    assert learned.sigma_understeer_gradient_s2pm == pytest.approx(0.0003)
    rav4 = load_profile(builtin_profile_path("toyota_rav4_2017")).geometry
    assert Reckoner(rav4).learned().sigma_understeer_gradient_s2pm == pytest.approx(0.002)
    plain = Reckoner(GEOM).learned()  # no figure: the configured prior, 0 +- 0.01
    assert (plain.understeer_gradient_s2pm, plain.sigma_understeer_gradient_s2pm) == (0.0, pytest.approx(0.01))
    with pytest.raises(ValidationError, match="go together"):
        VehicleGeometry(wheelbase_m=2.65, track_m=1.57, front_overhang_m=0.95, steering_ratio_table=[(0.0, 16.9)],
                        understeer_gradient_s2pm=0.004)


def test_the_ar1_inflation_counts_correlated_measurements_once() -> None:
    assert _inflation(0.5, 5.0) == pytest.approx((1 + math.exp(-0.1)) / (1 - math.exp(-0.1)))
    assert _inflation(60.0, 5.0) == pytest.approx(1.0, abs=1e-4)  # far apart: independent


# -- through the OBU core ----------------------------------------------------------------------------------------
INDEX = RoadIndex.build(load_road_db(default_db_path()))
PROFILE = load_profile(builtin_profile_path("cvis_sim_car"))
T0 = 1_700_000_000_000_000_000
X0 = -100.0  # front bumper at T0, lane 1 of Main Rd eastbound (y = -5.25 m), driving east


def drive_with_offset(map_aid: bool, offset_deg: float, lane_model: str = "inflated",
                      ) -> list[tuple[float, float | None, str | None]]:
    """The car drives straight east along lane 1 at 12 m/s, but its steering sensor reads ``offset_deg`` too far
    left (the reckoner's prior on the offset is +-0.002 rad at the wheel, ~1.8 deg at the steering wheel). Returns
    (true x of the bumper, reported y, reported lane) per report."""
    cfg = TrackerConfig(association=AssociationConfig(acquire=AcquireMode.FIRST),
                        map_aid=MapAidConfig(enabled=map_aid, lane_model=lane_model))
    tr = Tracker(INDEX, PROFILE, config=cfg)
    loop = INDEX.loop("lp_e_link_1")
    on_ns = T0 + round(((25.0 - X0) / SPEED + 0.005) * 1e9)
    act = LoopActuation(sender_id="det", seq=0, sent_at_ns=on_ns, rsu_id=loop.rsu_id, loop_id=loop.id,
                        on_time_ns=on_ns)
    msg = build_calibration(INDEX, act, sender_id=loop.rsu_id, seq=0, sent_at_ns=on_ns + 5_000_000)
    out = []
    sent = False
    for k in range(round((290.0 - X0) / SPEED * 50)):
        t = T0 + k * 20_000_000
        if not sent and t >= msg.sent_at_ns:
            tr.on_calibration(msg, t)
            sent = True
        tr.on_sample(sample(t, math.radians(offset_deg)))
        if k % 5 == 0:
            r = tr.report(t)
            out.append((X0 + SPEED * (t - T0) * 1e-9, r.y_m, r.lane_id))
    return out


@pytest.mark.parametrize("lane_model", ["inflated", "gauss_markov"])
def test_lane_keeping_measurements_hold_the_lane_against_a_steering_offset(lane_model: str) -> None:
    plain = drive_with_offset(False, 1.5)
    aided = drive_with_offset(True, 1.5, lane_model)
    late_plain = [y for x, y, _ in plain if x > 200.0 and y is not None]
    late_aided = [(y, lane) for x, y, lane in aided if x > 200.0 and y is not None]
    assert late_plain and late_aided
    # unaided: 1.5 deg / 15.5 = 1.7e-3 rad at the wheel bends the track by ~5 m over 200 m
    assert max(abs(y + 5.25) for y in late_plain) > 3.0
    assert max(abs(y + 5.25) for y, _ in late_aided) < 0.5
    assert all(lane == "e_link_1" for _, lane in late_aided)


# -- a lane change right after the first fix (closed loop through the sim) --------------------------------------
def lane_change_after_fix(seed: int, lc_s_m: float) -> VehicleRun:
    """A car from e_west lane 1 over the e_link loop row (near s = 5 m) at 12.5 m/s with realistic sensors (a
    steering offset the reckoner has not learned), changing into lane 2 at ``lc_s_m`` on e_link over 4 s: 1-3 s
    after the first fix. The demo's ``p0``."""
    route = plan_route(INDEX, ["e_west", "e_link", "e_drop"], start_lane_id="e_west_1", start_s_m=170.0,
                       to_lanes=["e_link_1", "e_drop_2"], end_s_m=60.0)
    spec = VehicleSpec("car0", route, depart_s=0.5, initial_speed_mps=12.5, sensors=REALISTIC, seed=seed * 1000 + 3,
                       lane_changes=(LaneChangeSpec("e_link", lc_s_m, +1, 4.0),))
    runs = run_closed_loop(INDEX, Scenario("lc_after_fix", seed, [spec], 22.0))
    assert len(runs) == 1
    return runs[0]


@pytest.mark.parametrize(("seed", "lc_s_m"), [(0, 20.0), (1, 15.0), (2, 30.0), (3, 40.0)])
def test_a_lane_change_right_after_the_first_fix_stays_lane_level(seed: int, lc_s_m: float) -> None:
    run = lane_change_after_fix(seed, lc_s_m)
    on_lane = run.positioned & (run.truth_lane != "") & ~run.in_intersection
    after = on_lane & (run.truth_lane == "e_link_2")  # from the lane change on, through e_link
    settled = after & (np.cumsum(after) > 30)  # 3 s into the new lane
    assert after.sum() > 40 and settled.sum() > 10
    # the steering offset is not learned yet: the aiding waits for evidence that the change is over (the filter's
    # own sigma across may pass the 3 m of "lost" meanwhile), then re-estimates the heading and resumes
    assert float(np.nanmax(np.abs(run.across_m[on_lane]))) < 2.0  # never much more than half a lane off
    assert float(np.nanmean(run.lane_correct[settled])) > 0.95
    assert float(np.mean(run.status[run.positioned] == "lost")) < 0.05
    assert not np.any((run.lane_correct == 0.0) & (run.status == "tracking"))  # never a wrong lane as lane-level
    assert run.counters["aid_applied"] > 5 and run.counters["aid_lane_changes"] >= 1
