"""Wire round trips and rejections: random valid messages round-trip exactly; anything else is a ProtocolError."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import (
    MAX_PAYLOAD_BYTES,
    Auth,
    CalibrationMessage,
    DetectionZone,
    DownstreamPoint,
    Envelope,
    Heartbeat,
    LoopActuation,
    PositionReport,
    PositionStatus,
    ProtocolError,
    canonical_bytes,
    canonical_payload_bytes,
    decode_calibration,
    decode_heartbeat,
    decode_loop_actuation,
    decode_message,
    decode_position_report,
    encode,
)
from tests.protocol import mutations as mut
from tests.protocol.strategies import (
    auths,
    calibrations,
    heartbeats,
    loop_actuations,
    messages,
    position_reports,
)

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

DECODERS: dict[type[Envelope], Callable[[bytes], Envelope]] = {
    LoopActuation: decode_loop_actuation,
    CalibrationMessage: decode_calibration,
    PositionReport: decode_position_report,
    Heartbeat: decode_heartbeat,
}
ALL_DECODERS = [*DECODERS.values(), decode_message]


def decoder_of(msg: Envelope) -> Callable[[bytes], Envelope]:
    return DECODERS[type(msg)]


def calibration_example(**changes: Any) -> CalibrationMessage:
    fields: dict[str, Any] = {
        "sender_id": "rsu-A",
        "seq": 41,
        "sent_at_ns": 1_700_000_000_010_000_000,
        "rsu_id": "rsu-A",
        "actuate_time_ns": 1_700_000_000_000_000_000,
        "section_id": "E1",
        "loop_id": "L1",
        "lane_id": "E1_0",
        "zone": DetectionZone(start_s_m=5.0, length_m=2.0),
        "downstream": [DownstreamPoint(loop_id="L7", section_id="E2", lane_id="E2_0", distance_m=276.6)],
    }
    fields.update(changes)
    return CalibrationMessage(**fields)


# --- round trips -------------------------------------------------------------------------------------------------


@FAST
@given(loop_actuations())
def test_loop_actuation_round_trip(msg: LoopActuation) -> None:
    assert decode_loop_actuation(encode(msg)) == msg


@FAST
@given(calibrations())
def test_calibration_round_trip(msg: CalibrationMessage) -> None:
    assert decode_calibration(encode(msg)) == msg


@FAST
@given(position_reports())
def test_position_report_round_trip(msg: PositionReport) -> None:
    decoded = decode_position_report(encode(msg))
    assert decoded == msg
    assert isinstance(decoded.status, PositionStatus)


@FAST
@given(heartbeats())
def test_heartbeat_round_trip(msg: Heartbeat) -> None:
    assert decode_heartbeat(encode(msg)) == msg


@FAST
@given(messages)
def test_decode_message_picks_the_class_by_type(msg: Envelope) -> None:
    decoded = decode_message(encode(msg))
    assert type(decoded) is type(msg)
    assert decoded == msg


@FAST
@given(messages)
def test_encode_is_the_models_json(msg: Envelope) -> None:
    """encode takes the serializer's UTF-8 bytes directly: the same as model_dump_json, encoded."""
    assert encode(msg) == msg.model_dump_json().encode("utf-8")


def test_wire_bytes_are_stable() -> None:
    """The exact wire form of a calibration (a change here breaks deployed receivers: bump the schema)."""
    assert encode(calibration_example()) == (
        b'{"schema_version":1,"type":"calibration","sender_id":"rsu-A","seq":41,"sent_at_ns":1700000000010000000,'
        b'"auth":null,"rsu_id":"rsu-A","actuate_time_ns":1700000000000000000,"section_id":"E1","loop_id":"L1",'
        b'"lane_id":"E1_0","zone":{"start_s_m":5.0,"length_m":2.0},"downstream":[{"loop_id":"L7",'
        b'"section_id":"E2","lane_id":"E2_0","distance_m":276.6}],"off_time_ns":null,"occupancy_s":null,'
        b'"speed_mps":null,"vehicle_length_m":null}'
    )


# --- forward compatibility ---------------------------------------------------------------------------------------


@FAST
@given(messages, st.data())
def test_unknown_fields_are_ignored_at_every_level(msg: Envelope, data: st.DataObject) -> None:
    tree = json.loads(encode(msg))
    where = data.draw(st.sampled_from([path for path, _ in mut.model_nodes(type(msg), tree)]))
    mut.get(tree, where)["x_future_field"] = data.draw(st.one_of(st.integers(), st.text(), st.none()))
    assert decoder_of(msg)(json.dumps(tree).encode()) == msg


def test_newer_schema_version_is_rejected_first() -> None:
    tree = json.loads(encode(calibration_example()))
    tree["schema_version"] = 2
    tree["lane_id"] = 3  # a newer schema may change other fields too: the version is what is reported
    with pytest.raises(ProtocolError) as info:
        decode_calibration(json.dumps(tree).encode())
    assert info.value.field == "schema_version"
    assert "newer than the supported 1" in info.value.reason
    assert str(info.value).startswith("CalibrationMessage.schema_version: schema version 2 is newer")
    assert len(info.value.problems) == 2


def test_signed_messages_decode_and_canonical_bytes_leave_auth_out() -> None:
    signed = calibration_example(auth=Auth(key_id="k1", alg="ed25519", signature="c2lnbmF0dXJl"))
    unsigned = calibration_example()
    assert decode_calibration(encode(signed)) == signed
    assert canonical_bytes(signed) == canonical_bytes(unsigned)
    assert b"auth" not in canonical_bytes(signed)
    assert canonical_payload_bytes(encode(signed)) == canonical_bytes(signed)


def test_canonical_bytes_are_sorted_and_compact() -> None:
    msg = LoopActuation(
        sender_id="d1", seq=0, sent_at_ns=2, rsu_id="r", loop_id="L", on_time_ns=1, faults=["chatter", "stuck_on"]
    )
    assert canonical_bytes(msg) == (
        b'{"faults":["chatter","stuck_on"],"loop_id":"L","occupancy_s":null,"off_time_ns":null,"on_time_ns":1,'
        b'"rsu_id":"r","schema_version":1,"sender_id":"d1","sent_at_ns":2,"seq":0,"speed_mps":null,'
        b'"type":"loop_actuation","vehicle_length_m":null}'
    )


@FAST
@given(messages, auths)
def test_canonical_bytes_of_payload_match_the_model(msg: Envelope, auth: Auth) -> None:
    signed = msg.model_copy(update={"auth": auth})
    assert canonical_payload_bytes(encode(signed)) == canonical_bytes(msg)
    tree = json.loads(encode(signed))
    tree["x_future_field"] = 1  # a receiver that does not know a field still verifies over it
    assert canonical_payload_bytes(json.dumps(tree).encode()) != canonical_bytes(msg)


@pytest.mark.parametrize("payload", [b"\xff", b"[1]", b"{", b'{"a": NaN}'])
def test_canonical_payload_bytes_rejects_non_objects(payload: bytes) -> None:
    with pytest.raises(ProtocolError):
        canonical_payload_bytes(payload)


def test_canonical_payload_bytes_rejects_an_integer_too_long_to_convert() -> None:
    """Python's json refuses integers of more than 4300 digits with a plain ValueError: still a ProtocolError."""
    payload = b'{"a":' + b"1" * 5000 + b"}"
    with pytest.raises(ProtocolError, match=r"^payload: not valid JSON: .*4300 digits"):
        canonical_payload_bytes(payload)
    for decode in ALL_DECODERS:  # the decoders (pydantic's parser) agree
        with pytest.raises(ProtocolError, match="not valid JSON"):
            decode(payload)


# --- rejections: every failure is a ProtocolError naming the field -----------------------------------------------


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_are_rejected(data: bytes) -> None:
    for decode in ALL_DECODERS:
        with pytest.raises(ProtocolError):
            decode(data)


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=10),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)


@settings(max_examples=80, deadline=None)
@given(_json_values)
def test_random_json_is_rejected(value: object) -> None:
    data = json.dumps(value).encode()
    for decode in ALL_DECODERS:
        with pytest.raises(ProtocolError):
            decode(data)


@FAST
@given(messages, st.data())
def test_deleting_a_required_field_is_rejected_naming_it(msg: Envelope, data: st.DataObject) -> None:
    tree = json.loads(encode(msg))
    path = data.draw(st.sampled_from(mut.required_paths(type(msg), tree)))
    mut.delete_at(tree, path)
    with pytest.raises(ProtocolError) as info:
        decoder_of(msg)(json.dumps(tree).encode())
    assert info.value.subject == type(msg).__name__
    assert info.value.field == mut.dotted(path)
    assert info.value.reason == "field required"


@settings(max_examples=60, deadline=None)
@given(messages, st.data())
def test_changing_a_type_is_rejected_naming_the_field(msg: Envelope, data: st.DataObject) -> None:
    tree = json.loads(encode(msg))
    path, node = data.draw(st.sampled_from(mut.nodes(tree)))
    mut.set_at(tree, path, mut.wrong_kind(node))
    with pytest.raises(ProtocolError) as info:
        decoder_of(msg)(json.dumps(tree).encode())
    assert info.value.field == mut.dotted(path)
    assert str(info.value).startswith(f"{type(msg).__name__}.{mut.dotted(path)}: ")


@FAST
@given(messages, st.data())
def test_truncated_payloads_are_rejected(msg: Envelope, data: st.DataObject) -> None:
    payload = encode(msg)
    cut = data.draw(st.integers(0, len(payload) - 1))
    for decode in (decoder_of(msg), decode_message):
        with pytest.raises(ProtocolError) as info:
            decode(payload[:cut])
        assert info.value.field == ""


@FAST
@given(messages, st.data())
def test_invalid_utf8_is_rejected(msg: Envelope, data: st.DataObject) -> None:
    payload = bytearray(encode(msg))
    at = data.draw(st.integers(0, len(payload) - 1))
    payload[at] = 0xFF
    with pytest.raises(ProtocolError, match="not valid UTF-8 at byte") as info:
        decoder_of(msg)(bytes(payload))
    assert info.value.field == ""


@FAST
@given(messages)
def test_the_wrong_message_type_is_rejected(msg: Envelope) -> None:
    payload = encode(msg)
    for cls, decode in DECODERS.items():
        if cls is type(msg):
            continue
        with pytest.raises(ProtocolError) as info:
            decode(payload)
        assert info.value.subject == cls.__name__
        assert info.value.field == "type"


def test_unknown_message_type_in_decode_message() -> None:
    tree = json.loads(encode(calibration_example()))
    tree["type"] = "teleport"
    with pytest.raises(ProtocolError, match="unknown message type 'teleport'") as info:
        decode_message(json.dumps(tree).encode())
    assert info.value.field == "type"
    del tree["type"]
    with pytest.raises(ProtocolError, match="field required"):
        decode_message(json.dumps(tree).encode())


def test_oversized_payload_is_rejected_before_parsing() -> None:
    with pytest.raises(ProtocolError, match=f"more than the {MAX_PAYLOAD_BYTES} allowed"):
        decode_calibration(b" " * (MAX_PAYLOAD_BYTES + 1))


def test_deeply_nested_json_is_a_protocol_error() -> None:
    with pytest.raises(ProtocolError, match="not valid JSON"):
        decode_heartbeat(b"[" * 10_000)


# (message, {path: bad value}, field named): out-of-range values and broken cross-field rules.
_CAL = json.loads(encode(calibration_example()))
_ACT = json.loads(
    encode(LoopActuation(sender_id="d", seq=1, sent_at_ns=5, rsu_id="r", loop_id="L", on_time_ns=1_000_000_000))
)
_POS = json.loads(
    encode(
        PositionReport(
            sender_id="obu1", seq=3, sent_at_ns=9, vehicle_id="veh1", t_ns=8, status="tracking",
            section_id="E1", lane_id="E1_1", s_m=10.0, lateral_offset_m=0.1, x_m=1.0, y_m=2.0,
        )
    )
)  # fmt: skip
_HB = json.loads(encode(Heartbeat(sender_id="rsu-A", seq=0, sent_at_ns=1, role="rsu", uptime_s=3.5)))

OUT_OF_RANGE: list[tuple[dict[str, Any], dict[str, Any], str]] = [
    (_CAL, {"seq": -1}, "seq"),
    (_CAL, {"seq": 2**63}, "seq"),
    (_CAL, {"sent_at_ns": -5}, "sent_at_ns"),
    (_CAL, {"schema_version": 0}, "schema_version"),
    (_CAL, {"lane_id": "E1/0"}, "lane_id"),
    (_CAL, {"loop_id": ""}, "loop_id"),
    (_CAL, {"section_id": "x" * 65}, "section_id"),
    (_CAL, {"rsu_id": "@rsu"}, "rsu_id"),
    (_CAL, {"sender_id": "a b"}, "sender_id"),
    (_CAL, {"zone": {"start_s_m": -1.0, "length_m": 2.0}}, "zone.start_s_m"),
    (_CAL, {"zone": {"start_s_m": 1.0, "length_m": 0.0}}, "zone.length_m"),
    (_CAL, {"downstream": [{"loop_id": "L", "section_id": "S", "lane_id": "S_0", "distance_m": 0}]},
     "downstream.0.distance_m"),
    (_CAL, {"downstream": [_CAL["downstream"][0], _CAL["downstream"][0]]}, "downstream.1.loop_id"),
    (_CAL, {"off_time_ns": 1}, "off_time_ns"),
    (_CAL, {"off_time_ns": _CAL["actuate_time_ns"] + 10**8, "occupancy_s": 0.2}, "occupancy_s"),
    (_CAL, {"speed_mps": -0.5}, "speed_mps"),
    (_CAL, {"auth": {"key_id": "k", "alg": "ed25519", "signature": "not base64!"}}, "auth.signature"),
    (_ACT, {"on_time_ns": -1}, "on_time_ns"),
    (_ACT, {"off_time_ns": 999_999_999}, "off_time_ns"),
    (_ACT, {"occupancy_s": -1.0}, "occupancy_s"),
    (_ACT, {"vehicle_length_m": 0.0}, "vehicle_length_m"),
    (_ACT, {"faults": ["Stuck On"]}, "faults.0"),
    (_POS, {"lane_confidence": 1.01}, "lane_confidence"),
    (_POS, {"status": "teleported"}, "status"),
    (_POS, {"heading_rad": 3.2}, "heading_rad"),
    (_POS, {"lat_deg": 91.0, "lon_deg": 0.0}, "lat_deg"),
    (_POS, {"lat_deg": 45.0}, "lon_deg"),
    (_POS, {"y_m": None}, "y_m"),
    (_POS, {"sigma_along_m": -0.1}, "sigma_along_m"),
    (_POS, {"s_m": -0.1}, "s_m"),
    (_POS, {"section_id": None}, "lane_id"),
    (_POS, {"lane_id": None}, "lateral_offset_m"),
    (_POS, {"error_ellipse": {"semi_major_m": 1.0, "semi_minor_m": 2.0, "orientation_rad": 0.0}},
     "error_ellipse.semi_minor_m"),
    (_POS, {"error_ellipse": {"semi_major_m": 2.0, "semi_minor_m": 1.0, "orientation_rad": 3.15}},
     "error_ellipse.orientation_rad"),
    (_POS, {"provenance": {"rsu_id": "r", "loop_id": "L", "actuate_time_ns": 1, "distance_since_m": -1.0,
                           "time_since_s": 0.0}}, "provenance.distance_since_m"),
    (_HB, {"uptime_s": -1.0}, "uptime_s"),
    (_HB, {"counters": {"sent": -1}}, "counters.sent"),
    (_HB, {"counters": {"Bad Name": 1}}, "counters.Bad Name.[key]"),
    (_HB, {"role": "r*"}, "role"),
]  # fmt: skip


@pytest.mark.parametrize(("base", "changes", "field"), OUT_OF_RANGE, ids=[f for _, _, f in OUT_OF_RANGE])
def test_out_of_range_values_are_rejected_naming_the_field(
    base: dict[str, Any], changes: dict[str, Any], field: str
) -> None:
    tree = {**base, **changes}
    by_type: dict[str, type[Envelope]] = {
        "calibration": CalibrationMessage, "loop_actuation": LoopActuation, "position": PositionReport,
    }  # fmt: skip
    cls = by_type.get(tree["type"], Heartbeat)
    with pytest.raises(ProtocolError) as info:
        DECODERS[cls](json.dumps(tree).encode())
    assert info.value.field == field
    assert str(info.value).startswith(f"{cls.__name__}.{field}: ")
    assert base is not tree and DECODERS[cls](json.dumps(base).encode())  # the unchanged base is valid


def test_bad_id_reason_says_what_is_wrong() -> None:
    tree = {**_CAL, "lane_id": "E1/0"}
    with pytest.raises(ProtocolError) as info:
        decode_calibration(json.dumps(tree).encode())
    assert str(info.value).startswith("CalibrationMessage.lane_id: not an ID: 'E1/0' contains '/'")


@pytest.mark.parametrize(
    ("field", "value"), [("seq", "41"), ("seq", 41.0), ("seq", True), ("speed_mps", "3.5"), ("lane_id", 7)]
)
def test_decoding_is_strict(field: str, value: object) -> None:
    with pytest.raises(ProtocolError) as info:
        decode_calibration(json.dumps({**_CAL, field: value}).encode())
    assert info.value.field == field


def test_integers_are_accepted_for_floats() -> None:
    msg = decode_calibration(json.dumps({**_CAL, "speed_mps": 12}).encode())
    assert msg.speed_mps == 12.0
