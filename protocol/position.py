"""``PositionReport``: the lane-level position stream of one vehicle (in the spirit of SAE J2735 BSM / ETSI CAM).

Reference point and frames
--------------------------
* Every position refers to **the centre of the vehicle's front bumper** (as ETSI CAM does), whatever point the
  reckoning uses inside: ``s_m``, ``distance_to_stop_line_m``, ``x_m``/``y_m`` and ``lat_deg``/``lon_deg`` are all
  that point's.
* ``x_m``/``y_m`` are in the road database's local metric frame (x east, y north, metres); ``heading_rad`` is in the
  same frame, 0 along +x, counter-clockwise positive, in [-pi, pi]; ``yaw_rate_rps`` counter-clockwise positive.
* ``s_m`` is the arc length along section ``section_id``'s reference line; ``lateral_offset_m`` is the signed
  offset from the centre of lane ``lane_id``, **left positive**; ``distance_to_stop_line_m`` is measured along the
  section to its stop line, positive before it, negative once the bumper has crossed it.
* ``lat_deg``/``lon_deg`` are WGS-84, only when the database has a geodetic origin.

``None`` means explicitly unavailable (no section while acquiring or lost, no stop line on this section, ...).
Accuracy: ``sigma_along_m``/``sigma_across_m`` are 1-sigma errors along and across the road; ``error_ellipse`` is
the optional 1-sigma horizontal error ellipse in the local frame.

Key: :func:`protocol.keys.position_key` ``cvis/v1/position/{section}/{vehicle}``.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from protocol.envelope import Envelope, TimeNs, WireModel
from protocol.errors import field_error
from protocol.ids import MAX_FLAGS, OFF_MAP_SECTION, Flag, Id, normalise_flags

#: Sanity bound of every coordinate and distance, metres.
MAX_DISTANCE_M = 1e7


class PositionStatus(StrEnum):
    """How much the position can be trusted."""

    ACQUIRING = "acquiring"
    """Not yet calibrated since start: no map position (section, lane, s) yet."""
    TRACKING = "tracking"
    """Calibrated, errors within bounds: the lane-level position is usable."""
    DEGRADED = "degraded"
    """On the section, but not to lane level: the 1-sigma across the road has grown past the lane-level bound (long
    since the last calibration), or the inputs are stale (``can_timeout``, ``stale_steering``, ``gap``). The
    ``lane_id`` is the best guess; ``lane_confidence`` and ``sigma_across_m`` say how good."""
    LOST = "lost"
    """Errors too large, no CAN for seconds, or off the map: no map position is claimed (``section_id``, ``lane_id``,
    ``s_m`` are null, so the report goes out on the off-map key chunk ``~``); ``x_m``/``y_m`` and their sigmas are
    the last reckoning, not usable until the next calibration."""


class PositionFlag(StrEnum):
    """The flags our OBUs set; ``flags`` may carry other (newer) names as well, so a receiver must accept names it
    does not know (``PositionFlag(name)`` raises for them: compare with the values instead)."""

    CALIBRATED = "calibrated"
    """A calibration was applied since the previous report."""
    CALIBRATION_REJECTED = "calibration_rejected"
    """A calibration was rejected since the previous report (another vehicle's crossing, or one the reckoning
    contradicts). With ``calibrated`` in the same report: of two crossings since the last report, one was taken and
    one refused."""
    AMBIGUOUS_LANE = "ambiguous_lane"
    """``lane_confidence`` is below the OBU's bound (0.6 by default): the lane is a guess between neighbours."""
    OFF_LANE = "off_lane"
    """The bumper is more likely outside every lane band than in one (on a marking, a shoulder)."""
    OFF_MAP = "off_map"
    """The reckoned position matches no section or intersection (status ``lost``)."""
    IN_INTERSECTION = "in_intersection"
    """Inside an intersection box (``section_id`` is the section it leads to)."""
    CAN_TIMEOUT = "can_timeout"
    """No CAN sample for longer than the OBU's stale limit (0.5 s): the position is held, ``speed_mps`` and
    ``yaw_rate_rps`` are null; ``lost`` after 3 s."""
    STALE_STEERING = "stale_steering"
    """The last sample's steering angle is held from an older frame (its frames are late or missing)."""
    GAP = "gap"
    """The last samples were further apart than the vehicle profile's gap limit (reckoned across the gap)."""
    REVERSING = "reversing"
    """The vehicle is moving backwards (``speed_mps`` is its magnitude)."""


class ErrorEllipse(WireModel):
    """1-sigma horizontal error ellipse in the local frame: semi-axes in metres, ``orientation_rad`` the direction
    of the semi-major axis, counter-clockwise from +x, in [0, pi)."""

    semi_major_m: float = Field(ge=0.0, le=MAX_DISTANCE_M)
    semi_minor_m: float = Field(ge=0.0, le=MAX_DISTANCE_M)
    orientation_rad: float = Field(ge=0.0, lt=math.pi)

    @model_validator(mode="after")
    def _ordered(self) -> ErrorEllipse:
        if self.semi_minor_m > self.semi_major_m:
            raise field_error("semi_minor_m", f"must be <= semi_major_m ({self.semi_major_m}), got {self.semi_minor_m}")
        return self


class Provenance(WireModel):
    """The last calibration the position is reckoned from: which RSU and loop, when (the calibration's
    ``actuate_time_ns``), and how far (metres driven) and how long (seconds) the vehicle has reckoned since."""

    rsu_id: Id
    loop_id: Id
    actuate_time_ns: TimeNs
    distance_since_m: float = Field(ge=0.0, le=MAX_DISTANCE_M)
    time_since_s: float = Field(ge=0.0, le=1e7)


_Distance = Annotated[float, Field(ge=-MAX_DISTANCE_M, le=MAX_DISTANCE_M)]


class PositionReport(Envelope):
    """One vehicle's position at ``t_ns`` (UTC ns): see the module docstring for the reference point and frames."""

    type: Literal["position"] = "position"
    vehicle_id: Id
    t_ns: TimeNs
    status: PositionStatus
    section_id: Id | None = None
    lane_id: Id | None = None
    s_m: float | None = Field(default=None, ge=0.0, le=MAX_DISTANCE_M)
    distance_to_stop_line_m: _Distance | None = None
    lateral_offset_m: float | None = Field(default=None, ge=-100.0, le=100.0)
    x_m: _Distance | None = None
    y_m: _Distance | None = None
    lat_deg: float | None = Field(default=None, ge=-90.0, le=90.0)
    lon_deg: float | None = Field(default=None, ge=-180.0, le=180.0)
    heading_rad: float | None = Field(default=None, ge=-math.pi, le=math.pi)
    speed_mps: float | None = Field(default=None, ge=0.0, le=200.0)
    yaw_rate_rps: float | None = Field(default=None, ge=-100.0, le=100.0)
    sigma_along_m: float | None = Field(default=None, ge=0.0, le=MAX_DISTANCE_M)
    sigma_across_m: float | None = Field(default=None, ge=0.0, le=MAX_DISTANCE_M)
    error_ellipse: ErrorEllipse | None = None
    lane_confidence: float | None = Field(default=None, ge=0.0, le=1.0)
    provenance: Provenance | None = None
    flags: Annotated[tuple[Flag, ...], Field(max_length=MAX_FLAGS)] = ()

    @field_validator("flags")
    @classmethod
    def _sorted_unique(cls, values: tuple[str, ...]) -> tuple[str, ...]:
        return normalise_flags(values)

    @model_validator(mode="after")
    def _consistent(self) -> PositionReport:
        if self.section_id == OFF_MAP_SECTION:
            raise field_error("section_id", f"{OFF_MAP_SECTION!r} is reserved (the key chunk of no section)")
        if self.section_id is None:
            for name in ("lane_id", "s_m", "distance_to_stop_line_m"):
                if getattr(self, name) is not None:
                    raise field_error(name, "needs section_id, which is null")
        if self.lane_id is None and self.lateral_offset_m is not None:
            raise field_error("lateral_offset_m", "is from the lane centre: needs lane_id, which is null")
        for a, b in (("x_m", "y_m"), ("lat_deg", "lon_deg")):
            if (getattr(self, a) is None) != (getattr(self, b) is None):
                missing = b if getattr(self, b) is None else a
                raise field_error(missing, f"must be given with {a if missing == b else b} (both or neither)")
        return self
