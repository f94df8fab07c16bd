"""The reckoner's lane-keeping measurement: the driver's offset in the lane as a Gauss-Markov filter state
(obu.reckoning.pose_updates), restarted when the lane keeping begins, shared by successive measurements, gated
without side effects and re-applied when a late loop fix rewinds past it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from obu.reckoning.ekf import Reckoner
from obu.reckoning.types import LoopFix
from obu.sample import MotionSample
from obu.vehicle import VehicleGeometry

GEOM = VehicleGeometry(wheelbase_m=2.65, track_m=1.57, front_overhang_m=0.95, steering_ratio_table=[(0.0, 16.9)])
LEVER = 2.65 + 0.95
SPEED = 12.0
LANE = {"offset_sigma_m": 0.25, "offset_corr_s": 5.0}


def sample(t_ns: int) -> MotionSample:
    return MotionSample(t_ns=t_ns, wheel_speed_fl_mps=SPEED, wheel_speed_fr_mps=SPEED, wheel_speed_rl_mps=SPEED,
                        wheel_speed_rr_mps=SPEED, steering_wheel_angle_rad=0.0)


def drive(rk: Reckoner, t0_ns: int, seconds: float) -> int:
    n = round(seconds * 50)
    for i in range(1, n + 1):
        rk.step(sample(t0_ns + i * 20_000_000))
    return t0_ns + n * 20_000_000


def started() -> tuple[Reckoner, int]:
    rk = Reckoner(GEOM)
    rk.step(sample(0))
    rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=1.0, sigma_across_m=1.0, sigma_heading_rad=0.002)
    return rk, drive(rk, 0, 1.0)


def sigma_across(rk: Reckoner) -> float:
    st = rk.state()
    assert st is not None
    return st.sigma_along_across_m(0.0)[1]


def bumper_y(rk: Reckoner) -> float:
    st = rk.state()
    assert st is not None
    return st.front_bumper_xy(GEOM)[1]


def test_successive_lane_measurements_share_the_drivers_offset() -> None:
    """Ten measurements 0.2 s apart (well inside the 5 s correlation time) tell little more than one: the offset in
    the lane is common to them. As white measurements of the same sigma they would count ten times."""
    gm, t_gm = started()
    white, t_w = started()
    for k in range(10):
        for rk, t in ((gm, t_gm), (white, t_w)):
            bx = rk.state().front_bumper_xy(GEOM)[0]  # type: ignore[union-attr]
            if rk is gm:
                res = rk.update_lane_keeping(t, bx, 0.0, 0.0, sigma_m=0.05, restart=k == 0, **LANE)
            else:
                res = rk.update_pose(t, bx, 0.0, 0.0, sigma_across_m=math.hypot(0.25, 0.05))
            assert res.applied
        t_gm, t_w = drive(gm, t_gm, 0.2), drive(white, t_w, 0.2)
    one = math.hypot(0.25, 0.05)  # one measurement's worth against a 1 m prior: 0.25 m
    assert sigma_across(gm) > 0.9 * one / math.sqrt(1.0 + one**2)
    assert sigma_across(white) < 0.15  # ten of them (0.08 m), plus the heading noise of 2 s of driving


def test_the_offset_is_estimated_and_decays_while_the_lane_is_kept() -> None:
    """A car 0.3 m left of the centre line, its pose known to 5 cm: the measurement goes to the offset state, not the
    pose; then the offset estimate decays towards 0 with the correlation time (the model's mean reversion: an offset
    still seen 0.3 m later on is then, in part, put down to the reckoning's drift)."""
    rk = Reckoner(GEOM)
    rk.step(sample(0))
    rk.set_pose(0.0, 0.3, 0.0, sigma_along_m=0.05, sigma_across_m=0.05, sigma_heading_rad=0.0005)
    t = drive(rk, 0, 0.5)
    bx = rk.state().front_bumper_xy(GEOM)[0]  # type: ignore[union-attr]
    res = rk.update_lane_keeping(t, bx, 0.0, 0.0, sigma_m=0.05, restart=True, **LANE)
    assert res.applied and res.innovation_across_m == pytest.approx(-0.3, abs=0.01)
    assert bumper_y(rk) > 0.28  # the pose stays; the offset explains the measurement
    assert 0.25 < rk._wl < 0.3
    wl = rk._wl
    drive(rk, t, 5.0)
    assert rk._wl == pytest.approx(wl * math.exp(-5.0 / 5.0), rel=0.05)  # (decayed once per covariance block)


def test_a_gated_lane_measurement_changes_nothing_not_even_the_restart() -> None:
    rk, t = started()
    bx = rk.state().front_bumper_xy(GEOM)[0]  # type: ignore[union-attr]
    assert rk.update_lane_keeping(t, bx, 0.0, 0.0, sigma_m=0.05, restart=True, **LANE).applied
    before = rk.state()
    p_before = rk._p.copy()
    res = rk.update_lane_keeping(t, bx, 8.0, 0.0, sigma_m=0.05, restart=True, gate_mahalanobis=3.0, **LANE)
    assert not res.applied and res.mahalanobis > 3.0
    assert rk.state() == before
    assert np.array_equal(rk._p, p_before)


def test_bad_lane_measurements_are_named() -> None:
    rk, t = started()
    with pytest.raises(ValueError, match="offset_corr_s"):
        rk.update_lane_keeping(t, 0.0, 0.0, 0.0, sigma_m=0.05, offset_sigma_m=0.25, offset_corr_s=0.0, restart=True)
    with pytest.raises(ValueError, match="current time"):
        rk.update_lane_keeping(t - 1, 0.0, 0.0, 0.0, sigma_m=0.05, restart=True, **LANE)
    with pytest.raises(ValueError, match="not initialised"):
        fresh = Reckoner(GEOM)
        fresh.step(sample(0))
        fresh.update_lane_keeping(0, 0.0, 0.0, 0.0, sigma_m=0.05, restart=True, **LANE)


def test_lane_measurements_survive_the_replay_of_a_late_loop_fix() -> None:
    """The same fix applied on time or 1 s late (rewinding past two lane measurements) ends in the same state."""
    finals = []
    for late in (False, True):
        rk, t = started()
        t_fix = drive(rk, t, 1.0)
        fix = LoopFix(t_fix, SPEED * t_fix * 1e-9 + LEVER, 0.1, 0.0, sigma_along_m=0.1, sigma_across_m=0.3)
        if not late:
            assert rk.apply_fix(fix).applied
        t = drive(rk, t_fix, 0.4)
        for k in range(2):
            bx = rk.state().front_bumper_xy(GEOM)[0]  # type: ignore[union-attr]
            assert rk.update_lane_keeping(t, bx, 0.2, 0.0, sigma_m=0.05, restart=k == 0, **LANE).applied
            t = drive(rk, t, 0.3)
        if late:
            assert rk.apply_fix(fix).applied
        st = rk.state()
        assert st is not None
        finals.append((st.x_m, st.y_m, st.heading_rad, rk._wl, *st.cov_xy_h))
    assert finals[1] == pytest.approx(finals[0], abs=1e-9)


def test_a_heading_measurement_on_a_curve_counts_the_along_uncertainty() -> None:
    """"Parallel to the lane" on a curve (curvature 0.02 1/m): the lane heading is taken where the reckoned pose
    is, 2 m ahead of the truth, so it reads 0.04 rad more than the true heading. With the along position uncertain
    (3 m) the curvature Jacobian puts most of that innovation on the position along the curve and little on the
    heading; taken as a plain heading it would turn the (correct) heading by nearly the full 0.04 rad."""
    kappa, ahead_m = 0.02, 2.0

    def measured(curvature: float) -> tuple[float, float, float]:
        rk = Reckoner(GEOM)
        rk.step(sample(0))
        rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=3.0, sigma_across_m=0.1, sigma_heading_rad=0.03)
        st = rk.state()
        assert st is not None
        bx, by = st.front_bumper_xy(GEOM)
        res = rk.update_pose(0, bx, by, 0.0, heading_rad=kappa * ahead_m, sigma_heading_rad=0.01,
                             heading_curvature_per_m=curvature)
        assert res.applied
        new = rk.state()
        assert new is not None
        return new.heading_rad, new.x_m, res.mahalanobis

    h_plain, x_plain, maha_plain = measured(0.0)
    h_curve, x_curve, maha_curve = measured(kappa)
    assert h_plain > 0.8 * kappa * ahead_m  # all of it on the heading
    assert abs(h_curve) < 0.3 * abs(h_plain)
    assert x_curve < -1.0 and abs(x_plain) < 1e-6  # moved back along the curve (towards the truth)
    assert maha_curve < 0.5 * maha_plain  # and no longer a 3.9-sigma surprise


def test_a_replayed_heading_measurement_keeps_its_curvature() -> None:
    """A late loop fix rewinds past a curved-road heading measurement: the replay applies it again with its
    curvature Jacobian (the heading after the replay is not that of a plain heading measurement)."""
    headings = []
    for curvature in (0.0, 0.02):
        rk = Reckoner(GEOM)
        rk.step(sample(0))
        rk.set_pose(0.0, 0.0, 0.0, sigma_along_m=3.0, sigma_across_m=0.1, sigma_heading_rad=0.03)
        t = drive(rk, 0, 3.0)
        st = rk.state()
        assert st is not None
        bx, by = st.front_bumper_xy(GEOM)
        assert rk.update_pose(t, bx, by, 0.0, heading_rad=0.04, sigma_heading_rad=0.01,
                              heading_curvature_per_m=curvature).applied
        t_fix = t - 1_000_000_000
        d = SPEED * t_fix * 1e-9 + LEVER
        assert rk.apply_fix(LoopFix(t_fix, d, 0.0, 0.0, sigma_along_m=2.0, sigma_across_m=1.0)).applied
        drive(rk, t, 0.2)
        st = rk.state()
        assert st is not None
        headings.append(st.heading_rad)
    plain, curved = headings
    assert plain > 0.02 and abs(curved) < 0.5 * plain, headings


def test_the_state_is_computed_once_per_change_of_the_filter() -> None:
    """state() hands out one object while nothing changed, and a new one after a sample, a covariance-only change
    (added pose noise: same mean, same time), a pose measurement and a rewinding loop fix."""
    rk, t = started()
    first = rk.state()
    assert first is not None and rk.state() is first
    rk.add_pose_noise(sigma_xy_m=0.5)
    widened = rk.state()
    assert widened is not None and widened is not first and widened.cov_xy_h[0] > first.cov_xy_h[0] + 0.2
    assert (widened.t_ns, widened.x_m) == (first.t_ns, first.x_m)
    bx, _ = widened.front_bumper_xy(GEOM)
    assert rk.update_pose(t, bx, 0.3, 0.0, sigma_across_m=0.1).applied
    moved = rk.state()
    assert moved is not None and moved is not widened and moved.y_m > widened.y_m + 0.1
    t = drive(rk, t, 0.1)
    stepped = rk.state()
    assert stepped is not None and stepped.t_ns == t and rk.state() is stepped
    assert rk.apply_fix(LoopFix(t - 500_000_000, SPEED * (t - 500_000_000) * 1e-9 + LEVER, 0.0, 0.0,
                                sigma_along_m=0.05, sigma_across_m=0.05)).applied
    fixed = rk.state()
    assert fixed is not None and fixed is not stepped and fixed.t_ns == t
    assert fixed.cov_xy_h[0] < stepped.cov_xy_h[0]
