"""The co-simulation's inverse kinematic model (sim.sumo_cosim_motion): pure, no SUMO needed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from obu.profile import builtin_profile_path, load_profile
from sim.dynamics import VehicleParams
from sim.ecu import PERFECT, Ecu, EcuModel
from sim.sumo_cosim_motion import CarGeometry, ecu_frames, gaussian_smooth, monotone_cubic, reconstruct

CAR = CarGeometry(wheelbase_m=2.686, b_m=1.585, front_overhang_m=0.9, understeer_s2pm=0.00326)
STEP_S = 0.1


def _trace(path, speed_mps: float, duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(0.0, duration_s, STEP_S)
    x, y = path(speed_mps * t)
    return t, x, y


def _straight_then_circle(radius_m: float, straight_m: float = 100.0):
    def path(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = (s - straight_m) / radius_m
        x = np.where(s < straight_m, s, straight_m + radius_m * np.sin(a))
        y = np.where(s < straight_m, 0.0, radius_m * (1.0 - np.cos(a)))
        return x, y
    return path


def _dead_reckon(m) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the motion's speed and yaw rate from its first rear-axle pose (trapezoid, mid-heading)."""
    dt = np.diff(m.t_ns) / 1e9
    x, y, th = [float(m.x_m[0])], [float(m.y_m[0])], float(m.heading_rad[0])
    for k in range(1, len(m.t_ns)):
        v = 0.5 * (m.speed_mps[k] + m.speed_mps[k - 1])
        r = 0.5 * (m.yaw_rate_rps[k] + m.yaw_rate_rps[k - 1])
        mid = th + 0.5 * r * dt[k - 1]
        x.append(x[-1] + v * dt[k - 1] * math.cos(mid))
        y.append(y[-1] + v * dt[k - 1] * math.sin(mid))
        th += r * dt[k - 1]
    return np.array(x), np.array(y)


def test_steady_circle_gives_the_bicycle_models_steering_and_yaw_rate() -> None:
    radius, speed = 30.0, 10.0
    t, x, y = _trace(_straight_then_circle(radius), speed, 30.0)
    m = reconstruct(t, x, y, 90.0, t0_ns=0, begin_s=0.0, step_s=STEP_S, rate_hz=50.0, smooth_m=2.0, car=CAR)
    steady = m.t_ns > 25_000_000_000  # 150 m into the circle
    rear_radius = math.sqrt(radius**2 - CAR.axle_to_bumper_m**2)  # the rear axle runs inside the bumper's circle
    v_rear = speed * rear_radius / radius
    assert m.speed_mps[steady].mean() == pytest.approx(v_rear, rel=0.005)  # smoothing shortens the circle 0.2 %
    assert m.curvature_1pm[steady].mean() == pytest.approx(1.0 / rear_radius, rel=0.01)
    assert m.yaw_rate_rps[steady].mean() == pytest.approx(speed / radius, rel=0.01)
    expected = math.atan((CAR.wheelbase_m + CAR.understeer_s2pm * v_rear**2) / rear_radius)
    assert m.steer_rad[steady].mean() == pytest.approx(expected, rel=0.01)
    straight = m.t_ns < 8_000_000_000
    assert np.abs(m.steer_rad[straight]).max() < 1e-6 and np.abs(m.yaw_rate_rps[straight]).max() < 1e-6
    assert m.speed_mps[straight] == pytest.approx(speed, abs=1e-6)
    # the front bumper is the (smoothed) input path, and the signals integrate back to the rear axle's path
    assert np.hypot(m.front_x_m - np.interp(m.t_ns / 1e9, t, x), m.front_y_m - np.interp(m.t_ns / 1e9, t, y)).max() \
        < 0.1
    xr, yr = _dead_reckon(m)
    assert np.hypot(xr - m.x_m, yr - m.y_m).max() < 0.05


def test_a_sumo_lane_change_kink_is_rounded_off() -> None:
    """SUMO's lane change: the bumper slides sideways at a constant 1.07 m/s for 3 s, switched on and off."""
    t = np.arange(0.0, 12.0, STEP_S)
    x = 13.0 * t
    y = np.clip((t - 4.0) / 3.0, 0.0, 1.0) * 3.2
    m = reconstruct(t, x, y, 90.0, t0_ns=0, begin_s=0.0, step_s=STEP_S, rate_hz=50.0, smooth_m=2.0, car=CAR)
    assert m.max_deviation_m < 0.1
    assert m.steer_clipped == 0
    assert np.abs(m.yaw_rate_rps).max() < 0.3  # a kink would be an impulse
    assert float(m.heading_rad[-1]) == pytest.approx(0.0, abs=1e-3)
    xr, yr = _dead_reckon(m)
    assert np.hypot(xr - m.x_m, yr - m.y_m).max() < 0.05


def test_standing_still_holds_the_pose_and_the_steering() -> None:
    t = np.arange(0.0, 20.0, STEP_S)
    s = np.where(t < 5.0, 10.0 * t, 50.0)  # drives 50 m, then stands
    x, y = _straight_then_circle(20.0, 30.0)(s)
    m = reconstruct(t, x, y, 90.0, t0_ns=0, begin_s=0.0, step_s=STEP_S, rate_hz=50.0, smooth_m=2.0, car=CAR)
    still = m.t_ns > 7_000_000_000
    assert np.abs(m.speed_mps[still]).max() < 1e-9 and np.abs(m.yaw_rate_rps[still]).max() < 1e-9
    assert np.ptp(m.x_m[still]) < 1e-9 and np.ptp(m.heading_rad[still]) < 1e-9
    assert m.steer_rad[still].min() > 0.05  # the wheels stay turned into the curve it stopped in
    assert np.all(m.speed_mps > -1e-9)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 3.0), min_size=3, max_size=40))
def test_monotone_cubic_never_runs_backwards(steps: list[float]) -> None:
    y = np.concatenate(([0.0], np.cumsum(steps)))
    u = np.linspace(0.0, len(y) - 1, 20 * len(y))
    out = monotone_cubic(y, u)
    assert np.all(np.diff(out) >= -1e-9)
    assert monotone_cubic(y, np.arange(len(y), dtype=np.float64)) == pytest.approx(y)


def test_gaussian_smoothing_keeps_a_line_straight() -> None:
    v = 3.0 + 0.5 * np.arange(50.0)
    assert gaussian_smooth(v, 4.0) == pytest.approx(v)


def test_the_ecu_measures_the_motion_at_the_profiles_rates() -> None:
    profile = load_profile(builtin_profile_path("cvis_sim_car"))
    t, x, y = _trace(_straight_then_circle(30.0), 10.0, 20.0)
    m = reconstruct(t, x, y, 90.0, t0_ns=10**18, begin_s=0.0, step_s=STEP_S, rate_hz=50.0, smooth_m=2.0, car=CAR)
    params = VehicleParams.for_geometry(profile.geometry)
    ecu = Ecu(EcuModel(profile), "v", PERFECT.model_copy(update={"rate_hz": None}), seed=1,
              t_start_ns=int(m.t_ns[0]), track_m=profile.geometry.track_m, a_m=params.a_m, b_m=params.b_m)
    frames = ecu_frames(ecu, m, params.b_m)
    assert [f.t_ns for f in frames] == sorted(f.t_ns for f in frames)
    per_id: dict[int, int] = {}
    for f in frames:
        per_id[f.arbitration_id] = per_id.get(f.arbitration_id, 0) + 1
    span_s = (m.t_ns[-1] - m.t_ns[0]) / 1e9
    assert per_id[0x100] == pytest.approx(50 * span_s, abs=2)  # WHEEL_SPEEDS at 50 Hz
    assert per_id[0x130] == pytest.approx(25 * span_s, abs=2)  # VEHICLE_SPEED at 25 Hz
    assert frames[0].t_ns >= m.t_ns[0] and frames[-1].t_ns <= m.t_ns[-1] + 1_000_000
