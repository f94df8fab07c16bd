"""JSON vehicle profiles: read by suffix, validated exactly like TOML; every shipped TOML profile converted to JSON
loads to the same profile."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path
from typing import Any

import pytest

from obu.profile import BUILTIN_PROFILES, builtin_profile_path, find_profile, load_profile
from tests.obu.profile_errors import profile_error


def _toml_data(name: str) -> dict[str, Any]:
    return tomllib.loads(builtin_profile_path(name).read_text(encoding="utf-8"))


def _write_json(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(json.dumps(data, indent=2), encoding="utf-8")
    return path


@pytest.mark.parametrize("name", BUILTIN_PROFILES)
def test_shipped_profile_as_json_equals_toml(tmp_path: Path, name: str) -> None:
    toml_path = builtin_profile_path(name)
    data = _toml_data(name)
    data["dbc_path"] = str((toml_path.parent / data["dbc_path"]).resolve())
    from_json = load_profile(_write_json(tmp_path / f"{name}.json", data))
    assert from_json == load_profile(toml_path)


@pytest.mark.parametrize("name", BUILTIN_PROFILES)
def test_relative_dbc_path_is_relative_to_the_json_file(tmp_path: Path, name: str) -> None:
    toml_path = builtin_profile_path(name)
    data = _toml_data(name)
    shutil.copy(toml_path.parent / data["dbc_path"], tmp_path / data["dbc_path"])
    profile = load_profile(_write_json(tmp_path / f"{name}.json", data))
    assert profile.dbc_path == tmp_path.resolve() / data["dbc_path"]
    reference = load_profile(toml_path)
    assert profile.model_copy(update={"dbc_path": reference.dbc_path}) == reference


def test_suffix_decides_the_format(tmp_path: Path) -> None:
    data = _toml_data("cvis_sim_car")
    data["dbc_path"] = str(builtin_profile_path("cvis_sim_car").parent / data["dbc_path"])
    assert load_profile(_write_json(tmp_path / "CAR.JSON", data)).name == "cvis_sim_car"
    assert find_profile(str(_write_json(tmp_path / "car.json", data))).name == "cvis_sim_car"
    # JSON text in a file not ending in .json is read as TOML
    (tmp_path / "car.toml").write_text(json.dumps(data), encoding="utf-8")
    assert "invalid TOML" in profile_error(tmp_path / "car.toml")


def test_invalid_json_names_line_and_column(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text('{\n  "name": "x",\n  "dbc_path": = "a.dbc"\n}\n', encoding="utf-8")
    msg = profile_error(path)
    assert msg.startswith(f"{path}: invalid JSON at line 3 column 15: ")


def test_duplicate_key_and_non_object_rejected(tmp_path: Path) -> None:
    path = tmp_path / "dup.json"
    path.write_text('{"name": "a", "geometry": {"track_m": 1.5, "track_m": 1.6}}', encoding="utf-8")
    assert profile_error(path) == f"{path}: invalid JSON: duplicate key 'track_m'"
    path.write_text("[1, 2]", encoding="utf-8")
    assert "top level must be an object" in profile_error(path)


def test_json_schema_errors_name_file_and_field(tmp_path: Path) -> None:
    data = _toml_data("cvis_sim_car")
    data["dbc_path"] = str(builtin_profile_path("cvis_sim_car").parent / data["dbc_path"])
    data["signals"]["steering_wheel_angle"]["unit"] = "grad"
    del data["geometry"]["wheelbase_m"]
    path = _write_json(tmp_path / "variant.json", data)
    msg = profile_error(path)
    assert msg.startswith(f"{path}: ")
    assert "signals.steering_wheel_angle.unit: 'grad' is not one of ['deg', 'rad']" in msg
    assert "geometry.wheelbase_m: Field required" in msg


def test_json_dbc_check_and_missing_dbc(tmp_path: Path) -> None:
    data = _toml_data("cvis_sim_car")
    path = _write_json(tmp_path / "p.json", data)  # relative dbc_path now points into tmp_path
    assert f"dbc_path: no such file {tmp_path.resolve() / 'cvis_sim_car.dbc'}" in profile_error(path)
    data["dbc_path"] = str(builtin_profile_path("cvis_sim_car").parent / "cvis_sim_car.dbc")
    data["signals"]["yaw_rate"]["signals"] = ["YAW_RATE_X"]
    assert "signals.yaw_rate.signals: message YAW_RATE has no signal 'YAW_RATE_X'" in profile_error(
        _write_json(path, data))
