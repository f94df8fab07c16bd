"""The JSON format: save/load round trip, human-readable layout, errors naming the file and the field path."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from road_db.errors import RoadDbError
from road_db.formats.json import dumps_road_db, field_path, load_road_db, parse_road_db, save_road_db
from road_db.models import RoadDatabase


def test_save_load_round_trip(corridor_db: RoadDatabase, tmp_path: Path) -> None:
    out = tmp_path / "copy.json"
    save_road_db(corridor_db, out)
    again = load_road_db(out)
    assert again == corridor_db
    assert dumps_road_db(again) == out.read_text(encoding="utf-8")


def test_saved_text_is_human_readable(corridor_db: RoadDatabase) -> None:
    text = dumps_road_db(corridor_db)
    lines = text.splitlines()
    assert lines[1] == '  "schema_version": 1,'
    assert max(len(line) for line in lines) <= 120
    assert '      "centreline": [[20.0, 0.0], [296.6, 0.0]],' in lines  # short point lists stay on one line
    assert "        [516.6, 0.0]," in lines  # long ones: one point per line
    assert any(line.strip().startswith('{"id": "e_link_0", "index": 0, "width_m": 3.5') for line in lines)
    assert '      "kind": "signalised",' in lines  # kept although it is the default
    assert '"turn": "left"' in text and '"turn": "straight"' not in text  # other defaults left out
    assert json.loads(text) == json.loads(Path(_bundled()).read_text(encoding="utf-8"))


def _bundled() -> str:
    from road_db import default_db_path

    return str(default_db_path())


def _broken(corridor_db: RoadDatabase, change: Any) -> str:
    data = corridor_db.model_dump(mode="json")
    change(data)
    return json.dumps(data)


def test_schema_error_names_file_and_field_path(corridor_db: RoadDatabase, tmp_path: Path) -> None:
    path = tmp_path / "corridor.json"
    path.write_text(_broken(corridor_db, lambda d: d["sections"][2]["lanes"][0].update(width_m=0)), encoding="utf-8")
    with pytest.raises(RoadDbError) as err:
        load_road_db(path)
    assert str(err.value) == f"{path}: sections[2].lanes[0].width_m: Input should be greater than 0"
    assert err.value.field_paths == ("sections[2].lanes[0].width_m",)
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("where", ["centre_offset", "rsu_position", "signal_offset", "connection_path"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_value_that_is_not_finite_is_refused_where_it_is(corridor_db: RoadDatabase, tmp_path: Path, where: str,
                                                           bad: float) -> None:
    """NaN passes every bound check (each comparison is false): refused by the schema, not found later by a crash."""
    def spoil(d: dict[str, Any]) -> None:
        if where == "centre_offset":
            d["sections"][0]["lanes"][0]["centre_offset_m"] = bad
        elif where == "rsu_position":
            d["rsus"][0]["position"] = [bad, 0.0]
        elif where == "signal_offset":
            next(i for i in d["intersections"] if i.get("signal_plan"))["signal_plan"]["offset_s"] = bad
        else:
            next(c for i in d["intersections"] for c in i["connections"] if c.get("path"))["path"][0] = [bad, 0.0]

    path = tmp_path / "db.json"
    path.write_text(_broken(corridor_db, spoil), encoding="utf-8")
    with pytest.raises(RoadDbError, match="Input should be a finite number"):
        load_road_db(path)


def test_every_schema_error_is_listed(corridor_db: RoadDatabase) -> None:
    def change(d: dict[str, Any]) -> None:
        d["loops"][3]["s_m"] = -1.0
        d["rsus"][1]["bogus"] = True
        del d["sections"][0]["lanes"][1]["id"]

    with pytest.raises(RoadDbError) as err:
        parse_road_db(_broken(corridor_db, change), source="x.json")
    lines = str(err.value).splitlines()
    assert lines == [
        "x.json: sections[0].lanes[1].id: Field required",
        "x.json: loops[3].s_m: Input should be greater than or equal to 0",
        "x.json: rsus[1].bogus: Extra inputs are not permitted",
    ]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"sections": [', "x.json: invalid JSON at line 1 column 15: Expecting value"),
        ("[1, 2]", "x.json: the top level must be a JSON object, got list"),
        ("{}", "x.json: sections: Field required"),
        ('{"sections": [{"id": "a/b", "centreline": [[0, 0], [1, 0]], "lanes": []}]}',
         "x.json: sections[0].id: String should match pattern"),
        ('{"schema_version": 9, "sections": []}', "x.json: schema_version: Input should be less than or equal to 1"),
    ],
)
def test_parse_errors(text: str, message: str) -> None:
    with pytest.raises(RoadDbError) as err:
        parse_road_db(text, source="x.json")
    assert str(err.value).startswith(message)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(RoadDbError, match=r"missing\.json: cannot read: No such file"):
        load_road_db(tmp_path / "missing.json")
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(RoadDbError, match=r"binary\.json: not UTF-8"):
        load_road_db(binary)


def test_field_path() -> None:
    assert field_path(("sections", 2, "lanes", 0, "width_m")) == "sections[2].lanes[0].width_m"
    assert field_path(("intersections", 0, "signal_plan", "green_windows_s", "main", "[key]")) == (
        'intersections[0].signal_plan.green_windows_s.main["[key]"]')
    assert field_path(()) == "(top level)"
