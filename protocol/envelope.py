"""The envelope every message carries, the reserved ``auth`` block and the canonical bytes a signature covers.

Wire format
-----------
A message is one JSON object, UTF-8 (:func:`protocol.codec.encode`). Every message has the envelope fields

* ``schema_version`` -- the protocol schema version, :data:`SCHEMA_VERSION` (1) today;
* ``type`` -- the message type discriminator (``"loop_actuation"``, ``"calibration"``, ``"position"``,
  ``"heartbeat"``);
* ``sender_id`` -- the ID of the process that sent it (an RSU, an OBU, a daemon);
* ``seq`` -- per sender, increases by one per message sent (any message type); a receiver can spot loss (a gap),
  duplicates and reordering by ``(sender_id, seq)``. Where it starts is the sender's choice: our daemons start at
  their start time in microseconds, so a restarted sender's numbers still increase;
* ``sent_at_ns`` -- when the message was made, UTC nanoseconds since the Unix epoch (the sender's clock); for a
  position report that is its ``t_ns`` (the OBU makes and sends it on that grid time, at most one step later);
* ``auth`` -- optional, reserved for message signing (:class:`Auth`); ``null`` when unsigned.

Timestamps are integers in nanoseconds since the Unix epoch, UTC; every other quantity is SI, its unit in its name.
Optional fields are ``null`` when the value is explicitly unavailable (J2735 / CAM "unavailable").

Compatibility rule (forward and backward)
-----------------------------------------
* **Unknown fields are ignored** on decoding, at every level: a newer sender can add optional fields without
  breaking older receivers. Senders never emit unknown fields (the models forbid extra fields when built in Python).
* A field added later is always optional (``null`` / absent = unavailable), so newer receivers accept older senders.
* ``schema_version`` greater than :data:`SCHEMA_VERSION` is **rejected** (a newer schema may change a field's
  meaning); a change that old receivers can safely ignore does not bump it. ``type`` and ``schema_version`` must be
  present on the wire.
* ``auth`` is optional, so old receivers accept signed messages and ignore the signature; the signature covers
  :func:`canonical_bytes`, which leaves out ``auth`` itself.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Annotated, Any, ClassVar, Final

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, field_validator

from protocol.ids import Id

SCHEMA_VERSION: Final = 1
"""The schema version this code writes and the newest it reads."""

INT64_MAX: Final = 2**63 - 1
"""Upper bound of every integer on the wire (fits a signed 64-bit integer in any language)."""

TimeNs = Annotated[int, Field(ge=0, le=INT64_MAX, description="UTC nanoseconds since the Unix epoch")]
"""A point in time: integer nanoseconds since the Unix epoch, UTC."""


class WireModel(BaseModel):
    """Frozen, no extra fields when built in Python (typos fail), no NaN or infinity."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Auth(WireModel):
    """Reserved for message signing (a later issue): who signed, with what, and the signature.

    ``signature`` is standard base64 (RFC 4648, with padding) of the signature over :func:`canonical_bytes`.
    """

    key_id: Id
    alg: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,31}$")] = Field(
        description="signature algorithm, e.g. 'ed25519'"
    )
    signature: Annotated[str, StringConstraints(min_length=4, max_length=1024)]

    @field_validator("signature")
    @classmethod
    def _base64(cls, value: str) -> str:
        try:
            base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ValueError(f"signature is not standard base64: {exc}") from None
        return value


class Envelope(WireModel):
    """The fields every message starts with (see the module docstring). Subclasses fix ``type`` to a literal."""

    schema_version: int = Field(default=SCHEMA_VERSION, ge=1)
    type: str
    sender_id: Id
    seq: int = Field(ge=0, le=INT64_MAX, description="per-sender message counter, +1 per message")
    sent_at_ns: TimeNs
    auth: Auth | None = None

    #: Fields that must be present in a payload even though they have defaults in Python (checked by the codec).
    WIRE_REQUIRED: ClassVar[tuple[str, ...]] = ("schema_version", "type")

    @field_validator("schema_version")
    @classmethod
    def _supported_version(cls, value: int) -> int:
        if value > SCHEMA_VERSION:
            raise ValueError(f"schema version {value} is newer than the supported {SCHEMA_VERSION}")
        return value


def canonical_bytes(msg: Envelope) -> bytes:
    """The bytes a signature covers: the message's JSON without ``auth``, keys sorted, compact, UTF-8.

    Equal to :func:`protocol.codec.canonical_payload_bytes` of the encoded message, which a receiver should use
    instead (it keeps fields the receiver does not know, which the sender signed too).
    """
    return canonical_json(msg.model_dump(mode="json", exclude={"auth"}))


def canonical_json(obj: dict[str, Any]) -> bytes:
    """Sorted keys, ``,`` and ``:`` separators, no ASCII escaping, UTF-8: the canonical form of a JSON object."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
