"""Our reckoner on synthetic drives with known answers (circles, scale and offset errors, noise statistics)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from pydantic import ValidationError

from obu.reckoning.ekf import Reckoner
from obu.reckoning.types import FixStatus, LearnedParams, LoopFix, ReckonerConfig, YawSource
from obu.sample import MotionSample
from obu.vehicle import VehicleGeometry

GEOM = VehicleGeometry(wheelbase_m=2.65, track_m=1.57, front_overhang_m=0.95, steering_ratio_table=[(0.0, 16.9)])
LEVER = 2.65 + 0.95


def straight_samples(
    duration_s: float,
    rate_hz: float = 50.0,
    speed_mps: float = 15.0,
    wheel_scale: float = 1.0,
    steering_rad: float = 0.0,
    yaw_rate_rps: float | None = None,
) -> list[MotionSample]:
    n = int(duration_s * rate_hz) + 1
    meas = speed_mps / wheel_scale
    return [
        MotionSample(
            t_ns=round(i * 1e9 / rate_hz),
            wheel_speed_fl_mps=meas,
            wheel_speed_fr_mps=meas,
            wheel_speed_rl_mps=meas,
            wheel_speed_rr_mps=meas,
            steering_wheel_angle_rad=steering_rad,
            yaw_rate_rps=yaw_rate_rps,
        )
        for i in range(n)
    ]


def straight_fix(t_ns: int, speed_mps: float, heading_rad: float = 0.0, **sig: float) -> LoopFix:
    """Truth: rear axle from the origin along ``heading_rad`` at constant speed; the bumper is LEVER ahead."""
    d = speed_mps * t_ns * 1e-9 + LEVER
    return LoopFix(t_ns, d * math.cos(heading_rad), d * math.sin(heading_rad), heading_rad, **sig)


def run_with_fixes(rk: Reckoner, samples: list[MotionSample], fixes: list[LoopFix], delay_ns: int) -> list:
    results = []
    k = 0
    for s in samples:
        rk.step(s)
        while k < len(fixes) and fixes[k].t_ns + delay_ns <= s.t_ns:
            results.append(rk.apply_fix(fixes[k]))
            k += 1
    return results


@pytest.mark.parametrize("rate_hz", [10.0, 100.0])
def test_constant_curvature_circle_is_exact_at_any_rate(rate_hz: float) -> None:
    gamma = math.radians(90.0)
    kappa = math.tan(gamma / 16.9) / 2.65
    v = 8.0
    rk = Reckoner(GEOM)
    for s in straight_samples(20.0, rate_hz=rate_hz, speed_mps=v, steering_rad=gamma):
        rk.step(s)
    st = rk.state()
    assert st is not None
    arc = v * 20.0
    assert st.distance_m == pytest.approx(arc, rel=1e-12)
    assert st.x_m == pytest.approx(math.sin(kappa * arc) / kappa, abs=1e-9)
    assert st.y_m == pytest.approx((1.0 - math.cos(kappa * arc)) / kappa, abs=1e-9)
    assert st.yaw_rate_rps == pytest.approx(v * kappa, rel=1e-12)
    assert math.cos(st.heading_rad - kappa * arc) == pytest.approx(1.0, abs=1e-15)


def test_understeer_gradient_reduces_curvature_as_modelled() -> None:
    gamma, v, k_us = math.radians(60.0), 20.0, 0.004
    rk = Reckoner(GEOM, params=LearnedParams(understeer_gradient_s2pm=k_us))
    for s in straight_samples(5.0, speed_mps=v, steering_rad=gamma):
        rk.step(s)
    st = rk.state()
    assert st is not None
    assert st.yaw_rate_rps == pytest.approx(v * math.tan(gamma / 16.9) / (2.65 + k_us * v * v), rel=1e-12)


def test_first_fix_initialises_pose_from_the_loop() -> None:
    rk = Reckoner(GEOM, start_pose=(100.0, -50.0, 2.0))
    samples = straight_samples(3.0)
    for s in samples:
        rk.step(s)
    assert not rk.initialised
    fix = LoopFix(1_000_000_000, 10.0, 20.0, 0.5, sigma_along_m=0.2, sigma_across_m=0.4, sigma_heading_rad=0.01)
    res = rk.apply_fix(fix)
    assert res.status is FixStatus.INITIALISED and res.applied and math.isnan(res.mahalanobis)
    assert rk.initialised
    past = rk.state_at(1_000_000_000)
    assert past is not None
    assert past.front_bumper_xy(GEOM) == pytest.approx((10.0, 20.0), abs=1e-9)
    assert past.heading_rad == pytest.approx(0.5, abs=1e-12)
    sig_along, sig_across = past.sigma_along_across_m(0.5)
    # rear axle = bumper - lever: across gets the lever arm times the heading sigma
    assert sig_along == pytest.approx(0.2, rel=1e-6)
    assert sig_across == pytest.approx(math.hypot(0.4, LEVER * 0.01), rel=1e-6)
    now = rk.state()
    assert now is not None
    # replayed 2 s at 15 m/s along the road heading
    bx, by = now.front_bumper_xy(GEOM)
    assert (bx - 10.0, by - 20.0) == pytest.approx((30.0 * math.cos(0.5), 30.0 * math.sin(0.5)), abs=1e-6)


def test_fix_before_any_sample_starts_the_time_line() -> None:
    rk = Reckoner(GEOM)
    res = rk.apply_fix(LoopFix(0, LEVER, 0.0, 0.0))
    assert res.status is FixStatus.INITIALISED
    for s in straight_samples(2.0)[1:]:
        rk.step(s)
    st = rk.state()
    assert st is not None
    assert st.x_m == pytest.approx(30.0, abs=1e-9) and st.y_m == pytest.approx(0.0, abs=1e-12)


def test_late_fix_equals_on_time_fix() -> None:
    samples = straight_samples(30.0, wheel_scale=1.03, steering_rad=math.radians(2.0))
    fixes = [straight_fix(round(k * 6.4e9), 15.0) for k in range(5)]  # between samples (50 Hz = 20 ms)
    on_time = Reckoner(GEOM)
    late = Reckoner(GEOM)
    run_with_fixes(on_time, samples, fixes, 0)
    run_with_fixes(late, samples, fixes, 700_000_000)
    a, b = on_time.state(), late.state()
    assert a is not None and b is not None
    assert (b.x_m, b.y_m, b.heading_rad) == pytest.approx((a.x_m, a.y_m, a.heading_rad), abs=1e-6)
    assert late.learned().speed_scale == pytest.approx(on_time.learned().speed_scale, abs=1e-9)


def test_speed_scale_recovered_from_the_distance_between_loops() -> None:
    samples = straight_samples(40.0, wheel_scale=1.02)  # wheel speeds read 2 % low
    fixes = [straight_fix(round(k * 100.0 / 15.0 * 1e9), 15.0) for k in range(6)]
    rk = Reckoner(GEOM)
    results = run_with_fixes(rk, samples, fixes, 200_000_000)
    assert [r.status for r in results] == [FixStatus.INITIALISED] + [FixStatus.APPLIED] * 5
    # the first inter-loop distance shows the 2 m shortfall
    assert results[1].innovation_along_m == pytest.approx(2.0, abs=0.1)
    assert results[1].mahalanobis > 0.5
    learned = rk.learned()
    assert learned.speed_scale == pytest.approx(1.02, abs=5e-4)
    assert learned.sigma_speed_scale < 2e-3
    assert abs(results[-1].innovation_along_m) < 0.1


def test_steering_offset_recovered() -> None:
    offset_sw = math.radians(1.0)  # the sensor reads +1 deg while the car drives straight
    samples = straight_samples(60.0, steering_rad=offset_sw)
    fixes = [straight_fix(round(k * 100.0 / 15.0 * 1e9), 15.0) for k in range(9)]
    rk = Reckoner(GEOM)
    results = run_with_fixes(rk, samples, fixes, 100_000_000)
    assert results[1].innovation_across_m < -1.0  # drifted left of the lane
    learned = rk.learned()
    assert learned.steering_offset_rad == pytest.approx(offset_sw / 16.9, abs=5e-5)
    assert learned.sigma_steering_offset_rad < 1e-4
    assert abs(results[-1].innovation_across_m) < 0.1


def test_gyro_bias_learned_from_fixes_and_by_fusion() -> None:
    bias = 0.01
    samples = straight_samples(40.0, yaw_rate_rps=bias)
    fixes = [straight_fix(round(k * 100.0 / 15.0 * 1e9), 15.0) for k in range(6)]
    gyro = Reckoner(GEOM, ReckonerConfig(yaw_source=YawSource.GYRO))
    run_with_fixes(gyro, samples, fixes, 0)
    assert gyro.learned().yaw_rate_bias_rps == pytest.approx(bias, abs=5e-4)
    fused = Reckoner(GEOM, ReckonerConfig(yaw_source=YawSource.FUSED))
    for s in samples[:1000]:  # no fix at all: the steering says straight, the gyro says 0.01 rad/s
        fused.step(s)
    lp = fused.learned()
    # at constant speed only gyro bias - v b / L is observable: the discrepancy is explained, mostly by the bias
    # (its prior is wider than the steering offset's)
    assert lp.yaw_rate_bias_rps - 15.0 * lp.steering_offset_rad / 2.65 == pytest.approx(bias, abs=5e-4)
    assert lp.yaw_rate_bias_rps > 0.5 * bias


def test_heading_is_kept_not_reset_by_a_weak_heading_measurement() -> None:
    h = 0.05
    samples = straight_samples(10.0)
    rk = Reckoner(GEOM)
    rk.apply_fix(straight_fix(0, 15.0, h, sigma_heading_rad=1e-4))  # start along 0.05 rad
    for s in samples:
        rk.step(s)
    # a loop that says road heading 0 but is vague about it, and agrees with the position
    st = rk.state_at(5_000_000_000)
    assert st is not None
    bx, by = st.front_bumper_xy(GEOM)
    res = rk.apply_fix(LoopFix(5_000_000_000, bx, by, 0.0, sigma_heading_rad=0.5))
    assert res.applied and res.innovation_heading_rad == pytest.approx(-h, abs=1e-9)
    after = rk.state_at(5_000_000_000)
    assert after is not None
    assert after.heading_rad == pytest.approx(h, abs=2e-3)


def test_gate_rejects_far_fix_and_leaves_state() -> None:
    rk = Reckoner(GEOM, ReckonerConfig(fix_gate_mahalanobis=4.0))
    samples = straight_samples(5.0)
    rk.apply_fix(straight_fix(0, 15.0))
    for s in samples:
        rk.step(s)
    before = rk.state()
    far = straight_fix(3_000_000_000, 15.0)
    res = rk.apply_fix(LoopFix(far.t_ns, far.x_m + 20.0, far.y_m, 0.0))
    assert res.status is FixStatus.REJECTED_GATE and not res.applied
    assert res.mahalanobis > 4.0 and res.innovation_along_m == pytest.approx(20.0, abs=0.05)
    after = rk.state()
    assert before is not None and after is not None
    assert (after.x_m, after.y_m, after.heading_rad) == pytest.approx((before.x_m, before.y_m, before.heading_rad))
    ok = rk.apply_fix(far)
    assert ok.status is FixStatus.APPLIED and ok.mahalanobis < 1.0


def test_history_is_bounded_and_old_or_out_of_order_fixes_are_rejected() -> None:
    cfg = ReckonerConfig(history_s=2.0)
    rk = Reckoner(GEOM, cfg)
    samples = straight_samples(60.0, rate_hz=100.0)
    for s in samples:
        rk.step(s)
    assert rk.history_samples <= 2.0 * 100 + 2 * cfg.cov_block_samples
    assert rk.state_at(samples[-1].t_ns - 5_000_000_000) is None
    assert rk.state_at(samples[-1].t_ns + 1) is None
    res = rk.apply_fix(straight_fix(samples[-1].t_ns - 10_000_000_000, 15.0))
    assert res.status is FixStatus.REJECTED_TOO_OLD and not res.applied
    assert rk.apply_fix(straight_fix(samples[-1].t_ns - 1_000_000_000, 15.0)).applied
    assert rk.apply_fix(straight_fix(samples[-1].t_ns - 1_500_000_000, 15.0)).status is FixStatus.REJECTED_TOO_OLD
    assert rk.counters["fixes_rejected"] == 2 and rk.counters["fixes_applied"] == 1


def test_state_at_reproduces_the_past_and_changes_nothing() -> None:
    rk = Reckoner(GEOM)
    samples = straight_samples(4.0, steering_rad=math.radians(30.0))
    seen = {}
    for s in samples:
        rk.step(s)
        seen[s.t_ns] = rk.state()
    final = rk.state()
    for t in (samples[60].t_ns, samples[150].t_ns):
        past = rk.state_at(t)
        assert past is not None and seen[t] is not None
        assert (past.x_m, past.y_m, past.heading_rad) == pytest.approx(
            (seen[t].x_m, seen[t].y_m, seen[t].heading_rad), abs=1e-9
        )
        assert past.cov_xy_h == pytest.approx(seen[t].cov_xy_h, rel=1e-6, abs=1e-12)
    assert rk.state() == final


def test_out_of_order_samples_are_dropped_and_counted() -> None:
    rk = Reckoner(GEOM)
    samples = straight_samples(1.0)
    for s in samples:
        rk.step(s)
    rk.step(samples[10])
    assert rk.counters["out_of_order"] == 1 and rk.counters["samples"] == len(samples)


def test_covariance_is_consistent_with_correlated_curvature_error() -> None:
    """Monte Carlo: the true curvature carries an exponentially correlated error (not the filter's random walk);
    the reckoner sees a straight steering signal. Its cross-track errors must match its own sigma (NEES ~ 1)."""
    sigma_k, ell = 1e-3, 5.0
    cfg = ReckonerConfig(curvature_noise_pm=sigma_k, curvature_corr_m=ell)
    rng = np.random.default_rng(7)
    v, rate, n = 10.0, 20.0, 400  # 200 m, 0.5 m per sample
    ds = v / rate
    phi = math.exp(-ds / ell)
    samples = straight_samples((n - 1) / rate, rate_hz=rate, speed_mps=v)
    nees_cross, nees_h = [], []
    # calibration known (tiny sigmas): the test checks the process-noise model, not the priors
    known = LearnedParams(sigma_speed_scale=1e-9, sigma_steering_offset_rad=1e-9, sigma_understeer_gradient_s2pm=1e-9)
    for _ in range(200):
        kappa = np.empty(n - 1)
        k = rng.normal(0.0, sigma_k)
        for i in range(n - 1):
            kappa[i] = k
            k = phi * k + math.sqrt(1 - phi * phi) * sigma_k * rng.normal()
        dth = kappa * ds
        h = np.cumsum(dth)
        hm = h - 0.5 * dth
        chord = ds * np.sinc(dth / (2 * math.pi))
        y_true, h_true = float(np.sum(chord * np.sin(hm))), float(h[-1])
        rk = Reckoner(GEOM, cfg, params=known)
        for s in samples:
            rk.step(s)
        st = rk.state()
        assert st is not None
        nees_cross.append(y_true**2 / st.cov_xy_h[4])
        nees_h.append(h_true**2 / st.cov_xy_h[8])
    assert 0.6 < float(np.mean(nees_cross)) < 1.5
    assert 0.6 < float(np.mean(nees_h)) < 1.5


def test_covariance_grows_with_distance_and_is_symmetric_psd() -> None:
    rk = Reckoner(GEOM)
    rk.apply_fix(straight_fix(0, 15.0))
    sig = []
    for i, s in enumerate(straight_samples(20.0)):
        rk.step(s)
        if i % 100 == 50:
            st = rk.state()
            assert st is not None
            c = np.array(st.cov_xy_h).reshape(3, 3)
            assert np.allclose(c, c.T) and np.all(np.linalg.eigvalsh(c) > -1e-12)
            sig.append(st.sigma_along_across_m(0.0))
    assert all(b[0] > a[0] and b[1] > a[1] for a, b in itertools.pairwise(sig))


def test_config_and_params_validation() -> None:
    with pytest.raises(ValidationError, match="cov_block_samples"):
        ReckonerConfig(cov_block_samples=0)
    with pytest.raises(ValueError, match="speed_scale"):
        LearnedParams(speed_scale=3.0)
    with pytest.raises(ValueError, match="sigma_speed_scale"):
        LearnedParams(sigma_speed_scale=-1.0)


def test_fused_separates_gyro_bias_from_steering_offset_by_speed_changes() -> None:
    """No loop at all: gyro - v kappa(steer) = bias - v offset / L; with the speed swept 8-20 m/s both are found."""
    bias, offset_rw = -0.007, 2e-4  # gyro bias (rad/s); road-wheel offset: the wheel reads +offset driving straight
    rate, n = 50.0, 3000
    samples = []
    for i in range(n):
        t = i / rate
        v = 14.0 + 6.0 * math.sin(2 * math.pi * t / 30.0)
        samples.append(
            MotionSample(
                t_ns=round(t * 1e9),
                wheel_speed_rl_mps=v,
                wheel_speed_rr_mps=v,
                steering_wheel_angle_rad=offset_rw * 16.9,
                yaw_rate_rps=bias,
            )
        )
    rk = Reckoner(GEOM, ReckonerConfig(yaw_source=YawSource.FUSED))
    for s in samples:
        rk.step(s)
    lp = rk.learned()
    assert lp.yaw_rate_bias_rps == pytest.approx(bias, abs=3e-4)
    assert lp.steering_offset_rad == pytest.approx(offset_rw, abs=5e-5)
    assert lp.sigma_yaw_rate_bias_rps < 2e-3
    st = rk.state()
    assert st is not None
    # the heading stays straight (both sources corrected) and within the filter's own 3 sigma
    assert abs(st.heading_rad) < 3.0 * math.sqrt(st.cov_xy_h[8])
    assert abs(st.heading_rad) < 0.02


def test_fused_leans_on_the_gyro_once_its_bias_is_known() -> None:
    """With the bias given (tight sigma), the fused heading follows a noiseless gyro through a steering error
    that the steering-only reckoner turns into heading drift."""
    samples = straight_samples(20.0, steering_rad=math.radians(0.5), yaw_rate_rps=0.003)  # wheel off, gyro biased
    known = LearnedParams(yaw_rate_bias_rps=0.003, sigma_yaw_rate_bias_rps=1e-5)
    fused = Reckoner(GEOM, ReckonerConfig(yaw_source=YawSource.FUSED), params=known)
    steer = Reckoner(GEOM, params=known)
    for s in samples:
        fused.step(s)
        steer.step(s)
    f, st = fused.state(), steer.state()
    assert f is not None and st is not None
    assert abs(st.heading_rad) > 0.05  # 0.5 deg / 16.9 at the road wheel over 300 m
    assert abs(f.heading_rad) < 0.1 * abs(st.heading_rad)


@pytest.mark.parametrize("yaw_source", list(YawSource))
def test_state_covariance_is_the_pending_block_propagated_after_every_kind_of_change(yaw_source: YawSource) -> None:
    """state() computes only the pose block of the propagated covariance: bit for bit the block of the full
    propagation (_block_cov), after samples (within a block and at its end), fixes, pose noise, pose and lane-keeping
    updates, and a start pose; learned() the parameter sigmas of the same full propagation."""
    rk = Reckoner(GEOM, ReckonerConfig(yaw_source=yaw_source))

    def check() -> None:
        st = rk.state()
        assert st is not None
        full = rk._block_cov()
        assert np.array(st.cov_xy_h).tobytes() == np.ascontiguousarray(full[0:3, 0:3]).tobytes()
        assert rk.learned().sigma_speed_scale == math.sqrt(max(float(full[3, 3]), 0.0))

    samples = [MotionSample(t_ns=i * 20_000_000, wheel_speed_rl_mps=15.0, wheel_speed_rr_mps=15.0,
                            steering_wheel_angle_rad=0.3 * math.sin(0.05 * i), yaw_rate_rps=0.02 * math.sin(0.05 * i))
               for i in range(400)]
    seen = []
    for i, s in enumerate(samples):
        rk.step(s)
        if i == 0:
            continue
        check()
        seen.append(rk._n)
        t = s.t_ns
        if i == 50:
            assert rk.apply_fix(straight_fix(t - 100_000_000, 15.0)).status is not FixStatus.REJECTED_TOO_OLD
        elif i == 120:
            rk.add_pose_noise(sigma_xy_m=0.3, sigma_heading_rad=0.01)
        elif i == 200:
            st = rk.state()
            assert st is not None
            bx, by = st.front_bumper_xy(GEOM)
            rk.update_pose(t, bx + 0.2, by, st.heading_rad, sigma_along_m=0.5, sigma_across_m=0.3)
        elif i == 250:
            st = rk.state()
            assert st is not None
            bx, by = st.front_bumper_xy(GEOM)
            rk.update_lane_keeping(t, bx, by - 0.1, st.heading_rad, sigma_m=0.2, offset_sigma_m=0.3,
                                   offset_corr_s=5.0, restart=True)
        elif i == 300:
            rk.set_pose(1.0, 2.0, 0.3, sigma_along_m=0.5, sigma_across_m=0.2, sigma_heading_rad=0.01)
        check()
    assert 0 in seen and max(seen) > 1  # both a committed block (no pending samples) and pending ones were checked


def test_memoised_past_states_equal_a_fresh_replay_through_samples_pose_updates_and_fixes() -> None:
    """``state_at`` memoises past states; every answer must equal the replay a memo-less call makes
    (``_state_at``), after new samples, pose measurements at the current time, an applied fix and a rejected one."""
    rk = Reckoner(GEOM, ReckonerConfig(fix_gate_mahalanobis=4.0))
    samples = straight_samples(8.0, steering_rad=math.radians(20.0))
    rk.apply_fix(straight_fix(0, 15.0))
    asked = [samples[k].t_ns + 3_000_000 for k in (20, 90, 160, 240, 330)]  # between samples: interpolated

    def check() -> int:
        hits = 0
        for t in asked:
            if t >= rk.t_ns:
                continue
            had = t in rk._at_memo
            memo = rk.state_at(t)
            assert memo == rk._state_at(t)
            hits += had
        return hits

    hits = 0
    for k, s in enumerate(samples):
        rk.step(s)
        if k % 7 == 0:
            hits += check()
        if k == 200:  # a pose measurement now (keeps the past)
            st = rk.state()
            assert st is not None
            rk.update_pose(st.t_ns, st.x_m + 0.1, st.y_m, st.heading_rad, sigma_across_m=0.3)
            hits += check()
        if k == 260:  # a loop fix in the past rewrites the history after it
            past = rk.state_at(samples[230].t_ns)
            assert past is not None
            bx, by = past.front_bumper_xy(GEOM)
            assert rk.apply_fix(LoopFix(samples[230].t_ns, bx + 0.3, by, past.heading_rad)).applied
            assert not rk._at_memo
            hits += check()
        if k == 300:  # a rejected fix re-integrates too
            far = rk.state_at(samples[280].t_ns)
            assert far is not None
            res = rk.apply_fix(LoopFix(samples[280].t_ns, far.x_m + 30.0, far.y_m, far.heading_rad))
            assert res.status is FixStatus.REJECTED_GATE
            hits += check()
    assert hits > 20  # the memo was used


@pytest.mark.parametrize("yaw_source", [YawSource.STEERING, YawSource.FUSED])
def test_checkpoints_share_the_covariance_and_no_change_of_the_filter_alters_theirs(yaw_source: YawSource) -> None:
    """A checkpoint holds the covariance array itself (no copy): every change (blocks, the gyro-consistency update,
    the first fix and later ones, pose noise, pose and lane-keeping updates, a start pose) must make a new array."""
    rk = Reckoner(GEOM, ReckonerConfig(yaw_source=yaw_source))
    saved: dict[int, tuple[np.ndarray, bytes]] = {}  # id of a checkpoint's array -> it (kept alive), its bytes then

    def check() -> None:
        for _, p in rk._ckpts:
            assert saved.setdefault(id(p), (p, p.tobytes()))[1] == p.tobytes()

    for i, s in enumerate(straight_samples(6.0, steering_rad=math.radians(10.0), yaw_rate_rps=0.01)):
        rk.step(s)
        check()
        if i >= 40 and not rk.initialised and rk._n == 0:  # the first fix, now, at a block end: initialises
            assert rk.apply_fix(straight_fix(s.t_ns, 15.0)).applied
        elif i == 80:
            rk.add_pose_noise(sigma_xy_m=0.3, sigma_heading_rad=0.01)
            check()
            rk.add_pose_noise(sigma_xy_m=0.3)  # on the covariance just checkpointed
        elif i in (120, 160):
            st = rk.state()
            assert st is not None
            bx, by = st.front_bumper_xy(GEOM)
            rk.update_pose(s.t_ns, bx + 0.2, by, st.heading_rad, sigma_across_m=0.3)
            check()
            rk.update_lane_keeping(s.t_ns, bx, by - 0.1, st.heading_rad, sigma_m=0.2, offset_sigma_m=0.3,
                                   offset_corr_s=5.0, restart=i == 120)
        elif i == 200:
            rk.add_pose_noise(sigma_xy_m=0.1)
            check()
            rk.set_pose(1.0, 2.0, 0.3, sigma_along_m=0.5, sigma_across_m=0.2, sigma_heading_rad=0.01)
        elif i == 240:
            assert rk.apply_fix(straight_fix(s.t_ns - 300_000_000, 15.0)).status is not FixStatus.REJECTED_TOO_OLD
        check()
    assert len(saved) > 10
