"""Vehicle profiles: the shipped ones load with the right values; every kind of bad profile is a ProfileError
naming the file and the field."""

from __future__ import annotations

import math
from pathlib import Path

import pydantic
import pytest

from obu.profile import (
    BUILTIN_PROFILES,
    ProfileError,
    VehicleProfile,
    builtin_profile_path,
    find_profile,
    load_profile,
)
from obu.sample import MotionSample
from tests.obu.profile_errors import profile_error

SIM = builtin_profile_path("cvis_sim_car")
SIM_DBC = SIM.parent / "cvis_sim_car.dbc"


def _variant(tmp_path: Path, old: str, new: str, *, base: Path = SIM) -> Path:
    """The sim profile with one text replaced, written to tmp_path with an absolute DBC path."""
    text = base.read_text().replace('dbc_path = "cvis_sim_car.dbc"', f'dbc_path = "{SIM_DBC.as_posix()}"')
    if old:
        assert old in text, f"test setup: {old!r} not in {base.name}"
        text = text.replace(old, new, 1)
    path = tmp_path / "variant.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", BUILTIN_PROFILES)
def test_builtin_profiles_load(name: str) -> None:
    profile = load_profile(builtin_profile_path(name))
    assert profile.name == name
    assert profile.dbc_path.is_absolute() and profile.dbc_path.is_file()
    assert profile.dbc_path.parent == builtin_profile_path(name).parent


def test_rav4_profile_values() -> None:
    p = load_profile(builtin_profile_path("toyota_rav4_2017"))
    assert p.geometry.wheelbase_m == 2.65
    assert p.geometry.track_m == 1.57
    assert p.geometry.front_overhang_m == 0.95
    assert p.geometry.steering_ratio(math.radians(100.0)) == 16.9
    assert p.speed_source == "rear_mean"
    assert p.trigger_message == "WHEEL_SPEEDS"
    assert p.has_steering and p.has_yaw_rate
    steer = p.signals.steering_wheel_angle
    assert steer is not None and steer.signals == ["STEER_ANGLE", "STEER_FRACTION"] and steer.sign == 1
    assert p.resolution_si("wheel_speed_fl") == pytest.approx(0.01 / 3.6)
    assert p.resolution_si("steering_wheel_angle") == pytest.approx(math.radians(0.1))
    assert p.resolution_si("road_wheel_angle") is None
    assert p.messages["STEER_ANGLE_SENSOR"].checksum == "toyota"
    assert p.limits.gap_limit_s == 0.1


def test_sim_profiles_values() -> None:
    can_p = load_profile(builtin_profile_path("cvis_sim_car"))
    obd = load_profile(builtin_profile_path("cvis_sim_car_obd"))
    for p in (can_p, obd):
        assert p.geometry.wheelbase_m == 2.686
        assert p.geometry.track_m == 1.55
        assert p.geometry.steering_ratio(0.0) == 15.5
        assert p.geometry.steering_ratio(math.radians(250.0)) == pytest.approx(14.75)
        assert p.geometry.steering_ratio(math.radians(600.0)) == 14.0
    assert can_p.messages["WHEEL_SPEEDS"].rate_hz == 50.0 and can_p.messages["VEHICLE_SPEED"].rate_hz == 25.0
    assert can_p.messages["STEERING"].counter_signal == "COUNTER"
    assert obd.speed_source == "vehicle" and obd.trigger_message == "OBD_RESPONSE"
    assert not obd.has_steering and not obd.has_yaw_rate
    assert obd.messages["OBD_RESPONSE"].rate_hz == 5.0
    assert obd.messages["OBD_RESPONSE"].match == {"LENGTH": 3, "SERVICE": 0x41, "PID": 0x0D}
    assert obd.resolution_si("vehicle_speed") == pytest.approx(1 / 3.6)


def test_speed_mps_follows_speed_source() -> None:
    p = load_profile(builtin_profile_path("cvis_sim_car"))
    s = MotionSample(
        t_ns=0, wheel_speed_fl_mps=1.0, wheel_speed_fr_mps=2.0, wheel_speed_rl_mps=3.0, wheel_speed_rr_mps=5.0
    )
    assert p.speed_mps(s) == 4.0
    assert p.speed_mps(MotionSample(t_ns=0, wheel_speed_rl_mps=3.0)) is None
    obd = load_profile(builtin_profile_path("cvis_sim_car_obd"))
    assert obd.speed_mps(MotionSample(t_ns=0, vehicle_speed_mps=7.5)) == 7.5


def test_profile_is_frozen() -> None:
    p = load_profile(SIM)
    with pytest.raises(pydantic.ValidationError):
        p.name = "other"  # type: ignore[misc]
    assert isinstance(p, VehicleProfile)


def test_find_profile_by_name_or_path(tmp_path: Path) -> None:
    assert find_profile("cvis_sim_car_obd").name == "cvis_sim_car_obd"
    assert find_profile(_variant(tmp_path, "", "")).name == "cvis_sim_car"


def test_unknown_builtin_name() -> None:
    with pytest.raises(ProfileError, match=r"no built-in profile 'vw_golf'.*toyota_rav4_2017"):
        builtin_profile_path("vw_golf")


def test_missing_file(tmp_path: Path) -> None:
    msg = profile_error(tmp_path / "nope.toml")
    assert "nope.toml" in msg and "no such profile file" in msg


def test_invalid_toml(tmp_path: Path) -> None:
    path = _variant(tmp_path, "rate_hz = 50.0", "rate_hz = = 50")
    msg = profile_error(path)
    assert "variant.toml" in msg and "invalid TOML" in msg


@pytest.mark.parametrize(
    ("old", "new", "fields"),
    [
        ("wheelbase_m = 2.686\n", "", ["geometry.wheelbase_m", "Field required"]),
        ("wheelbase_m = 2.686", "wheelbase_m = -1.0", ["geometry.wheelbase_m", "greater than"]),
        ('unit = "deg"', 'unit = "grad"', ["signals.steering_wheel_angle.unit", "'grad'"]),
        ('unit = "deg/s"', 'unit = "deg"', ["signals.yaw_rate.unit"]),
        ('signals = ["STEER_ANGLE"]', 'signals = ["STEER_ANGLE"]\nsign = 2', ["signals.steering_wheel_angle.sign"]),
        ("valid_range = [0.0, 300.0]", "valid_range = [300.0, 0.0]", ["signals.wheel_speed_fl.valid_range"]),
        ("resolution = 0.1", "resolution = 0.0", ["signals.steering_wheel_angle.resolution"]),
        ('speed_source = "rear_mean"', 'speed_source = "left_mean"', ["speed_source"]),
        ('checksum = "toyota"', 'checksum = "crc8"', ["messages.STEERING.checksum"]),
        ("rate_hz = 25.0", "rate_hz = 0", ["messages.VEHICLE_SPEED.rate_hz"]),
        ("gap_limit_s = 0.1", "gap_limt_s = 0.1", ["limits.gap_limt_s", "Extra inputs"]),
        ("[signals.yaw_rate]", "[signals.yaw]", ["signals.yaw", "Extra inputs"]),
        ('name = "cvis_sim_car"', 'name = "sim car/1"', ["name", "pattern"]),
    ],
)
def test_schema_errors_name_the_field(tmp_path: Path, old: str, new: str, fields: list[str]) -> None:
    msg = profile_error(_variant(tmp_path, old, new))
    assert msg.startswith(str(tmp_path / "variant.toml"))
    for f in fields:
        assert f in msg


def test_speed_source_needs_its_signals(tmp_path: Path) -> None:
    path = _variant(tmp_path, 'speed_source = "rear_mean"', 'speed_source = "vehicle"', base=SIM)
    assert load_profile(path).trigger_message == "VEHICLE_SPEED"
    obd = builtin_profile_path("cvis_sim_car_obd")
    msg = profile_error(_variant(tmp_path, 'speed_source = "vehicle"', 'speed_source = "front_left"', base=obd))
    assert "speed_source: 'front_left' needs signals.wheel_speed_fl" in msg


def test_speed_source_signals_must_share_a_message(tmp_path: Path) -> None:
    path = _variant(
        tmp_path,
        'message = "WHEEL_SPEEDS"\nsignals = ["WHEEL_SPEED_RR"]',
        'message = "VEHICLE_SPEED"\nsignals = ["VEHICLE_SPEED"]',
    )
    assert "must share one message" in profile_error(path)


def test_message_without_table_and_unused_table(tmp_path: Path) -> None:
    msg = profile_error(_variant(tmp_path, "[messages.YAW_RATE]", "[messages.YAW_RATES]"))
    assert "signals.yaw_rate.message: 'YAW_RATE' has no [messages.YAW_RATE] table" in msg
    assert "messages: ['YAW_RATES'] not used" in msg


def test_both_steering_kinds_rejected(tmp_path: Path) -> None:
    path = _variant(
        tmp_path,
        "[signals.yaw_rate]",
        '[signals.road_wheel_angle]\nmessage = "STEERING"\nsignals = '
        '["STEER_ANGLE"]\nunit = "deg"\nresolution = 0.1\n\n[signals.yaw_rate]',
    )
    assert "steering_wheel_angle or road_wheel_angle, not both" in profile_error(path)


def test_dbc_missing(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text(SIM.read_text())  # relative dbc_path now points into tmp_path
    msg = profile_error(path)
    assert "dbc_path: no such file" in msg and str(tmp_path / "cvis_sim_car.dbc") in msg


def test_dbc_unparseable(tmp_path: Path) -> None:
    (tmp_path / "cvis_sim_car.dbc").write_text("this is not a DBC file\n BO_ x")
    path = tmp_path / "p.toml"
    path.write_text(SIM.read_text())
    assert "dbc_path: cannot load" in profile_error(path)


def test_names_checked_against_the_dbc(tmp_path: Path) -> None:
    msg = profile_error(_variant(tmp_path, 'signals = ["YAW_RATE"]', 'signals = ["YAW_RATE_X"]'))
    assert "signals.yaw_rate.signals: message YAW_RATE has no signal 'YAW_RATE_X'" in msg
    msg = profile_error(_variant(tmp_path, 'fault_signals = ["STEER_FAULT"]', 'fault_signals = ["FAULT"]'))
    assert "signals.steering_wheel_angle.fault_signals: message STEERING has no signal 'FAULT'" in msg
    msg = profile_error(
        _variant(
            tmp_path,
            '[messages.YAW_RATE]             # 0x120\nrate_hz = 50.0\nchecksum = "toyota"\ncounter_signal = "COUNTER"',
            '[messages.YAW_RATE]\nrate_hz = 50.0\nchecksum = "toyota"\ncounter_signal = "CNT"',
        )
    )
    assert "messages.YAW_RATE: message YAW_RATE has no signal 'CNT'" in msg


def test_message_missing_from_dbc(tmp_path: Path) -> None:
    text = 'message = "YAW_RATE"'
    path = _variant(tmp_path, text, 'message = "GYRO"')
    path.write_text(path.read_text().replace("[messages.YAW_RATE]", "[messages.GYRO]"))
    msg = profile_error(path)
    assert "messages.GYRO: no message 'GYRO' in cvis_sim_car.dbc" in msg


def test_rate_checked_against_dbc_cycle_time(tmp_path: Path) -> None:
    msg = profile_error(_variant(tmp_path, "rate_hz = 25.0", "rate_hz = 100.0"))
    assert "messages.VEHICLE_SPEED.rate_hz: 100.0 Hz disagrees with the DBC cycle time 40 ms" in msg
