"""Map aiding's assumptions and outcome, and its pure helpers (no I/O, no clock).

:class:`MapAidConfig` states every assumption and threshold of :class:`obu.map_aiding.MapAider` (SI units: metres,
seconds, radians, m/s, rad/s; 1-sigma values), :class:`AidOutcome` is what one of its checks did, :func:`inflation`
the AR(1) variance factor of correlated pseudo-measurements and :func:`lane_keeping_posterior` the lane a
lane-keeping driver most probably keeps (offsets from the section's reference line, metres, left +). The method is
documented in :mod:`obu.map_aiding`, which re-exports the public names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from obu.matching_model import MatchResult
from road_db.index import RoadIndex

__all__ = ["AidOutcome", "MapAidConfig", "inflation", "lane_keeping_posterior"]


class MapAidConfig(BaseModel):
    """Map-aiding assumptions and thresholds (SI units, 1-sigma values; see the module docstring)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = True
    lane_model: Literal["gauss_markov", "inflated"] = Field(
        default="inflated", description="the driver's offset in the lane: inflated white noise, or a filter state")
    lane_white_sigma_m: float = Field(default=0.05, gt=0.0, le=1.0,
                                      description="gauss_markov: white part of each lateral measurement")
    check_period_s: float = Field(default=0.1, gt=0.0, le=10.0, description="manoeuvre checks this often")
    update_period_s: float = Field(default=0.5, gt=0.0, le=60.0, description="pseudo-measurements this often")
    min_distance_m: float = Field(default=2.0, ge=0.0, description="and at least this far apart")
    min_speed_mps: float = Field(default=2.0, ge=0.0)
    lane_keeping_sigma_m: float = Field(default=0.25, gt=0.0, le=2.0, description="lateral position in the lane")
    weaving_corr_s: float = Field(default=5.0, gt=0.0, le=60.0, description="its correlation time")
    weaving_speed_sigma_mps: float = Field(default=0.15, gt=0.0, le=2.0, description="lateral speed of weaving")
    heading_corr_s: float = Field(default=1.0, gt=0.0, le=60.0, description="correlation time of its heading")
    min_heading_sigma_rad: float = Field(default=0.005, gt=0.0, le=0.5)
    max_heading_sigma_rad: float = Field(default=0.1, gt=0.0, le=1.0)
    map_sigma_m: float = Field(default=0.1, ge=0.0, le=2.0, description="lane centre line accuracy")
    map_heading_sigma_rad: float = Field(default=0.003, ge=0.0, le=0.5)
    min_lane_probability: float = Field(default=0.9, ge=0.0, le=1.0, description="matcher's lane posterior")
    max_sigma_across_m: float = Field(default=3.5, gt=0.0, description="lane not resolved beyond: no aiding")
    lane_resolve_probability: float = Field(default=0.95, ge=0.5, le=1.0,
                                            description="lane-keeping posterior of the lane for a lateral update")
    heading_when_unresolved: bool = Field(default=True, description="lane not resolved: measure the heading only")
    gate_mahalanobis: float = Field(default=3.0, gt=0.0)
    reject_inflation_m: float = Field(default=0.3, ge=0.0, le=10.0, description="pose sigma added on a rejection")
    reject_inflation_rad: float = Field(default=0.02, ge=0.0, le=1.0, description="heading sigma added on one")
    manoeuvre_heading_rad: float = Field(default=0.035, gt=0.0, le=1.0, description="heading change vs the lane")
    manoeuvre_yaw_rate_rps: float = Field(default=0.15, gt=0.0, le=2.0, description="yaw rate against the road")
    use_heading: bool = Field(default=False, description="also measure the heading (else the lateral offset only)")
    heading_ref_s: float = Field(default=6.0, gt=0.0, description="time constant of the lane-keeping heading")
    settle_s: float = Field(default=1.0, ge=0.0, le=60.0, description="suspended this long after a manoeuvre")
    max_manoeuvre_s: float = Field(default=8.0, gt=0.0, description="longer: drift, not a manoeuvre (resume)")
    bias_drift_sigmas: float = Field(default=2.0, gt=0.0, le=10.0,
                                     description="heading drift the unlearned yaw-rate bias may cause, in sigmas")
    trusted_heading_sigma_rad: float = Field(default=0.03, gt=0.0, le=1.0,
                                             description="heading 1-sigma at the reference beyond: not trusted")
    min_lane_change_s: float = Field(default=4.0, ge=0.0, le=30.0,
                                     description="untrusted reference: a manoeuvre lasts at least this long")
    steady_s: float = Field(default=1.0, gt=0.0, le=10.0, description="yaw rate quiet this long: manoeuvre over")
    quiet_yaw_rate_rps: float = Field(default=0.03, gt=0.0, le=1.0, description="within this of its mean")
    quiet_mean_yaw_rate_rps: float = Field(default=0.04, gt=0.0, le=1.0, description="mean within this (bias)")
    quiet_mean_floor_rps: float = Field(
        default=0.01, gt=0.0, le=1.0,
        description="the mean limit is the smaller of quiet_mean_yaw_rate_rps and this plus bias_drift_sigmas "
        "sigma of the unlearned yaw-rate bias: a slow lane change back must not pass for a bias")


@dataclass(frozen=True, slots=True)
class AidOutcome:
    """What one check did: ``kind`` is ``applied`` (lateral, with the heading when measured), ``heading`` (the
    heading only: lane not resolved, or re-estimated after a manoeuvre), ``rejected`` (gate), ``manoeuvre``,
    ``suspended``, ``unavailable`` (off a section, lane not resolved), ``slow`` or ``waiting`` (not due yet); the
    innovations (measured minus predicted, NaN when not computed) are the lateral offset (m) and heading (rad)."""

    t_ns: int
    kind: str
    innovation_across_m: float = math.nan
    innovation_heading_rad: float = math.nan


def inflation(dt_s: float, corr_s: float) -> float:
    """Variance factor (1 + rho) / (1 - rho) of AR(1) samples dt apart, rho = exp(-dt / tau)."""
    rho = math.exp(-max(dt_s, 1e-3) / corr_s)
    return (1.0 + rho) / (1.0 - rho)


def lane_keeping_posterior(index: RoadIndex, m: MatchResult, spread_m: float) -> tuple[str | None, float]:
    """The most probable lane for a driver keeping some lane, and its posterior: lane ``k`` (of those existing at
    ``m.s_m``) weighs ``exp(-(offset - centre_k)^2 / (2 (sigma_across^2 + spread^2)))``, ``offset`` the reckoned
    offset from the reference line (m, left +), ``sigma_across`` the match's full 1-sigma across the road and
    ``spread_m`` the driver's and the map's own spread about a lane centre. ``(None, 0)`` off the lanes."""
    if m.section_id is None or m.s_m is None or m.offset_m is None or m.in_intersection:
        return None, 0.0
    lanes = index.lanes_at(m.section_id, m.s_m)
    if not lanes:
        return None, 0.0
    var = m.sigma_across_m**2 + spread_m**2
    logw = [-((m.offset_m - ln.centre_offset_m) ** 2) / (2.0 * var) for ln in lanes]
    top = max(logw)
    w = [math.exp(v - top) for v in logw]
    k = max(range(len(lanes)), key=lambda i: w[i])
    return lanes[k].id, w[k] / sum(w)
