"""Vehicle geometry and steering map, as the reckoning core needs them.

The steering map is the paper's ``alpha = f(gamma)`` (eq. 3.1, Figure 6), here for the virtual centre wheel of the
bicycle model: ``delta = gamma / ratio(gamma)``, with ``ratio`` interpolated in a table of
(steering-wheel angle, ratio) pairs, symmetric in the sign of gamma. The individual front wheels follow by
Ackermann geometry (eq. 3.1): ``cot(alpha_outer) = cot(alpha_inner) + B / L``.
"""

from __future__ import annotations

import itertools
import math

from pydantic import BaseModel, ConfigDict, Field, model_validator


class VehicleGeometry(BaseModel):
    """Body and steering geometry. Lengths in metres, angles in degrees where the name says ``_deg``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    wheelbase_m: float = Field(gt=0.5, lt=10.0, description="L: front axle to rear axle")
    track_m: float = Field(gt=0.5, lt=4.0, description="B: distance between the front wheels' centres")
    front_overhang_m: float = Field(ge=0.0, lt=5.0, description="front axle to front bumper")
    rear_overhang_m: float = Field(default=1.0, ge=0.0, lt=10.0, description="rear axle to rear bumper")
    width_m: float = Field(default=1.8, gt=0.5, lt=4.0)
    steering_ratio_table: list[tuple[float, float]] = Field(
        min_length=1,
        description="(|steering-wheel angle| deg, ratio) pairs, increasing angle; linear interpolation, "
        "held constant outside the table",
    )
    understeer_gradient_s2pm: float | None = Field(
        default=None, ge=-0.005, le=0.05,
        description="K_us in curvature = tan(delta) / (L + K_us v^2), s^2/m (rad per m/s^2): the vehicle's steady-"
        "state understeer gradient (a manufacturer or type figure), the reckoner's prior; None: the reckoner's "
        "configured prior",
    )
    sigma_understeer_gradient_s2pm: float | None = Field(
        default=None, gt=0.0, le=0.05, description="1-sigma of understeer_gradient_s2pm (required with it)"
    )

    rear_slip_gradient_s2pm: float | None = Field(
        default=None, ge=0.0, le=0.05,
        description="K_r: rear-axle side slip angle per lateral acceleration, s^2/m (rad per m/s^2), of the steady-"
        "state single-track model: the rear axle's share of the mass over its cornering stiffness, m_r / C_r; the "
        "reckoner's chord direction is heading - K_r a_y; None: no slip modelled",
    )

    @model_validator(mode="after")
    def _check_table(self) -> VehicleGeometry:
        angles = [a for a, _ in self.steering_ratio_table]
        if any(b <= a for a, b in itertools.pairwise(angles)):
            raise ValueError("steering_ratio_table angles must be strictly increasing")
        if any(r <= 0.0 for _, r in self.steering_ratio_table):
            raise ValueError("steering ratios must be > 0")
        if (self.understeer_gradient_s2pm is None) != (self.sigma_understeer_gradient_s2pm is None):
            raise ValueError("understeer_gradient_s2pm and sigma_understeer_gradient_s2pm go together: give both "
                             "(the figure and how well it is known) or neither")
        return self

    @property
    def length_m(self) -> float:
        return self.rear_overhang_m + self.wheelbase_m + self.front_overhang_m

    def steering_ratio(self, steering_wheel_angle_rad: float) -> float:
        """Ratio at a steering-wheel angle (table in degrees, symmetric in sign)."""
        a_deg = abs(math.degrees(steering_wheel_angle_rad))
        table = self.steering_ratio_table
        if a_deg <= table[0][0]:
            return table[0][1]
        for (a0, r0), (a1, r1) in itertools.pairwise(table):
            if a_deg <= a1:
                return r0 + (r1 - r0) * (a_deg - a0) / (a1 - a0)
        return table[-1][1]

    def road_wheel_angle_rad(self, steering_wheel_angle_rad: float) -> float:
        """Bicycle-model (centre) road-wheel angle for a steering-wheel angle; left positive."""
        return steering_wheel_angle_rad / self.steering_ratio(steering_wheel_angle_rad)
