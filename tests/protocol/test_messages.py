"""The models built in Python: frozen, no unknown fields, cross-field rules, the ID rule, flag normalisation."""

from __future__ import annotations

import re

import pytest
from pydantic import ValidationError

from protocol import (
    SCHEMA_VERSION,
    CalibrationMessage,
    DetectionZone,
    DownstreamPoint,
    Heartbeat,
    LoopActuation,
    LoopFault,
    PositionReport,
    PositionStatus,
    ProtocolError,
    Role,
    check_id,
    is_id,
)

ENV = {"sender_id": "rsu-A", "seq": 0, "sent_at_ns": 1_000}


def actuation(**changes: object) -> LoopActuation:
    return LoopActuation(**{**ENV, "rsu_id": "rsu-A", "loop_id": "L1", "on_time_ns": 5_000_000_000, **changes})


def test_defaults_and_envelope() -> None:
    msg = actuation()
    assert msg.schema_version == SCHEMA_VERSION == 1
    assert msg.type == "loop_actuation"
    assert msg.auth is None
    assert msg.off_time_ns is None and msg.occupancy_s is None and msg.faults == ()


def test_models_are_frozen_and_hashable() -> None:
    msg = actuation()
    with pytest.raises(ValidationError, match="frozen"):
        msg.loop_id = "L2"  # type: ignore[misc]
    assert hash(msg) == hash(actuation())


def test_unknown_fields_are_rejected_in_python() -> None:
    """A typo must fail where the message is built (only the decoder ignores unknown fields)."""
    with pytest.raises(ValidationError, match="off_time"):
        actuation(off_time=6)


def test_off_time_before_on_time() -> None:
    with pytest.raises(ValidationError, match=r"off_time_ns must be >= on_time_ns \(5000000000\), got 4"):
        actuation(off_time_ns=4)


def test_occupancy_must_agree_with_on_and_off_times() -> None:
    assert actuation(off_time_ns=5_250_000_000, occupancy_s=0.2505).occupancy_s == 0.2505  # within 1 ms
    with pytest.raises(ValidationError, match="occupancy_s must equal"):
        actuation(off_time_ns=5_250_000_000, occupancy_s=0.3)


def test_faults_are_sorted_and_unique_and_accept_new_names() -> None:
    msg = actuation(faults=["stuck_on", LoopFault.CHATTER, "stuck_on", "future_fault"])
    assert msg.faults == ("chatter", "future_fault", "stuck_on")
    with pytest.raises(ValidationError):
        actuation(faults=["Stuck-On"])


def calibration(**changes: object) -> CalibrationMessage:
    fields: dict[str, object] = {
        **ENV,
        "rsu_id": "rsu-A",
        "actuate_time_ns": 10,
        "section_id": "E1",
        "loop_id": "L1",
        "lane_id": "E1_0",
        "zone": DetectionZone(start_s_m=40.0, length_m=2.0),
    }
    return CalibrationMessage(**{**fields, **changes})


def test_calibration_carries_the_paper_content_and_the_zone() -> None:
    msg = calibration(
        downstream=[
            DownstreamPoint(loop_id="L7", section_id="E2", lane_id="E2_0", distance_m=276.6),
            {"loop_id": "L8", "section_id": "E3", "lane_id": "E3_1", "distance_m": 301.0},
        ]
    )
    assert msg.downstream[1] == DownstreamPoint(loop_id="L8", section_id="E3", lane_id="E3_1", distance_m=301.0)
    assert isinstance(msg.downstream, tuple)
    assert msg.zone.end_s_m == 42.0


def test_calibration_downstream_loops_are_unique() -> None:
    point = DownstreamPoint(loop_id="L7", section_id="E2", lane_id="E2_0", distance_m=276.6)
    with pytest.raises(ValidationError, match="'L7' is listed twice"):
        calibration(downstream=[point, point])


def position(**changes: object) -> PositionReport:
    return PositionReport(**{**ENV, "vehicle_id": "veh-1", "t_ns": 7, "status": "tracking", **changes})


def test_position_unavailable_is_none() -> None:
    msg = position(status=PositionStatus.ACQUIRING)
    assert msg.section_id is None and msg.s_m is None and msg.x_m is None and msg.provenance is None
    assert msg.status is PositionStatus.ACQUIRING


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"lane_id": "E1_0"}, "lane_id needs section_id"),
        ({"s_m": 3.0}, "s_m needs section_id"),
        ({"section_id": "E1", "lateral_offset_m": 0.2}, "lateral_offset_m is from the lane centre"),
        ({"x_m": 1.0}, "y_m must be given with x_m"),
        ({"lon_deg": 1.0}, "lat_deg must be given with lon_deg"),
        ({"lane_confidence": 2.0}, "less than or equal to 1"),
        ({"speed_mps": float("nan")}, "finite number"),
        ({"section_id": "~"}, "'~' is reserved"),  # the off-map key chunk: its key would read as no section
    ],
)
def test_position_cross_field_rules(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        position(**changes)


def test_heartbeat_daemon_id_is_the_sender() -> None:
    hb = Heartbeat(**ENV, role=Role.RSU, uptime_s=12.5, counters={"calibrations_sent": 3}, flags=["b", "a"])
    assert hb.daemon_id == "rsu-A"
    assert hb.role == "rsu"
    assert hb.flags == ("a", "b")


@pytest.mark.parametrize(
    ("value", "why"),
    [
        ("", "is empty"),
        ("a" * 65, "65 characters long"),
        ("a/b", "contains '/'"),
        ("a*", "contains '*'"),
        ("$x", "contains '$'"),
        ("x#", "contains '#'"),
        ("x?", "contains '?'"),
        ("a b", "whitespace"),
        ("a\tb", "whitespace"),
        ("a\x00b", "control character"),
        ("@veh", "starts with '@'"),
    ],
)
def test_bad_ids(value: str, why: str) -> None:
    assert not is_id(value)
    with pytest.raises(ProtocolError, match=re.escape(why)) as info:
        check_id(value, "PositionReport", "vehicle_id")
    assert str(info.value).startswith("PositionReport.vehicle_id: ")
    with pytest.raises(ValidationError):
        position(vehicle_id=value)


@pytest.mark.parametrize("value", ["E1", "E1_0", "-E2_1", ":J1_0_0", "a@b", "é~.+=", "x" * 64])
def test_good_ids(value: str) -> None:
    assert is_id(value)
    assert check_id(value, "x", "y") == value
    assert position(vehicle_id=value).vehicle_id == value


def test_check_id_rejects_non_strings() -> None:
    with pytest.raises(ProtocolError, match="must be a string, got int"):
        check_id(5, "calibration key", "loop_id")
