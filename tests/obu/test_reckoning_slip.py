"""Rear-axle side slip in the reckoner, against the simulator's dynamic single-track model (sim.dynamics): a steady
turn at 3 m/s^2, reckoned from the exact wheel speeds and steering angle."""

from __future__ import annotations

import math

import pytest

from obu.profile import builtin_profile_path, load_profile
from obu.reckoning.ekf import Reckoner
from obu.reckoning.types import ReckonerConfig
from obu.sample import MotionSample
from obu.vehicle import VehicleGeometry
from sim import dynamics as dy

RATIO = 15.5
SIM_CAR = load_profile(builtin_profile_path("cvis_sim_car")).geometry
# the simulated car with a constant steering ratio (the steering-wheel angle is then simply delta * ratio)
GEOM = VehicleGeometry(wheelbase_m=SIM_CAR.wheelbase_m, track_m=SIM_CAR.track_m,
                       front_overhang_m=SIM_CAR.front_overhang_m, steering_ratio_table=[(0.0, RATIO)],
                       understeer_gradient_s2pm=0.00326, sigma_understeer_gradient_s2pm=0.0003,
                       rear_slip_gradient_s2pm=SIM_CAR.rear_slip_gradient_s2pm)


def quarter_turn(config: ReckonerConfig | None) -> tuple[float, float]:
    """Drive a steady left circle (10 m/s, radius ~33 m: 3 m/s^2) in the dynamic model; reckon a quarter of it from
    the true rear-axle pose with the exact rear wheel speeds and steering-wheel angle at 50 Hz. Returns the rear-axle
    position error (m) along and across the true final heading."""
    params = dy.VehicleParams.for_geometry(SIM_CAR)
    p = dy.params_row(params)
    state = dy.initial_state(0.0, 0.0, 0.0, 10.0, params)
    v_ref, radius = 10.0, 33.3
    delta = (params.wheelbase_m + params.understeer_gradient * v_ref**2) / radius
    dt_s, sub = 0.002, 10  # physics 2 ms, samples every 20 ms

    def sample(t_ns: int, s: list[float]) -> MotionSample:
        _, _, rl, rr = dy.wheel_speeds_mps(s[dy.VX], s[dy.VY], s[dy.R], s[dy.DELTA], params.a_m, params.b_m,
                                           GEOM.track_m)
        return MotionSample(t_ns=t_ns, wheel_speed_rl_mps=rl, wheel_speed_rr_mps=rr,
                            steering_wheel_angle_rad=s[dy.DELTA] * RATIO)

    for _ in range(3000):  # 6 s into the circle: steady state
        state = dy.step_one(state, 2.0 * (v_ref - state[dy.VX]), delta, p, dt_s)
    x0, y0 = dy.rear_axle(state, params.b_m)
    rk = Reckoner(GEOM, config, start_pose=(x0, y0, state[dy.PSI]))
    psi0 = state[dy.PSI]
    t_ns = 0
    rk.step(sample(t_ns, state))
    for _ in range(10_000):
        for _ in range(sub):
            state = dy.step_one(state, 2.0 * (v_ref - state[dy.VX]), delta, p, dt_s)
        t_ns += 20_000_000
        rk.step(sample(t_ns, state))
        if state[dy.PSI] - psi0 >= 0.5 * math.pi:
            break
    assert state[dy.PSI] - psi0 >= 0.5 * math.pi
    assert v_ref * state[dy.R] == pytest.approx(3.0, rel=0.05)  # 3 m/s^2 lateral acceleration
    st = rk.state()
    assert st is not None
    xt, yt = dy.rear_axle(state, params.b_m)
    ex, ey = st.x_m - xt, st.y_m - yt
    c, s = math.cos(state[dy.PSI]), math.sin(state[dy.PSI])
    return c * ex + s * ey, -s * ex + c * ey


def test_the_profile_states_the_rear_slip_gradient_of_the_simulated_car() -> None:
    params = dy.VehicleParams.for_geometry(SIM_CAR)
    # the rear axle's share of the mass over its cornering stiffness: m a / (L C_r)
    assert SIM_CAR.rear_slip_gradient_s2pm == pytest.approx(
        params.mass_kg * params.a_m / (params.wheelbase_m * params.cr_npr), rel=0.01)


def test_rear_slip_keeps_a_quarter_turn_at_3_mps2_on_the_true_path() -> None:
    along, across = quarter_turn(None)
    along0, across0 = quarter_turn(ReckonerConfig(rear_slip_gradient_s2pm=0.0))
    # without the slip the rear axle is reckoned on the inside of the true path (it drifts outwards): ~K_r a_y R
    # ahead along and inside across the final heading (0.017 rad x 33 m = 0.56 m)
    assert math.hypot(along0, across0) > 0.3
    assert along0 > 0.3 and across0 > 0.3
    # with it, what is left is the steady-state yaw rate model (tan(delta) / (L + K v^2) is 0.3 % above the tyre
    # model's at this angle: ~0.1 m over the 52 m arc), learned through K in use
    assert math.hypot(along, across) < 0.15
    assert math.hypot(along, across) < 0.25 * math.hypot(along0, across0)
