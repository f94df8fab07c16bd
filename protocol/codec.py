"""Bytes on the wire <-> messages: UTF-8 JSON (``model_dump_json``), one decode function per message type.

Every decode function raises :class:`protocol.errors.ProtocolError` -- naming the message type, the field and the
reason -- for any bad payload: not bytes of valid UTF-8, not JSON, not an object, a missing or unknown-typed field,
an out-of-range value, the wrong message ``type``, a ``schema_version`` newer than supported, a payload larger than
:data:`MAX_PAYLOAD_BYTES`. It never raises anything else for a bad payload. Unknown fields are ignored (see
:mod:`protocol.envelope` for the compatibility rule). Decoding is strict: no strings for numbers, no floats for
integers, no numbers for strings.
"""

from __future__ import annotations

import json
from typing import Annotated, Final, TypeVar

from pydantic import Field, TypeAdapter, ValidationError

from protocol.calibration import CalibrationMessage
from protocol.detector import LoopActuation
from protocol.envelope import Envelope, canonical_json
from protocol.errors import ProtocolError
from protocol.position import PositionReport
from protocol.status import Heartbeat
from protocol.validation import from_validation_error

MAX_PAYLOAD_BYTES: Final = 64 * 1024
"""Payloads larger than this are rejected before parsing (the largest real message is a few kB)."""

Message = Annotated[LoopActuation | CalibrationMessage | PositionReport | Heartbeat, Field(discriminator="type")]
"""Any protocol message, told apart by its ``type``."""

MESSAGE_TYPES: Final[dict[str, type[Envelope]]] = {
    "loop_actuation": LoopActuation,
    "calibration": CalibrationMessage,
    "position": PositionReport,
    "heartbeat": Heartbeat,
}
"""The message class of each ``type`` discriminator value."""

_M = TypeVar("_M", bound=Envelope)
_MESSAGE_ADAPTER: TypeAdapter[Message] = TypeAdapter(Message)


def encode(msg: Envelope) -> bytes:
    """The wire bytes of ``msg``: its JSON (``model_dump_json``, ``null`` for unavailable values), UTF-8.

    The model's serializer writes those UTF-8 bytes itself (``model_dump_json`` is them decoded to ``str``)."""
    return msg.__pydantic_serializer__.to_json(msg)


def _text(subject: str, data: bytes | bytearray | memoryview) -> str:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"decode expects bytes, got {type(data).__name__}")
    raw = bytes(data)
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(subject, "", f"payload is {len(raw)} bytes, more than the {MAX_PAYLOAD_BYTES} allowed")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(subject, "", f"payload is not valid UTF-8 at byte {exc.start}: {exc.reason}") from None


def _decode(cls: type[_M], data: bytes | bytearray | memoryview) -> _M:
    subject = cls.__name__
    text = _text(subject, data)
    try:
        msg = cls.model_validate_json(text, strict=True, extra="ignore")
    except ValidationError as exc:
        raise from_validation_error(subject, exc) from None
    _check_wire_required(subject, msg)
    return msg


def _check_wire_required(subject: str, msg: Envelope) -> None:
    for name in msg.WIRE_REQUIRED:
        if name not in msg.model_fields_set:
            raise ProtocolError(subject, name, "field required")


def decode_loop_actuation(data: bytes) -> LoopActuation:
    """Decode a :class:`LoopActuation`; raises :class:`ProtocolError` on any bad payload."""
    return _decode(LoopActuation, data)


def decode_calibration(data: bytes) -> CalibrationMessage:
    """Decode a :class:`CalibrationMessage`; raises :class:`ProtocolError` on any bad payload."""
    return _decode(CalibrationMessage, data)


def decode_position_report(data: bytes) -> PositionReport:
    """Decode a :class:`PositionReport`; raises :class:`ProtocolError` on any bad payload."""
    return _decode(PositionReport, data)


def decode_heartbeat(data: bytes) -> Heartbeat:
    """Decode a :class:`Heartbeat`; raises :class:`ProtocolError` on any bad payload."""
    return _decode(Heartbeat, data)


def decode_message(data: bytes) -> Message:
    """Decode any message, its class chosen by its ``type`` (for tools that watch every key)."""
    text = _text("Message", data)
    try:
        msg = _MESSAGE_ADAPTER.validate_json(text, strict=True, extra="ignore")
    except ValidationError as exc:
        err = from_validation_error("Message", exc)
    else:
        _check_wire_required(type(msg).__name__, msg)
        return msg
    # Errors inside a known type are located under its tag: report them as that message type's.
    head, _, rest = err.field.partition(".")
    cls = MESSAGE_TYPES.get(head)
    if cls is None:
        raise err from None
    problems = [(f.partition(".")[2] if f.partition(".")[0] == head else f, r) for f, r in err.problems]
    raise ProtocolError(cls.__name__, rest, err.reason, problems) from None


def canonical_payload_bytes(data: bytes) -> bytes:
    """The canonical bytes (see :func:`protocol.envelope.canonical_bytes`) of a received payload, computed on the
    JSON object itself so that fields this receiver does not know are covered too; ``auth`` is left out.

    Raises :class:`ProtocolError` if the payload is not a JSON object in UTF-8.
    """
    text = _text("payload", data)
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, or an integer too long to convert
        raise ProtocolError("payload", "", f"not valid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("payload", "", f"not a JSON object (got {type(obj).__name__})")
    obj.pop("auth", None)
    try:
        return canonical_json(obj)
    except ValueError as exc:  # NaN or Infinity, which json.loads accepts
        raise ProtocolError("payload", "", f"not canonical JSON: {exc}") from None
