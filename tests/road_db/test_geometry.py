"""Polyline geometry with known answers: straight lines, circle arcs, round trips, self-intersection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from road_db.geometry import (
    Polyline,
    geodetic_to_local,
    local_to_geodetic,
    polyline_length_m,
    self_intersections,
    vertex_curvatures,
)
from road_db.models import GeodeticOrigin


def arc_points(radius_m: float, sweep_rad: float, step_m: float = 1.0, left: bool = True) -> list[tuple[float, float]]:
    """An arc starting at the origin heading +x, turning left (or right) with the given radius."""
    n = math.ceil(radius_m * sweep_rad / step_m)
    sign = 1.0 if left else -1.0
    return [(radius_m * math.sin(sweep_rad * k / n), sign * (radius_m - radius_m * math.cos(sweep_rad * k / n)))
            for k in range(n + 1)]


ARC_R = 100.0
ARC = Polyline(arc_points(ARC_R, math.radians(60)))


def test_straight_line_pose_length_curvature() -> None:
    line = Polyline([(0.0, 0.0), (30.0, 40.0)])
    assert line.length_m == pytest.approx(50.0)
    x, y, th = line.pose_at(25.0, 2.0)
    heading = math.atan2(40, 30)
    assert th == pytest.approx(heading)
    assert (x, y) == pytest.approx((15.0 - 2.0 * math.sin(heading), 20.0 + 2.0 * math.cos(heading)))
    assert line.curvature_at(10.0) == 0.0
    # beyond the ends: extrapolated along the end segments
    assert line.point_at(-5.0) == pytest.approx((-3.0, -4.0))
    assert line.point_at(55.0) == pytest.approx((33.0, 44.0))


def test_straight_line_projection_extrapolates_beyond_the_ends() -> None:
    line = Polyline([(0.0, 0.0), (10.0, 0.0), (20.0, 0.0)])
    s, off = line.project(np.array([[5.0, 3.0], [-4.0, -1.0], [26.0, 2.5]]))
    assert s == pytest.approx([5.0, -4.0, 26.0])
    assert off == pytest.approx([3.0, -1.0, 2.5])


def test_circle_arc_length_and_curvature() -> None:
    sweep = math.radians(60)
    assert ARC.length_m == pytest.approx(ARC_R * sweep, rel=1e-4)
    for s in np.linspace(2.0, ARC.length_m - 2.0, 25):
        assert ARC.curvature_at(float(s)) == pytest.approx(1.0 / ARC_R, rel=1e-4)
    assert vertex_curvatures(ARC.points) == pytest.approx(np.full(len(ARC.points) - 2, 1.0 / ARC_R), rel=1e-9)
    right = Polyline(arc_points(50.0, math.radians(90), left=False))
    assert right.curvature_at(20.0) == pytest.approx(-1.0 / 50.0, rel=1e-4)
    assert right.heading_at(right.length_m) == pytest.approx(-math.pi / 2, abs=0.02)


def test_heading_is_continuous_across_vertices() -> None:
    a = math.radians(20)
    kinked = Polyline([(0.0, 0.0), (10.0, 0.0), (10.0 + 10.0 * math.cos(a), 10.0 * math.sin(a))])
    s = np.linspace(0.0, kinked.length_m, 20001)
    th = kinked.headings_at(s)
    assert float(np.max(np.abs(np.diff(th)))) < 1e-3
    assert th[0] == pytest.approx(0.0)
    assert th[-1] == pytest.approx(math.radians(20))
    assert kinked.heading_at(10.0) == pytest.approx(math.radians(10))  # halfway at the vertex


@settings(max_examples=200, deadline=None)
@given(s_m=st.floats(-5.0, ARC_R * math.radians(60) + 5.0), offset_m=st.floats(-12.0, 12.0))
def test_pose_projection_round_trip_on_an_arc(s_m: float, offset_m: float) -> None:
    x, y, _ = ARC.pose_at(s_m, offset_m)
    s_back, off_back = ARC.project_point(x, y)
    assert s_back == pytest.approx(s_m, abs=1e-6)
    assert off_back == pytest.approx(offset_m, abs=1e-6)
    s2, off2 = ARC.refine(x, y, s_m + 0.7)
    assert (s2, off2) == pytest.approx((s_m, offset_m), abs=1e-6)


def test_vectorised_poses_match_scalar_ones() -> None:
    rng = np.random.default_rng(3)
    s = rng.uniform(-3.0, ARC.length_m + 3.0, 200)
    off = rng.uniform(-8.0, 8.0, 200)
    poses = ARC.poses_at(s, off)
    for k in range(0, 200, 17):
        assert tuple(poses[k]) == pytest.approx(ARC.pose_at(float(s[k]), float(off[k])))
    s_back, off_back = ARC.project(poses[:, :2])
    assert np.max(np.abs(s_back - s)) < 1e-6
    assert np.max(np.abs(off_back - off)) < 1e-6


def test_polyline_needs_two_distinct_points() -> None:
    with pytest.raises(ValueError, match="two distinct points"):
        Polyline([(1.0, 1.0), (1.0, 1.0)])
    with pytest.raises(ValueError, match="at least two points"):
        Polyline([(1.0, 1.0)])
    assert Polyline([(0.0, 0.0), (0.0, 0.0), (3.0, 4.0)]).length_m == pytest.approx(5.0)
    assert polyline_length_m([(0.0, 0.0), (3.0, 4.0), (3.0, 10.0)]) == pytest.approx(11.0)


@pytest.mark.parametrize(
    ("points", "expected"),
    [
        ([(0, 0), (10, 0), (10, 10), (5, -5)], [(0, 2)]),  # crosses its first segment
        ([(0, 0), (10, 0), (4, 0)], [(0, 1)]),  # folds back onto itself
        ([(0, 0), (10, 0), (10, 10), (0, 10), (0, 0)], [(0, 3)]),  # closed square: first and last touch
        ([(0, 0), (10, 0), (20, 5), (30, 0), (40, 5)], []),  # zigzag, fine
        (arc_points(20.0, math.radians(300)), []),  # almost a full circle, fine
        (arc_points(20.0, math.radians(400)), "some"),  # more than a full circle
    ],
)
def test_self_intersections(points: list[tuple[float, float]], expected: list[tuple[int, int]] | str) -> None:
    found = self_intersections(points)
    if expected == "some":
        assert found
    else:
        assert found == expected


def test_geodetic_round_trip() -> None:
    origin = GeodeticOrigin(lat_deg=31.2856, lon_deg=121.2147)
    assert local_to_geodetic(0.0, 0.0, origin) == pytest.approx((31.2856, 121.2147))
    lat, lon = local_to_geodetic(0.0, 1000.0, origin)
    assert lat - 31.2856 == pytest.approx(1000.0 / 110860.0, rel=1e-3)  # ~110.86 km per degree at 31 N
    assert lon == pytest.approx(121.2147)
    lat, lon = local_to_geodetic(276.6, -50.0, origin)
    assert geodetic_to_local(lat, lon, origin) == pytest.approx((276.6, -50.0), abs=1e-6)


def _reference_refine(line: Polyline, x_m: float, y_m: float, s_m: float) -> tuple[float, float]:
    """Polyline.refine written with the scalar queries (as it first was; the heading unwrapped)."""
    off = 0.0
    for _ in range(3):
        px, py = line.point_at(s_m)
        th = line._heading_unwrapped(s_m)
        c, sn = math.cos(th), math.sin(th)
        rx, ry = x_m - px, y_m - py
        along = rx * c + ry * sn
        off = -rx * sn + ry * c
        s_m += along / max(1.0 - line.curvature_at(s_m) * off, 0.1)
        if abs(along) < 1e-7:
            break
    px, py = line.point_at(s_m)
    th = line._heading_unwrapped(s_m)
    return s_m, -(x_m - px) * math.sin(th) + (y_m - py) * math.cos(th)


@pytest.mark.parametrize("line", [ARC, Polyline([(0.0, 0.0), (50.0, 10.0)]), Polyline([(0.0, 0.0), (10.0, 0.0),
                                                                                        (20.0, 5.0)])])
def test_refine_full_is_the_reference_refine_with_its_check_values(line: Polyline) -> None:
    """refine / refine_full return the reference Newton projection's (s, offset) bit for bit and, at that s, the
    along-track residual and heading_at as recomputing them from point_at / heading_at gives; also from guesses far
    off, beyond the ends and at segment midpoints."""
    rng = np.random.default_rng(2)
    mids = [float(v) for v in line.s_vertices_m[:-1] + np.diff(line.s_vertices_m) / 2]
    for k in range(600):
        s0, off0 = float(rng.uniform(-20.0, line.length_m + 20.0)), float(rng.normal(0.0, 5.0))
        x, y, _ = line.pose_at(s0, off0)
        x, y = x + float(rng.normal(0.0, 0.5)), y + float(rng.normal(0.0, 0.5))
        guess = mids[k % len(mids)] if k % 5 == 0 else s0 + float(rng.normal(0.0, 3.0 if k % 2 else 30.0))
        s, off, along, heading = line.refine_full(x, y, guess)
        assert (s, off) == line.refine(x, y, guess)
        ref = _reference_refine(line, x, y, guess)
        assert repr((s, off)) == repr(ref)
        px, py = line.point_at(s)
        th = line.heading_at(s)
        assert heading == th
        assert along == (x - px) * math.cos(th) + (y - py) * math.sin(th)
