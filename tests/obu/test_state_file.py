"""The learned-parameter file: round trip, atomic writes, bad files -> defaults with a reason, bounded write rate."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from obu.reckoning.types import LearnedParams
from obu.state_file import FORMAT, VERSION, StateKeeper, load_state, save_state

PARAMS = LearnedParams(speed_scale=1.0123, steering_offset_rad=0.0061, understeer_gradient_s2pm=0.0021,
                       yaw_rate_bias_rps=-0.0022, sigma_speed_scale=0.0011, sigma_steering_offset_rad=0.0003,
                       sigma_understeer_gradient_s2pm=0.0009, sigma_yaw_rate_bias_rps=0.0001)
WHO = {"vehicle_id": "car0", "profile": "cvis_sim_car"}


def test_round_trip_keeps_every_value_exactly(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, PARAMS, saved_at_ns=1_700_000_000_123_456_789, **WHO)
    found = load_state(path, **WHO)
    assert found.problem is None
    assert found.params == PARAMS
    assert found.saved_at_ns == 1_700_000_000_123_456_789
    doc = json.loads(path.read_text())
    assert doc["format"] == FORMAT and doc["version"] == VERSION and doc["vehicle_id"] == "car0"
    assert doc["learned"]["speed_scale"] == 1.0123
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]  # no temporary file left behind


def test_missing_file_is_no_state_and_no_problem(tmp_path: Path) -> None:
    found = load_state(tmp_path / "none.json", **WHO)
    assert found.params is None and found.problem is None


def _doc(**learned: object) -> dict[str, object]:
    values: dict[str, object] = {f: getattr(PARAMS, f) for f in PARAMS.__dataclass_fields__}
    values.update(learned)
    return {"format": FORMAT, "version": VERSION, **WHO, "saved_at_ns": 1, "learned": values}


@pytest.mark.parametrize(
    ("content", "code", "where"),
    [
        (b"{not json", "corrupt", "not JSON"),
        (b"\xff\xfe", "corrupt", "not UTF-8"),
        (b"[1, 2]", "corrupt", "expected a JSON object"),
        (json.dumps({**_doc(), "format": "other"}).encode(), "corrupt", "format"),
        (json.dumps({**_doc(), "version": 99}).encode(), "corrupt", "version"),
        (json.dumps(_doc(speed_scale=7.0)).encode(), "corrupt", "speed_scale"),
        (json.dumps(_doc(sigma_speed_scale=-1.0)).encode(), "corrupt", "sigma_speed_scale"),
        (json.dumps(_doc(steering_offset_rad="0.1")).encode(), "corrupt", "learned.steering_offset_rad"),
        (json.dumps(_doc(yaw_rate_bias_rps=True)).encode(), "corrupt", "learned.yaw_rate_bias_rps"),
        (json.dumps(_doc(extra=1.0)).encode(), "corrupt", "unknown field"),
        (json.dumps({**_doc(), "learned": {"speed_scale": 1.0}}).encode(), "corrupt", "missing"),
        (json.dumps({**_doc(), "vehicle_id": "car9"}).encode(), "other_vehicle", "car9"),
        (json.dumps({**_doc(), "profile": "toyota_rav4_2017"}).encode(), "other_vehicle", "toyota_rav4_2017"),
    ],
)
def test_bad_files_give_a_reason_never_an_exception(tmp_path: Path, content: bytes, code: str, where: str) -> None:
    path = tmp_path / "state.json"
    path.write_bytes(content)
    found = load_state(path, **WHO)
    assert found.params is None
    assert found.problem is not None
    assert found.problem.code == code
    assert where in found.problem.message and str(path) in found.problem.message


def test_keeper_counts_a_corrupt_file_and_starts_from_defaults(tmp_path: Path, caplog: pytest.LogCaptureFixture
                                                               ) -> None:
    path = tmp_path / "state.json"
    path.write_text("garbage")
    keeper = StateKeeper(path, min_interval_s=10.0, **WHO)
    assert keeper.load() is None
    assert keeper.counters["state_file_corrupt"] == 1 and keeper.counters["state_loaded"] == 0
    assert "starting from the defaults" in caplog.text
    assert keeper.close(LearnedParams(), 0.0, 5)  # the defaults replace the garbage at exit
    assert load_state(path, **WHO).params == LearnedParams()


def test_keeper_writes_changes_at_a_bounded_rate(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "state.json"
    keeper = StateKeeper(path, min_interval_s=10.0, **WHO)
    assert keeper.load() is None and keeper.counters["state_loaded"] == 0
    a = LearnedParams(speed_scale=1.01)
    b = LearnedParams(speed_scale=1.02)
    c = LearnedParams(speed_scale=1.03)
    assert keeper.offer(a, 100.0, 1)  # first change: written at once (the folder is created)
    assert not keeper.offer(a, 200.0, 2)  # unchanged: nothing to do
    assert not keeper.offer(b, 105.0, 3)  # changed, but too soon
    assert load_state(path, **WHO).params == a
    assert keeper.offer(b, 110.0, 4)  # the interval has passed
    assert load_state(path, **WHO).params == b
    assert not keeper.offer(c, 111.0, 5)
    assert keeper.close(c, 111.5, 6)  # exit writes whatever is newer, whatever the rate
    assert not keeper.close(c, 112.0, 7)
    found = load_state(path, **WHO)
    assert found.params == c and found.saved_at_ns == 6
    assert keeper.counters["state_saves"] == 3


def test_keeper_reloads_what_it_wrote(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    first = StateKeeper(path, **WHO)
    first.load()
    first.close(PARAMS, 0.0, 9)
    second = StateKeeper(path, **WHO)
    assert second.load() == PARAMS
    assert second.counters["state_loaded"] == 1
    assert not second.close(PARAMS, 1.0, 10)  # nothing changed: the file is not rewritten
    assert load_state(path, **WHO).saved_at_ns == 9


def test_unwritable_path_is_counted_not_raised(tmp_path: Path) -> None:
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("x")
    keeper = StateKeeper(not_a_folder / "state.json", **WHO)  # its "folder" is a file: no write can succeed
    assert not keeper.close(PARAMS, 0.0, 1)
    assert keeper.counters["state_save_errors"] == 1 and keeper.counters["state_saves"] == 0
    assert not keeper.offer(PARAMS, 100.0, 2)  # still failing, still counted, still no exception
    assert keeper.counters["state_save_errors"] == 2


def test_a_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, PARAMS, saved_at_ns=1, **WHO)
    blocker = tmp_path / "state.json.d"
    blocker.mkdir()
    # a directory where the file should go: os.replace fails, the old file and no temporary stay
    with pytest.raises(OSError):
        save_state(blocker, LearnedParams(), saved_at_ns=2, **WHO)
    assert load_state(path, **WHO).params == PARAMS
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json", "state.json.d"]


# --- values that overflow or are physically impossible; files that are not this vehicle's to replace --------------


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ('"steering_offset_rad": 1' + "0" * 400, "learned.steering_offset_rad: expected a finite number, got an "
         "integer of 401 digits"),  # float() of it: OverflowError
        ('"yaw_rate_bias_rps": 1' + "0" * 5000, "not JSON"),  # beyond Python's 4300-digit int limit: ValueError
        ('"speed_scale": 1e400', "learned.speed_scale: expected a finite number"),  # inf
        ('"sigma_speed_scale": 1e200', "learned.sigma_speed_scale: 1e+200 is outside its physical bound"),
        ('"steering_offset_rad": 3e6', "learned.steering_offset_rad: 3000000.0 is outside"),
        ('"understeer_gradient_s2pm": -0.5', "learned.understeer_gradient_s2pm: -0.5 is outside"),
        ('"yaw_rate_bias_rps": -1e9', "learned.yaw_rate_bias_rps: -1000000000.0 is outside"),
        ('"sigma_steering_offset_rad": 1e100', "learned.sigma_steering_offset_rad: 1e+100 is outside"),
        ('"sigma_understeer_gradient_s2pm": 2.0', "learned.sigma_understeer_gradient_s2pm: 2.0 is outside"),
        ('"sigma_yaw_rate_bias_rps": 1e100', "learned.sigma_yaw_rate_bias_rps: 1e+100 is outside"),
    ],
)
def test_overflowing_or_implausible_values_are_corrupt_never_an_exception(tmp_path: Path, text: str,
                                                                          where: str) -> None:
    name = text.split('"')[1]
    doc = json.dumps(_doc(**{name: 0.0}))
    assert f'"{name}": 0.0' in doc
    path = tmp_path / "state.json"
    path.write_text(doc.replace(f'"{name}": 0.0', text))
    found = load_state(path, **WHO)
    assert found.params is None and found.problem is not None
    assert found.problem.code == "corrupt" and found.problem.replaceable
    assert where in found.problem.message and str(path) in found.problem.message
    assert len(found.problem.message) < 300  # a 5000-digit number is not echoed
    keeper = StateKeeper(path, **WHO)
    assert keeper.load() is None and keeper.counters["state_file_corrupt"] == 1


def test_every_learned_field_has_a_bound_that_the_reckoner_can_start_from() -> None:
    from obu.profile import find_profile
    from obu.state_file import LEARNED_BOUNDS
    from obu.tracker import Tracker
    from road_db import default_db_path
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex

    assert set(LEARNED_BOUNDS) == set(LearnedParams.__dataclass_fields__)
    index = RoadIndex.build(load_road_db(default_db_path()))
    profile = find_profile("cvis_sim_car")
    for name, (lo, hi) in LEARNED_BOUNDS.items():
        default = getattr(LearnedParams(), name)
        assert lo <= default <= hi, name
        for edge in (lo, hi):
            if name == "speed_scale":
                edge = edge * 1.001 if edge == lo else edge * 0.999  # an open interval
            Tracker(index, profile, vehicle_id="car0", params=LearnedParams(**{name: edge}))  # no OverflowError


def test_loaded_values_at_the_bounds_are_used(tmp_path: Path) -> None:
    from obu.state_file import LEARNED_BOUNDS

    edges = {name: (hi if name != "speed_scale" else 1.9) for name, (_lo, hi) in LEARNED_BOUNDS.items()}
    path = tmp_path / "state.json"
    path.write_text(json.dumps(_doc(**edges)))
    found = load_state(path, **WHO)
    assert found.problem is None and found.params == LearnedParams(**edges)


@pytest.mark.parametrize(
    ("case", "code"),
    [
        ("other_vehicle", "other_vehicle"),
        ("other_profile", "other_vehicle"),
        ("other_version", "corrupt"),
        ("other_format", "corrupt"),
        ("unreadable", "unreadable"),
    ],
)
def test_a_file_that_is_not_this_vehicles_is_never_written_over(tmp_path: Path, caplog: pytest.LogCaptureFixture,
                                                                case: str, code: str) -> None:
    path = tmp_path / "state.json"
    contents = {
        "other_vehicle": {**_doc(), "vehicle_id": "car1"},
        "other_profile": {**_doc(), "profile": "toyota_rav4_2017"},
        "other_version": {**_doc(), "version": VERSION + 1},
        "other_format": {"settings": {"colour": "red"}},
    }
    if case == "unreadable":
        path.mkdir()  # reading it fails (IsADirectoryError)
        (path / "keep").write_text("x")
    else:
        path.write_text(json.dumps(contents[case]))
    before = sorted(p.name for p in tmp_path.rglob("*"))
    data = path.read_bytes() if path.is_file() else None
    keeper = StateKeeper(path, min_interval_s=0.0, **WHO)
    assert keeper.load() is None
    assert keeper.counters[f"state_file_{code}"] == 1 and keeper.counters["state_file_kept"] == 1
    assert keeper.kept is not None and keeper.kept.code == code
    assert not keeper.offer(PARAMS, 100.0, 1)
    assert not keeper.close(LearnedParams(speed_scale=1.05), 200.0, 2)
    assert keeper.counters["state_saves"] == 0 and keeper.counters["state_save_errors"] == 0
    if data is not None:
        assert path.read_bytes() == data  # byte for byte
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # no side file, no temporary left
    assert f"state file {path} is kept as it is" in caplog.text
    assert f"learned parameters not saved: the state file {path} is not this vehicle's to replace" in caplog.text


def test_implausible_learned_values_are_not_saved_over_good_ones(tmp_path: Path,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "state.json"
    save_state(path, PARAMS, saved_at_ns=1, **WHO)
    keeper = StateKeeper(path, min_interval_s=0.0, **WHO)
    assert keeper.load() == PARAMS
    diverged = LearnedParams(speed_scale=1.01, steering_offset_rad=0.4, sigma_yaw_rate_bias_rps=3.0)
    assert not keeper.close(diverged, 1.0, 2)
    assert keeper.counters["state_save_errors"] == 1 and keeper.counters["state_saves"] == 0
    assert "learned.steering_offset_rad: 0.4 is outside its physical bound" in caplog.text
    found = load_state(path, **WHO)
    assert found.params == PARAMS and found.saved_at_ns == 1
    assert keeper.close(LearnedParams(speed_scale=1.01), 2.0, 3)  # plausible ones are written as before
