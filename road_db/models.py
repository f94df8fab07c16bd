"""The onboard lane geometry database: its file schema as pydantic models.

Frames and units
----------------
* Every coordinate is in the database's **local metric frame**: ``x`` east, ``y`` north, metres, right-handed
  (heading 0 rad points along +x, counter-clockwise positive). An optional WGS-84 origin ties the frame to the
  globe (a local tangent plane at that origin); SUMO imports use SUMO's network coordinates as this frame.
* A section's **reference line** (``centreline``) is a polyline in the direction of travel. ``s_m`` is the arc
  length along it from its first point. Lateral offsets ``offset_m`` are signed distances from it, **positive to
  the left** of the direction of travel.
* Lanes are numbered as SUMO does: ``index`` 0 is the rightmost lane. Lane IDs are unique in the database
  (SUMO style ``<section>_<index>`` is recommended, not required).

These models describe and validate single records. Whole-database consistency (dangling IDs, overlapping loops,
self-intersecting centrelines, ...) is checked by :mod:`road_db.validate`; fast queries live in
:mod:`road_db.index`.
"""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocol.ids import Id  # IDs go into Zenoh key expressions: one rule for the database and the wire

__all__ = ["Id"]

Point = tuple[float, float]
"""A point ``(x_m, y_m)`` in the local metric frame."""

SCHEMA_VERSION = 1


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)  # NaN passes every bound check


class GeodeticOrigin(_Frozen):
    """WGS-84 position of the local frame's origin (the tangent point of the local east-north plane)."""

    lat_deg: float = Field(ge=-90.0, le=90.0)
    lon_deg: float = Field(ge=-180.0, le=180.0)
    alt_m: float = 0.0


class LocalFrame(_Frozen):
    """The local metric frame: x east, y north, metres; optionally anchored to WGS-84."""

    description: str = "local east-north frame, metres"
    geodetic_origin: GeodeticOrigin | None = None


class Lane(_Frozen):
    """One lane of a section.

    The lane's centre runs parallel to the section's reference line at ``centre_offset_m`` (left positive).
    The lane exists over ``[start_s_m, end_s_m]`` of the section (``end_s_m`` None means to the section's end):
    a lane drop is a lane whose ``end_s_m`` is before the section's end; the last ``taper_m`` metres before
    ``end_s_m`` are the merge taper, where the lane is still drivable but must be left.
    """

    id: Id
    index: int = Field(ge=0, description="0 = rightmost lane, as in SUMO")
    width_m: float = Field(gt=0.0, le=10.0)
    centre_offset_m: float = Field(description="lateral offset of the lane centre from the reference line, left +")
    start_s_m: float = Field(default=0.0, ge=0.0)
    end_s_m: float | None = Field(default=None, ge=0.0)
    taper_m: float = Field(default=0.0, ge=0.0)
    speed_limit_mps: float | None = Field(default=None, gt=0.0)


class Section(_Frozen):
    """A directed road section (a SUMO edge): reference line, lanes and the stop line at its downstream end."""

    id: Id
    name: str = ""
    centreline: list[Point] = Field(min_length=2, description="reference line polyline, direction of travel")
    lanes: list[Lane] = Field(min_length=1)
    stop_line_s_m: float | None = Field(
        default=None, ge=0.0, description="position of the stop line along the section, if it ends at one"
    )
    speed_limit_mps: float = Field(default=13.89, gt=0.0)

    @field_validator("centreline")
    @classmethod
    def _finite_points(cls, pts: list[Point]) -> list[Point]:
        for i, (x, y) in enumerate(pts):
            if not (abs(x) < 1e8 and abs(y) < 1e8):
                raise ValueError(f"centreline point {i} ({x}, {y}) is not finite or is absurdly far")
        return pts


class IntersectionKind(StrEnum):
    SIGNALISED = "signalised"
    PRIORITY = "priority"
    CONTINUATION = "continuation"
    """Sections that simply continue one another (a lane count change, a change of curvature): no junction."""


class SignalPlan(_Frozen):
    """A fixed-time signal plan. A group is green while ``(t_s - offset_s) mod cycle_s`` is in its window."""

    cycle_s: float = Field(gt=0.0)
    offset_s: float = 0.0
    green_windows_s: dict[Id, tuple[float, float]] = Field(
        description="signal group -> (green start, green end) within the cycle, seconds"
    )


class Connection(_Frozen):
    """A legal movement through an intersection, from the end of one lane to the start of another.

    ``path`` is the geometry driven through the intersection (from the from-lane's end to the to-lane's start);
    two points for a straight connection, more for a turn. Empty when the sections touch (a continuation).
    """

    from_section: Id
    from_lane: Id
    to_section: Id
    to_lane: Id
    path: list[Point] = Field(default_factory=list)
    signal_group: Id | None = None
    turn: str = Field(default="straight", pattern=r"^(straight|left|right|uturn)$")


class Intersection(_Frozen):
    """A junction: where sections meet, with its legal lane-to-lane connections."""

    id: Id
    kind: IntersectionKind = IntersectionKind.SIGNALISED
    position: Point | None = None
    connections: list[Connection] = Field(default_factory=list)
    signal_plan: SignalPlan | None = None


class Loop(_Frozen):
    """An inductive loop detector (a calibration point).

    The detection zone covers ``[s_m, s_m + length_m]`` along the section, across lane ``lane_id``; ``s_m`` is the
    upstream (entry) edge, the edge a vehicle's front bumper actuates the loop at.
    """

    id: Id
    section_id: Id
    lane_id: Id
    s_m: float = Field(ge=0.0)
    length_m: float = Field(default=2.0, gt=0.0, le=30.0)
    rsu_id: Id


class Rsu(_Frozen):
    """A roadside unit: owns loops and broadcasts their calibration messages."""

    id: Id
    position: Point
    loop_ids: list[Id] = Field(default_factory=list)
    range_m: float = Field(default=300.0, gt=0.0)


class RoadDatabase(_Frozen):
    """The whole database file (the project's JSON format; see ``cvis roaddb schema``)."""

    schema_version: int = Field(default=SCHEMA_VERSION, ge=1, le=SCHEMA_VERSION)
    name: str = ""
    frame: LocalFrame = LocalFrame()
    sections: list[Section] = Field(min_length=1)
    intersections: list[Intersection] = Field(default_factory=list)
    loops: list[Loop] = Field(default_factory=list)
    rsus: list[Rsu] = Field(default_factory=list)
