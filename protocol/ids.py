"""The one ID type shared by every message and key expression, and the short snake-case names of flags.

An ID becomes one chunk of a Zenoh key expression (``cvis/v1/calibration/{section}/{loop}``), so it must not
contain ``/`` (chunk separator), ``*`` (wildcard), ``$`` (sub-chunk wildcard), ``#`` or ``?`` (reserved), must not
start with ``@`` (a verbatim chunk, which wildcards never match), and has no whitespace or control characters.
1 to 64 characters. :mod:`road_db.models` uses this same type for database IDs.
"""

from __future__ import annotations

from typing import Annotated, Final

from pydantic import StringConstraints, TypeAdapter, ValidationError

from protocol.errors import ProtocolError

ID_MAX_LEN: Final = 64
_FORBIDDEN = "/*$#?"
OFF_MAP_SECTION: Final = "~"
"""The section chunk of position keys of a vehicle that is on no section (``section_id`` None): reserved, never a
section's ID (:func:`protocol.keys.position_key_for`; the road database's validation refuses it too)."""

ID_PATTERN: Final = r"^[^/*$#?@\s\x00-\x1f\x7f][^/*$#?\s\x00-\x1f\x7f]*$"

Id = Annotated[str, StringConstraints(min_length=1, max_length=ID_MAX_LEN, pattern=ID_PATTERN)]
"""An ID (section, lane, loop, RSU, vehicle, sender, daemon, role): see the module docstring for the rule."""

FLAG_PATTERN: Final = r"^[a-z][a-z0-9_]{0,63}$"
Flag = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=FLAG_PATTERN)]
"""A named condition (fault, flag): lower snake case, e.g. ``stuck_on``. Unknown names are kept, not rejected."""

MAX_FLAGS: Final = 32
"""At most this many flags (faults) in one message."""


def normalise_flags(values: tuple[str, ...]) -> tuple[str, ...]:
    """Sorted, without duplicates: the one wire form of a set of flag names (so equal sets encode equally)."""
    return tuple(sorted(set(values)))


_ID_ADAPTER: TypeAdapter[str] = TypeAdapter(Id)


def why_not_id(value: str) -> str:
    if not value:
        return "is empty"
    if len(value) > ID_MAX_LEN:
        return f"is {len(value)} characters long, more than {ID_MAX_LEN}"
    if value.startswith("@"):
        return f"{value!r} starts with '@' (a Zenoh verbatim chunk)"
    for ch in value:
        if ch in _FORBIDDEN:
            return f"{value!r} contains {ch!r}"
        if ch.isspace() or ord(ch) < 0x20 or ord(ch) == 0x7F:
            return f"{value!r} contains whitespace or a control character {ch!r}"
    return f"{value!r} does not match {ID_PATTERN}"


def is_id(value: object) -> bool:
    """Whether ``value`` is a valid :data:`Id`."""
    if not isinstance(value, str):
        return False
    try:
        _ID_ADAPTER.validate_python(value, strict=True)
    except ValidationError:
        return False
    return True


def check_id(value: object, subject: str, field: str) -> str:
    """Return ``value`` if it is a valid :data:`Id`, else raise :class:`ProtocolError` naming ``subject.field``."""
    if not isinstance(value, str):
        raise ProtocolError(subject, field, f"an ID must be a string, got {type(value).__name__}")
    if not is_id(value):
        rule = "IDs are 1-64 characters without / * $ # ? whitespace or control characters, not starting with @"
        raise ProtocolError(subject, field, f"not an ID: {why_not_id(value)} ({rule})")
    return value
