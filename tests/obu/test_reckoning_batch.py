"""Vectorised replay gives the online trajectory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from obu.reckoning.batch import integrate, samples_to_arrays, segment_bounds
from obu.reckoning.ekf import Reckoner
from obu.reckoning.types import LearnedParams, ReckonerConfig, YawSource
from obu.sample import MotionSample
from obu.vehicle import VehicleGeometry

GEOM = VehicleGeometry(
    wheelbase_m=2.65, track_m=1.57, front_overhang_m=0.95, steering_ratio_table=[(0.0, 17.0), (200.0, 14.0)]
)


def weaving(n: int, seed: int = 3) -> list[MotionSample]:
    """Irregular timing, varying speed and steering, some samples with only front wheels or none but vehicle speed."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.008, 0.016, n))
    out = []
    for i, ti in enumerate(t):
        v = 12.0 + 3.0 * math.sin(0.2 * ti)
        g = math.radians(150.0) * math.sin(0.4 * ti)
        kind = i % 7
        out.append(
            MotionSample(
                t_ns=round(ti * 1e9),
                wheel_speed_fl_mps=v * 1.01 if kind != 5 else None,
                wheel_speed_fr_mps=v * 1.02 if kind != 5 else None,
                wheel_speed_rl_mps=v if kind not in (3, 5) else None,
                wheel_speed_rr_mps=v * 1.005 if kind not in (4, 5) else None,
                vehicle_speed_mps=v * 1.03,
                steering_wheel_angle_rad=g if kind != 6 else None,
                yaw_rate_rps=0.3 * math.sin(0.4 * ti),
            )
        )
    return out


@pytest.mark.parametrize("rear_slip", [None, 0.0056])
@pytest.mark.parametrize("yaw_source", [YawSource.STEERING, YawSource.GYRO])
def test_batch_equals_online(yaw_source: YawSource, rear_slip: float | None) -> None:
    geom = GEOM.model_copy(update={"rear_slip_gradient_s2pm": rear_slip})
    data = weaving(3000)
    params = LearnedParams(
        speed_scale=1.01, steering_offset_rad=1e-3, understeer_gradient_s2pm=0.003, yaw_rate_bias_rps=0.01
    )
    rk = Reckoner(geom, ReckonerConfig(yaw_source=yaw_source), params=params, start_pose=(5.0, -3.0, 1.0))
    online = []
    for s in data:
        rk.step(s)
        st = rk.state()
        assert st is not None
        online.append((st.x_m, st.y_m, math.cos(st.heading_rad), st.distance_m))
    ref = np.array(online)
    tr = integrate(samples_to_arrays(data, geom), geom, params, start_pose=(5.0, -3.0, 1.0), yaw_source=yaw_source)
    assert ref[-1, 3] > 400.0
    assert np.max(np.abs(tr.x_m - ref[:, 0])) < 1e-7
    assert np.max(np.abs(tr.y_m - ref[:, 1])) < 1e-7
    assert np.max(np.abs(np.cos(tr.heading_rad) - ref[:, 2])) < 1e-9
    assert np.max(np.abs(tr.distance_m - ref[:, 3])) < 1e-7


def test_samples_to_arrays_speed_preferences_and_holds() -> None:
    data = weaving(14)
    arr = samples_to_arrays(data, GEOM)
    assert arr.speed_mps[0] == pytest.approx(0.5 * (data[0].wheel_speed_rl_mps + data[0].wheel_speed_rr_mps))
    assert arr.speed_mps[5] == pytest.approx(data[5].vehicle_speed_mps)  # no wheel at all
    assert arr.delta_rad[6] == arr.delta_rad[5]  # missing steering held
    assert arr.t_ns[3] == data[3].t_ns


def test_segment_bounds() -> None:
    t = np.arange(10, dtype=np.int64) * 10
    assert segment_bounds(t, [25, 55]) == [(0, 3), (3, 6), (6, 10)]
    assert segment_bounds(t, [0]) == [(0, 10)]


def test_fused_is_rejected_in_batch() -> None:
    with pytest.raises(ValueError, match="fused"):
        integrate(samples_to_arrays(weaving(5), GEOM), GEOM, yaw_source=YawSource.FUSED)
