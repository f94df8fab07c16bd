"""What the map matcher takes and gives, and its pure helpers (no I/O, no clock).

:class:`MatchConfig` (its settings) and :class:`MatchResult` (one match), the covariance of the front bumper centre
and its 1-sigma along / across a direction, the probability mass of a lane band under a Gaussian, and the belief
helpers of the lane HMM. Frame: the road database's local metric frame (x east, y north, metres); covariances in
m^2 as ``(var_x, cov_xy, var_y)``; headings in radians counter-clockwise from +x; offsets left +. The conventions
of a match are in :mod:`obu.matching`, which re-exports the public names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

from pydantic import BaseModel, ConfigDict, Field

from obu.reckoning.types import ReckonedState
from obu.vehicle import VehicleGeometry
from road_db.models import Connection

__all__ = [
    "MatchConfig",
    "MatchResult",
    "containing_lane",
    "front_bumper_cov",
    "lane_band_mass",
    "normalised",
    "sigma_across_m",
    "sigma_along_m",
]

_SQRT2 = math.sqrt(2.0)
_K = TypeVar("_K", str, int)


class MatchConfig(BaseModel):
    """Map-matching settings (metres, seconds, radians)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_distance_m: float = Field(default=5.0, gt=0.0, description="farther than this from every lane: off the map")
    section_margin_m: float = Field(default=0.5, ge=0.0, description="tolerance of s at a section's ends")
    max_connection_offset_m: float = Field(default=4.0, gt=0.0, description="farther from every path: off the map")
    connection_sigma_m: float = Field(default=0.75, gt=0.0, description="spread of real paths around a connection")
    connection_heading_sigma_rad: float = Field(default=0.25, gt=0.0)
    lane_change_rate_hz: float = Field(default=0.3, ge=0.0, description="prior rate of lane changes")
    evidence_corr_s: float = Field(default=0.1, gt=0.0, description="correlation time of the position evidence")
    hysteresis: float = Field(default=0.1, ge=0.0, lt=1.0, description="posterior margin to change the connection")
    lane_hysteresis_m: float = Field(default=0.05, ge=0.0, lt=2.0, description="beyond the lane edge to change lane")
    min_sigma_across_m: float = Field(default=0.05, gt=0.0)
    evidence_sigma_cap_m: float = Field(default=0.3, gt=0.0, description="lane evidence uses at most this sigma")
    hint_confidence: float = Field(default=0.95, gt=0.0, lt=1.0, description="belief in a lane set by set_hint")


@dataclass(frozen=True, slots=True)
class MatchResult:
    """Where a front-bumper position lies on the map at ``t_ns`` (see the module docstring for the conventions).

    ``offset_m`` is from the section's reference line (or from the connection path in an intersection), left +;
    ``lateral_offset_m`` from the centre of ``lane_id`` (the path in an intersection). ``lane_probabilities`` are
    the lane posteriors (connection from-lanes in an intersection). Everything but ``t_ns``, ``sigma_across_m``
    and the flags is None when ``off_map``.
    """

    t_ns: int
    section_id: str | None = None
    s_m: float | None = None
    offset_m: float | None = None
    lane_id: str | None = None
    lateral_offset_m: float | None = None
    lane_confidence: float | None = None
    lane_probabilities: tuple[tuple[str, float], ...] = ()
    in_lane_probability: float = 0.0
    distance_to_stop_line_m: float | None = None
    road_heading_rad: float | None = None
    sigma_across_m: float = 0.0
    in_intersection: bool = False
    connection: Connection | None = None
    off_map: bool = False


def front_bumper_cov(state: ReckonedState, geometry: VehicleGeometry) -> tuple[float, float, float]:
    """``(var_x, cov_xy, var_y)`` of the front bumper centre, m^2: the rear-axle covariance moved by the lever arm
    ``L + front overhang`` through the heading uncertainty (first order)."""
    c = state.cov_xy_h
    lever = geometry.wheelbase_m + geometry.front_overhang_m
    jx, jy = -lever * math.sin(state.heading_rad), lever * math.cos(state.heading_rad)
    # J = [[1, 0, jx], [0, 1, jy]]; J P J'
    pxx = c[0] + 2.0 * jx * c[2] + jx * jx * c[8]
    pxy = c[1] + jx * c[5] + jy * c[2] + jx * jy * c[8]
    pyy = c[4] + 2.0 * jy * c[5] + jy * jy * c[8]
    return pxx, pxy, pyy


def sigma_across_m(cov: tuple[float, float, float], direction_rad: float) -> float:
    """1-sigma of a 2x2 covariance ``(xx, xy, yy)`` across a direction, metres."""
    c, s = math.cos(direction_rad), math.sin(direction_rad)
    var = s * s * cov[0] - 2.0 * c * s * cov[1] + c * c * cov[2]
    return math.sqrt(max(var, 0.0))


def sigma_along_m(cov: tuple[float, float, float], direction_rad: float) -> float:
    """1-sigma of a 2x2 covariance ``(xx, xy, yy)`` along a direction, metres."""
    c, s = math.cos(direction_rad), math.sin(direction_rad)
    var = c * c * cov[0] + 2.0 * c * s * cov[1] + s * s * cov[2]
    return math.sqrt(max(var, 0.0))


def lane_band_mass(offset_m: float, sigma_m: float, lo_m: float, hi_m: float) -> float:
    """Probability that ``N(offset_m, sigma_m^2)`` lies in ``[lo_m, hi_m]``."""
    k = 1.0 / (sigma_m * _SQRT2)
    return 0.5 * (math.erf((hi_m - offset_m) * k) - math.erf((lo_m - offset_m) * k))



def containing_lane(bands: dict[str, tuple[float, float]], offset_m: float) -> str:
    """The lane whose band ``(lo, hi)`` contains the offset, else the one whose band is nearest."""
    best, best_d = "", math.inf
    for lane_id, (lo, hi) in bands.items():
        d = max(lo - offset_m, offset_m - hi, 0.0)
        if d < best_d:
            best, best_d = lane_id, d
    return best


def normalised(weights: dict[_K, float]) -> dict[_K, float]:
    """The weights scaled to sum to one (uniform when their sum is not positive)."""
    total = sum(weights.values())
    if total <= 0.0:
        n = len(weights)
        return {k: 1.0 / n for k in weights}
    return {k: v / total for k, v in weights.items()}
