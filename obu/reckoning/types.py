"""Value types of the reckoning core: states, loop fixes, learned parameters, fix results, configuration.

Frames and units:
- Local metric frame: x east, y north (metres), heading counter-clockwise from east (radians, wrapped to
  (-pi, pi]). Before the first loop fix a reckoner's frame is an arbitrary odometry frame (its start pose).
- Vehicle reference point of a :class:`ReckonedState`: the rear-axle centre (for a kinematic bicycle model the
  velocity of that point lies along the body axis, so arc integration there is exact). The front bumper centre is
  ``wheelbase + front overhang`` ahead of it along the heading.
- Time: ``t_ns`` integer nanoseconds on the OBU's one time base (see :mod:`obu.sample`).

Nothing here does I/O or reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

from obu.vehicle import VehicleGeometry


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


@dataclass(frozen=True, slots=True)
class ReckonedState:
    """Pose of the rear-axle centre in the local frame at ``t_ns``, with its 1-sigma covariance.

    ``cov_xy_h`` is the 3x3 row-major covariance of (x_m, y_m, heading_rad), in m^2, m*rad, rad^2.
    ``speed_mps`` is the (scale-corrected) rear-axle speed, ``yaw_rate_rps`` the yaw rate used for the last step,
    ``distance_m`` the odometer since the reckoner started.
    """

    t_ns: int
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    yaw_rate_rps: float
    distance_m: float
    cov_xy_h: tuple[float, ...]

    def front_bumper_xy(self, geometry: VehicleGeometry) -> tuple[float, float]:
        """Front bumper centre in the local frame (m): rear-axle centre + (L + front overhang) along the heading."""
        lever_m = geometry.wheelbase_m + geometry.front_overhang_m
        return (self.x_m + lever_m * math.cos(self.heading_rad), self.y_m + lever_m * math.sin(self.heading_rad))

    def sigma_along_across_m(self, direction_rad: float) -> tuple[float, float]:
        """1-sigma position uncertainty (m) along and across a direction (e.g. the road heading)."""
        c, s = math.cos(direction_rad), math.sin(direction_rad)
        pxx, pxy, pyy = self.cov_xy_h[0], self.cov_xy_h[1], self.cov_xy_h[4]
        var_along = c * c * pxx + 2.0 * c * s * pxy + s * s * pyy
        var_across = s * s * pxx - 2.0 * c * s * pxy + c * c * pyy
        return (math.sqrt(max(var_along, 0.0)), math.sqrt(max(var_across, 0.0)))


@dataclass(frozen=True, slots=True)
class LoopFix:
    """What a loop crossing tells: the front bumper centre was on the loop's entry edge at ``t_ns``.

    ``(x_m, y_m)`` is the point of the entry edge at the lane centre (local frame), ``road_heading_rad`` the lane
    direction there. The sigmas are the fix's own 1-sigma uncertainties: along the lane (detector timing jitter
    times speed plus the detection-edge uncertainty), across it (where in the lane the vehicle was), and of the
    heading (the vehicle is assumed near-parallel to the lane at a loop, as the paper assumes it is "not steering
    when passing a loop").
    """

    t_ns: int
    x_m: float
    y_m: float
    road_heading_rad: float
    sigma_along_m: float = 0.15
    sigma_across_m: float = 0.3
    sigma_heading_rad: float = 0.01

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "road_heading_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"LoopFix.{name} must be finite, got {getattr(self, name)!r} (t_ns={self.t_ns})")
        for name in ("sigma_along_m", "sigma_across_m", "sigma_heading_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"LoopFix.{name} must be finite and > 0, got {value!r} (t_ns={self.t_ns})")


@dataclass(frozen=True, slots=True)
class LearnedParams:
    """Calibration the reckoner learns online (and may be given at start, e.g. persisted from the last drive).

    - ``speed_scale``: true speed = scale * measured wheel speed (dimensionless).
    - ``steering_offset_rad``: offset of the bicycle road-wheel angle: delta_true = f(gamma) - offset (rad).
    - ``understeer_gradient_s2pm``: K_us in curvature = tan(delta) / (L + K_us v^2) (s^2/m, i.e. rad/(m/s^2)).
    - ``yaw_rate_bias_rps``: gyro bias: yaw_rate_true = yaw_rate_measured - bias (rad/s).
    The sigmas are 1-sigma uncertainties; 0 means "use the configured prior".
    """

    speed_scale: float = 1.0
    steering_offset_rad: float = 0.0
    understeer_gradient_s2pm: float = 0.0
    yaw_rate_bias_rps: float = 0.0
    sigma_speed_scale: float = 0.0
    sigma_steering_offset_rad: float = 0.0
    sigma_understeer_gradient_s2pm: float = 0.0
    sigma_yaw_rate_bias_rps: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_scale) and 0.5 < self.speed_scale < 2.0):
            raise ValueError(f"LearnedParams.speed_scale must be in (0.5, 2), got {self.speed_scale!r}")
        for name in (
            "steering_offset_rad",
            "understeer_gradient_s2pm",
            "yaw_rate_bias_rps",
            "sigma_speed_scale",
            "sigma_steering_offset_rad",
            "sigma_understeer_gradient_s2pm",
            "sigma_yaw_rate_bias_rps",
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or (name.startswith("sigma_") and value < 0.0):
                raise ValueError(f"LearnedParams.{name} must be finite (sigmas >= 0), got {value!r}")


class FixStatus(StrEnum):
    """What a reckoner did with a loop fix."""

    INITIALISED = "initialised"  # first fix: pose (position, heading) set from the loop
    APPLIED = "applied"  # measurement update (ours) or calibration reset (paper)
    REJECTED_GATE = "rejected_gate"  # Mahalanobis distance above the configured gate
    REJECTED_TOO_OLD = "rejected_too_old"  # fix time before the retained history


@dataclass(frozen=True, slots=True)
class FixResult:
    """Outcome of ``apply_fix``.

    Innovations are "fix minus prediction" in road coordinates: ``innovation_along_m`` > 0 when the loop says the
    front bumper was further along the lane than reckoned, ``innovation_across_m`` > 0 when it was further left,
    ``innovation_heading_rad`` = road heading - reckoned heading (wrapped). ``mahalanobis`` is the distance
    sqrt(nu' S^-1 nu) of the 3-vector innovation with its covariance S (3 degrees of freedom; a later association
    stage gates on it, e.g. 3.0 for ~97 %). Before the first fix the innovations are those against the odometry
    frame and ``mahalanobis`` is NaN.
    """

    t_ns: int
    status: FixStatus
    innovation_along_m: float
    innovation_across_m: float
    innovation_heading_rad: float
    mahalanobis: float

    @property
    def applied(self) -> bool:
        return self.status in (FixStatus.APPLIED, FixStatus.INITIALISED)


class YawSource(StrEnum):
    """Where the heading increment comes from."""

    STEERING = "steering"  # curvature from the steering angle (bicycle model with understeer)
    FUSED = "fused"  # minimum-variance blend of gyro and steering yaw rate; their difference measures the biases
    GYRO = "gyro"  # gyro yaw rate minus its estimated bias; the steering is not used for heading


class ReckonerConfig(BaseModel):
    """Noise model and filter settings of :class:`obu.reckoning.ekf.Reckoner` (SI units, 1-sigma values).

    The values come from sensor specifications and vehicle-dynamics orders of magnitude, not from fitting a drive:
    - speed: wheel-speed white noise ``speed_noise_mps`` (CAN resolution 0.01 km/h is 0.0008 m/s; jitter of the
      tone-wheel timing dominates, ~0.02 m/s), plus along-track random walk ``along_noise_m2pm`` for tyre slip
      under traction and braking (~0.05 % of distance: 0.11 m after 250 m).
    - heading: curvature-model error ``curvature_noise_pm`` with correlation length ``curvature_corr_m``: steering
      sensor resolution (0.1 deg at the steering wheel is 3.9e-5 1/m of curvature on a 2.65 m, 16.9:1 car) and
      EPS/column hysteresis (~0.2 deg), tyre slip, road crown and bank. On a highway the wheel is held for
      hundreds of metres, so the quantisation error is a slowly changing bias, not white noise: correlation
      length 100 m. Heading variance grows by 2 sigma_kappa^2 ell per metre (the white-noise equivalent of an
      exponentially correlated error, valid beyond a correlation length). Gyro: ``gyro_noise_rps`` with
      correlation time ``gyro_corr_s``: the RAV4 ESC gyro has a 0.244 deg/s (4.3 mrad/s) LSB, but vibration and
      the sensor's own noise dither it (on the real drive the output toggles between adjacent codes every ~9
      samples, 0.1 s), so its error is the quantisation LSB/sqrt(12) = 1.2 mrad/s plus sensor noise, ~1.5 mrad/s,
      correlated over the sensor's output filter (~20 ms, a 10-15 Hz ESC sensor bandwidth): angle random walk
      sqrt(2 * 1.5e-3^2 * 0.02) = 3e-4 rad/sqrt(s). The gyro bias random walk ``yaw_rate_bias_rw_rps2ps``
      (1e-8 rad^2/s^3: 0.4 mrad/s, 0.02 deg/s, after 15 s) is the in-run bias instability of ESC-grade MEMS
      gyros (temperature transients, vibration rectification).
    - fused yaw source: heading increment = (1 - w) * gyro + w * steering, ``w`` the minimum-variance weight over
      ``fusion_horizon_m`` of path given the current parameter covariance (a typical loop spacing: the heading
      has to hold until the next loop); see :meth:`obu.reckoning.ekf.Reckoner._update_blend_weight`.
    - lateral slip: ``across_noise_m2pm`` position random walk across the heading; the steady-state rear-axle side
      slip in turns is modelled (``rear_slip_gradient_s2pm``, by default the vehicle profile's figure).
    - priors of the learned parameters: tyre radius +-2 %, steering offset +-0.002 rad at the road wheel
      (~2 deg at the steering wheel), understeer gradient 0 +- 0.01 s^2/m (passenger cars 0.001-0.01), gyro bias
      +-0.02 rad/s; their random walks are slow (per metre, or per second for the gyro bias).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    yaw_source: YawSource = YawSource.STEERING
    speed_noise_mps: float = Field(default=0.02, gt=0.0)
    along_noise_m2pm: float = Field(default=5e-5, ge=0.0, description="along-track position variance per metre")
    across_noise_m2pm: float = Field(default=1e-5, ge=0.0, description="across-track position variance per metre")
    curvature_noise_pm: float = Field(default=5e-5, gt=0.0, description="curvature model error, 1/m")
    curvature_corr_m: float = Field(default=100.0, gt=0.0, description="its correlation length, m")
    gyro_noise_rps: float = Field(default=0.0015, gt=0.0)
    gyro_corr_s: float = Field(default=0.02, gt=0.0)
    fusion_horizon_m: float = Field(default=250.0, gt=0.0, description="fused mode: blend optimised over this path")
    prior_sigma_speed_scale: float = Field(default=0.02, gt=0.0)
    prior_sigma_steering_offset_rad: float = Field(default=0.002, gt=0.0)
    prior_understeer_gradient_s2pm: float = 0.0
    prior_sigma_understeer_gradient_s2pm: float = Field(default=0.01, gt=0.0)
    prior_sigma_yaw_rate_bias_rps: float = Field(default=0.02, gt=0.0)
    speed_scale_rw_per_m: float = Field(default=1e-9, ge=0.0, description="scale variance growth per metre")
    steering_offset_rw_rad2pm: float = Field(default=1e-13, ge=0.0)
    understeer_rw_per_m: float = Field(default=1e-12, ge=0.0)
    yaw_rate_bias_rw_rps2ps: float = Field(default=1e-8, ge=0.0, description="gyro bias variance growth per second")
    start_sigma_xy_m: float = Field(default=0.0, ge=0.0, description="start-pose sigma in the odometry frame")
    start_sigma_heading_rad: float = Field(default=0.0, ge=0.0)
    cov_block_samples: int = Field(default=16, ge=1, le=1000, description="covariance propagated every N samples")
    history_s: float = Field(default=5.0, gt=0.0, le=60.0, description="span of the replay ring buffer")
    history_max_samples: int = Field(default=4096, ge=16)
    max_dt_s: float = Field(default=0.5, gt=0.0, description="longer intervals are integrated with gap noise")
    gap_noise_factor: float = Field(default=10.0, ge=1.0, description="process noise multiplier across a gap")
    rear_slip_gradient_s2pm: float | None = Field(
        default=None, ge=0.0, le=0.05, description="rear-axle side slip per lateral acceleration, s^2/m; None: the "
        "vehicle's figure (VehicleGeometry.rear_slip_gradient_s2pm, 0 without one)")
    fix_gate_mahalanobis: float | None = Field(default=None, gt=0.0, description="reject fixes above; None: never")
