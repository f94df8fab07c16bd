"""Vehicle geometry and steering map, as the reckoning core needs them.

The steering map is the paper's ``alpha = f(gamma)`` (eq. 3.1, Figure 6), here for the virtual centre wheel of the
bicycle model: ``delta = gamma / ratio(gamma)``, with ``ratio`` a function of ``|gamma|`` (so ``f`` is odd, as in
Figure 6), given in one of two forms (exactly one):

* ``steering_ratio_table``: (|steering-wheel angle| deg, ratio) pairs, interpolated linearly, held constant outside
  the table; a single pair is a constant ratio;
* ``steering_ratio_poly = [c0, c1, c2, ...]``: ``ratio(gamma) = c0 + c1 |g| + c2 g^2 + ...`` with ``g`` the
  steering-wheel angle in **degrees** (``c_k`` in 1/deg^k), valid for ``|g| <= steering_ratio_poly_max_deg`` and
  held at ``ratio(max)`` beyond. It is validated (finite coefficients; ratio > 0 and ``g / ratio(g)`` increasing
  on a 0.5 deg grid over ``[0, max]``) and **sampled at load time** into ``steering_ratio_table`` (the grid points;
  two points for a linear polynomial, one for a constant), so every consumer, including the precompiled hot paths
  (:class:`obu.reckoning.kinematics.SteeringMap`, the EKF, the decoder's road-wheel inversion), reads the same
  table and a table profile runs exactly as before. A constant polynomial ``[r]`` is the table ``[[0, r]]``.
  Serialising a polynomial geometry (``model_dump``) gives the polynomial back, not the sampled table.

The individual front wheels follow by Ackermann geometry (eq. 3.1): ``cot(alpha_outer) = cot(alpha_inner) + B / L``.
"""

from __future__ import annotations

import bisect
import itertools
import math
from typing import Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)

#: Grid step (deg of steering-wheel angle) on which a ratio polynomial is checked and sampled.
POLY_GRID_STEP_DEG = 0.5
_POLY_FIELDS = ("steering_ratio_poly", "steering_ratio_poly_max_deg")


def _angle(row: tuple[float, float]) -> float:
    return row[0]


def polynomial_ratio(coefficients: list[float], steering_wheel_angle_deg: float) -> float:
    """``c0 + c1 |g| + c2 g^2 + ...`` at a steering-wheel angle ``g`` in degrees (Horner, in ``|g|``)."""
    a = abs(steering_wheel_angle_deg)
    ratio = 0.0
    for c in reversed(coefficients):
        ratio = ratio * a + c
    return ratio


def sample_ratio_polynomial(coefficients: list[float], max_deg: float) -> list[tuple[float, float]]:
    """The (|angle| deg, ratio) table a polynomial is run as: exact for degree <= 1, else a 0.5 deg grid."""
    degree = max((k for k, c in enumerate(coefficients) if c != 0.0), default=0)
    if degree == 0:
        return [(0.0, coefficients[0])]
    n = 1 if degree == 1 else max(1, math.ceil(max_deg / POLY_GRID_STEP_DEG))
    angles = [max_deg * i / n for i in range(n + 1)]
    return [(a, polynomial_ratio(coefficients, a)) for a in angles]


class VehicleGeometry(BaseModel):
    """Body and steering geometry. Lengths in metres, angles in degrees where the name says ``_deg``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    wheelbase_m: float = Field(gt=0.5, lt=10.0, description="L: front axle to rear axle")
    track_m: float = Field(gt=0.5, lt=4.0, description="B: distance between the front wheels' centres")
    front_overhang_m: float = Field(ge=0.0, lt=5.0, description="front axle to front bumper")
    rear_overhang_m: float = Field(default=1.0, ge=0.0, lt=10.0, description="rear axle to rear bumper")
    width_m: float = Field(default=1.8, gt=0.5, lt=4.0)
    # the polynomial fields come before the table: the table's validator samples the (validated) polynomial
    steering_ratio_poly_max_deg: float = Field(
        default=900.0, gt=0.0, le=3600.0,
        description="largest |steering-wheel angle| (deg) steering_ratio_poly describes (the steering lock); the "
        "ratio is checked over [0, this] and held at its value there beyond; only with steering_ratio_poly",
    )
    steering_ratio_poly: list[float] | None = Field(
        default=None, min_length=1, max_length=8,
        description="[c0, c1, c2, ...]: ratio = c0 + c1 |g| + c2 g^2 + ..., g the steering-wheel angle in deg "
        "(c_k in 1/deg^k); instead of steering_ratio_table, sampled into it at load time",
    )
    steering_ratio_table: list[tuple[float, float]] = Field(
        default=[], validate_default=True,
        description="(|steering-wheel angle| deg, ratio) pairs, increasing angle; linear interpolation, "
        "held constant outside the table (one pair: a constant ratio); the sampled polynomial if one is given",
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

    @model_validator(mode="before")
    @classmethod
    def _one_steering_form(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        has_table = data.get("steering_ratio_table") is not None
        has_poly = data.get("steering_ratio_poly") is not None
        if has_table and has_poly:
            raise ValueError("steering_ratio_poly: give steering_ratio_table or steering_ratio_poly, not both")
        if not has_table and not has_poly:
            raise ValueError("steering_ratio_table: Field required (or give steering_ratio_poly instead)")
        if has_table and data.get("steering_ratio_poly_max_deg") is not None:
            raise ValueError("steering_ratio_poly_max_deg: only with steering_ratio_poly, not steering_ratio_table")
        return data

    @field_validator("steering_ratio_poly")
    @classmethod
    def _check_poly(cls, value: list[float] | None, info: ValidationInfo) -> list[float] | None:
        max_deg = info.data.get("steering_ratio_poly_max_deg")
        if value is None or max_deg is None:
            return value
        bad = [i for i, c in enumerate(value) if not math.isfinite(c)]
        if bad:
            raise ValueError(f"coefficient c{bad[0]} is {value[bad[0]]}, must be finite")
        n = max(1, math.ceil(max_deg / POLY_GRID_STEP_DEG))
        prev_delta = -1.0
        for i in range(n + 1):
            a = max_deg * i / n
            r = polynomial_ratio(value, a)
            if not r > 0.0:
                raise ValueError(f"ratio is {r:.6g}, not > 0, at |steering-wheel angle| = {a:g} deg (it must be > 0 "
                                 f"over [0, steering_ratio_poly_max_deg = {max_deg:g} deg])")
            if (delta := a / r) <= prev_delta:
                raise ValueError(f"angle / ratio stops increasing at |steering-wheel angle| = {a:g} deg (the road "
                                 "wheels would turn back; lower steering_ratio_poly_max_deg to the steering lock)")
            prev_delta = delta
        return value

    @field_validator("steering_ratio_table")
    @classmethod
    def _table_or_sampled_poly(cls, value: list[tuple[float, float]], info: ValidationInfo) -> list[
            tuple[float, float]]:
        poly: list[float] | None = info.data.get("steering_ratio_poly")
        max_deg: float | None = info.data.get("steering_ratio_poly_max_deg")
        if poly is not None:
            return sample_ratio_polynomial(poly, max_deg) if max_deg is not None else value
        if not value and "steering_ratio_poly" in info.data:  # (a failed polynomial is missing from info.data)
            raise ValueError("needs at least one (angle, ratio) pair")
        return value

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

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """The form the geometry was given in: the polynomial without its sampled table, or the table alone."""
        data: dict[str, Any] = handler(self)
        for key in ("steering_ratio_table",) if self.steering_ratio_poly is not None else _POLY_FIELDS:
            data.pop(key, None)
        return data

    @property
    def length_m(self) -> float:
        return self.rear_overhang_m + self.wheelbase_m + self.front_overhang_m

    def steering_ratio(self, steering_wheel_angle_rad: float) -> float:
        """Ratio at a steering-wheel angle (table in degrees, symmetric in sign; a polynomial's sampled table)."""
        a_deg = abs(math.degrees(steering_wheel_angle_rad))
        table = self.steering_ratio_table
        if a_deg <= table[0][0]:
            return table[0][1]
        i = bisect.bisect_left(table, a_deg, key=_angle)  # O(log n): a sampled polynomial has ~2000 rows
        if i >= len(table):
            return table[-1][1]
        (a0, r0), (a1, r1) = table[i - 1], table[i]
        return r0 + (r1 - r0) * (a_deg - a0) / (a1 - a0)

    def road_wheel_angle_rad(self, steering_wheel_angle_rad: float) -> float:
        """Bicycle-model (centre) road-wheel angle for a steering-wheel angle; left positive."""
        return steering_wheel_angle_rad / self.steering_ratio(steering_wheel_angle_rad)
