"""The per-section record of :class:`road_db.index.RoadIndex` and the lane-band queries on it (pure, internal).

Frames and units: along a section, ``s_m`` is the arc length of its reference line from its first point and
``offset_m`` the signed lateral distance from it, positive to the left, both in metres of the database's local
x/y frame (x east, y north).

Lane bands: lane ``l`` covers offsets ``[centre_offset_m - width_m/2, centre_offset_m + width_m/2]`` wherever
``start_s_m <= s <= end_s_m`` (``end_s_m`` None = the section's end), with a tolerance of :data:`S_TOL_M`.
"""

from __future__ import annotations

from dataclasses import dataclass

from road_db.geometry import Polyline
from road_db.models import Connection, Lane, Loop, Section

#: Lateral/longitudinal tolerance when deciding whether ``s`` lies inside a lane's range or a section, metres.
S_TOL_M = 1e-6


@dataclass(frozen=True, slots=True)
class Band:
    """A lane's band: offsets ``[lo_m, hi_m]`` over ``[start_s_m, end_s_m]`` (``end_s_m`` resolved), metres."""

    lane: Lane
    lo_m: float
    hi_m: float
    start_s_m: float
    end_s_m: float


@dataclass(frozen=True, slots=True)
class SectionEntry:
    """A section with its reference line, lane bands, loops and outgoing connections."""

    section: Section
    line: Polyline
    bands: tuple[Band, ...]  # index order (rightmost first)
    loops: tuple[Loop, ...]  # sorted by s_m
    successors: tuple[Connection, ...]
    extent_m: float  # max |offset| of any lane edge


def bands_at(entry: SectionEntry, s_m: float) -> list[Band]:
    """The bands whose lane exists at ``s_m`` (index order); empty outside the section."""
    if s_m < -S_TOL_M or s_m > entry.line.length_m + S_TOL_M:
        return []
    return [b for b in entry.bands if b.start_s_m - S_TOL_M <= s_m <= b.end_s_m + S_TOL_M]


def lane_in(entry: SectionEntry, s_m: float, offset_m: float) -> Lane | None:
    """The lane whose band contains ``offset_m`` at ``s_m`` (on a shared edge the lower index wins), or None."""
    for b in bands_at(entry, s_m):
        if b.lo_m - S_TOL_M <= offset_m <= b.hi_m + S_TOL_M:
            return b.lane
    return None
