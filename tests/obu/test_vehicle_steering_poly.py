"""Steering ratio as a polynomial in the steering-wheel angle (paper eq. 3.1 / Figure 6, f(gamma)): validation,
evaluation, sampling into the table every consumer reads, and profiles that use it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pydantic
import pytest

from obu.can.decoder import steering_wheel_from_road_wheel
from obu.profile import ProfileError, builtin_profile_path, load_profile
from obu.reckoning.kinematics import SteeringMap
from obu.vehicle import VehicleGeometry, polynomial_ratio

BASE = {"wheelbase_m": 2.686, "track_m": 1.55, "front_overhang_m": 0.9}
POLY = [15.5, -0.003, 1.0e-6]
SIM = builtin_profile_path("cvis_sim_car")
SIM_TABLE = "steering_ratio_table = [[0.0, 15.5], [500.0, 14.0]]"


def _poly_value(coefficients: list[float], angle_deg: float) -> float:
    a = abs(angle_deg)
    return sum(c * a**k for k, c in enumerate(coefficients))


def _sim_variant(tmp_path: Path, geometry_lines: str, old: str = SIM_TABLE, *, name: str = "variant.toml") -> Path:
    dbc = SIM.parent / "cvis_sim_car.dbc"
    text = SIM.read_text().replace('dbc_path = "cvis_sim_car.dbc"', f'dbc_path = "{dbc.as_posix()}"')
    assert old in text
    path = tmp_path / name
    path.write_text(text.replace(old, geometry_lines, 1))
    return path


def _error(path: Path) -> str:
    with pytest.raises(ProfileError) as info:
        load_profile(path)
    return str(info.value)


def test_polynomial_ratio_matches_the_polynomial() -> None:
    g = VehicleGeometry(**BASE, steering_ratio_poly=POLY)
    for angle_deg in (0.0, 0.5, 12.3, -45.0, 100.0, -250.25, 499.9, 777.7, 900.0):
        expected = _poly_value(POLY, angle_deg)
        assert polynomial_ratio(POLY, angle_deg) == pytest.approx(expected, rel=1e-12)
        assert g.steering_ratio(math.radians(angle_deg)) == pytest.approx(expected, rel=1e-7)
        assert g.road_wheel_angle_rad(math.radians(angle_deg)) == pytest.approx(
            math.radians(angle_deg) / expected, rel=1e-7, abs=1e-15)
    # held at the value at steering_ratio_poly_max_deg beyond it
    assert g.steering_ratio(math.radians(1200.0)) == pytest.approx(_poly_value(POLY, 900.0), rel=1e-12)


def test_hot_paths_see_the_polynomial() -> None:
    g = VehicleGeometry(**BASE, steering_ratio_poly=POLY)
    smap = SteeringMap(g)
    angles_rad = np.radians(np.array([-700.0, -90.0, 0.0, 3.3, 180.0, 480.0]))
    expected = angles_rad / np.array([_poly_value(POLY, math.degrees(a)) for a in angles_rad])
    assert smap.road_wheel_array(angles_rad) == pytest.approx(expected, rel=1e-7)
    for a, e in zip(angles_rad, expected, strict=True):
        assert smap.road_wheel_rad(float(a)) == pytest.approx(float(e), rel=1e-7, abs=1e-15)
        delta = g.road_wheel_angle_rad(float(a))  # the decoder inverts the same sampled map
        assert steering_wheel_from_road_wheel(g, delta) == pytest.approx(float(a), rel=1e-9, abs=1e-12)


def test_constant_polynomial_is_exactly_a_constant_ratio() -> None:
    for r in (16.9, 14.0):
        poly = VehicleGeometry(**BASE, steering_ratio_poly=[r])
        poly_zeros = VehicleGeometry(**BASE, steering_ratio_poly=[r, 0.0, 0.0])
        table = VehicleGeometry(**BASE, steering_ratio_table=[(0.0, r)])
        assert poly.steering_ratio_table == poly_zeros.steering_ratio_table == table.steering_ratio_table
        maps = [SteeringMap(g) for g in (poly, poly_zeros, table)]
        for angle_deg in (-720.0, -10.0, 0.0, 0.1, 33.0, 1000.0):
            gamma = math.radians(angle_deg)
            assert poly.steering_ratio(gamma) == table.steering_ratio(gamma) == r
            assert len({m.road_wheel_rad(gamma) for m in maps}) == 1
        arr = np.radians(np.linspace(-600.0, 600.0, 13))
        assert np.array_equal(maps[0].road_wheel_array(arr), maps[2].road_wheel_array(arr))


def test_linear_polynomial_is_sampled_exactly() -> None:
    g = VehicleGeometry(**BASE, steering_ratio_poly=[15.5, -0.003], steering_ratio_poly_max_deg=500.0)
    assert g.steering_ratio_table == [(0.0, 15.5), (500.0, 14.0)]


def test_non_positive_ratio_rejected_naming_the_angle() -> None:
    with pytest.raises(pydantic.ValidationError) as info:
        VehicleGeometry(**BASE, steering_ratio_poly=[15.5, -0.03])
    msg = str(info.value)
    assert "steering_ratio_poly" in msg and "not > 0, at |steering-wheel angle| = 517 deg" in msg
    # inside a narrower steering range the same polynomial is fine
    g = VehicleGeometry(**BASE, steering_ratio_poly=[15.5, -0.03], steering_ratio_poly_max_deg=500.0)
    assert g.steering_ratio(math.radians(500.0)) == pytest.approx(0.5)


def test_profile_with_polynomial_loads(tmp_path: Path) -> None:
    lines = "steering_ratio_poly = [15.5, -0.003, 1.0e-6]\nsteering_ratio_poly_max_deg = 780.0"
    p = load_profile(_sim_variant(tmp_path, lines))
    assert p.geometry.steering_ratio_poly == POLY
    for angle_deg in (0.0, 100.0, -333.0, 780.0):
        assert p.geometry.steering_ratio(math.radians(angle_deg)) == pytest.approx(_poly_value(POLY, angle_deg),
                                                                                   rel=1e-7)
    assert p.model_dump()["geometry"]["steering_ratio_poly"] == POLY
    assert "steering_ratio_table" not in p.model_dump()["geometry"]
    assert type(p).model_validate(p.model_dump()) == p


def test_constant_polynomial_profile_equals_constant_table_profile(tmp_path: Path) -> None:
    poly = load_profile(_sim_variant(tmp_path, "steering_ratio_poly = [15.5]", name="poly.toml"))
    table = load_profile(_sim_variant(tmp_path, "steering_ratio_table = [[0.0, 15.5]]", name="table.toml"))
    assert poly.geometry.steering_ratio_table == table.geometry.steering_ratio_table == [(0.0, 15.5)]
    assert poly.model_copy(update={"geometry": table.geometry}) == table


def test_profile_errors_name_the_field(tmp_path: Path) -> None:
    msg = _error(_sim_variant(tmp_path, "steering_ratio_poly = [15.5, -0.03]"))
    assert msg.startswith(f"{tmp_path / 'variant.toml'}: geometry.steering_ratio_poly: ratio is ")
    assert "at |steering-wheel angle| = 517 deg" in msg
    msg = _error(_sim_variant(tmp_path, f"{SIM_TABLE}\nsteering_ratio_poly = [15.5]"))
    assert "geometry.steering_ratio_poly: give steering_ratio_table or steering_ratio_poly, not both" in msg
    msg = _error(_sim_variant(tmp_path, ""))
    assert "geometry.steering_ratio_table: Field required (or give steering_ratio_poly instead)" in msg
    msg = _error(_sim_variant(tmp_path, "steering_ratio_poly = [15.5, nan]"))
    assert "geometry.steering_ratio_poly: coefficient c1 is nan, must be finite" in msg
    msg = _error(_sim_variant(tmp_path, f"{SIM_TABLE}\nsteering_ratio_poly_max_deg = 600.0"))
    assert "geometry.steering_ratio_poly_max_deg: only with steering_ratio_poly" in msg
    msg = _error(_sim_variant(tmp_path, "steering_ratio_poly = []"))
    assert "geometry.steering_ratio_poly" in msg


def test_ratio_growing_faster_than_the_angle_rejected() -> None:
    with pytest.raises(pydantic.ValidationError, match=r"angle / ratio stops increasing at .* = 388 deg"):
        VehicleGeometry(**BASE, steering_ratio_poly=[15.0, 0.0, 1.0e-4])


def test_polynomial_must_cover_the_accepted_steering_range(tmp_path: Path) -> None:
    # the sim car's STEER_ANGLE has the DBC range [-780|780] (use_dbc_range defaults to true)
    msg = _error(_sim_variant(tmp_path, "steering_ratio_poly = [15.5, -0.003]\nsteering_ratio_poly_max_deg = 700"))
    assert "geometry.steering_ratio_poly_max_deg: 700 deg does not cover" in msg
    assert "up to 780 deg" in msg and "the DBC range of STEER_ANGLE" in msg
    # a valid_range narrows what the profile accepts
    narrowed = _sim_variant(tmp_path, "steering_ratio_poly = [15.5, -0.003]\nsteering_ratio_poly_max_deg = 700")
    narrowed.write_text(narrowed.read_text().replace('signals = ["STEER_ANGLE"]\n',
                                                     'signals = ["STEER_ANGLE"]\nvalid_range = [-650.0, 650.0]\n'))
    assert load_profile(narrowed).geometry.steering_ratio_poly_max_deg == 700.0
    # a table is held constant anyway: no such check
    assert load_profile(_sim_variant(tmp_path, "steering_ratio_table = [[0.0, 15.5]]")).has_steering
