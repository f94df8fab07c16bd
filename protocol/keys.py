"""Every Zenoh key expression of the system, versioned ``cvis/v1/...``, built and parsed only here.

* ``cvis/v1/calibration/{section_id}/{loop_id}`` -- :class:`CalibrationMessage`, one per actuation
  (0.5 Hz per loop at saturation flow); selectors per section ``.../{section_id}/*`` and ``cvis/v1/calibration/**``;
* ``cvis/v1/detector/{rsu_id}/{loop_id}`` -- :class:`LoopActuation`, one per actuation; per RSU ``.../{rsu_id}/*``;
* ``cvis/v1/position/{section_id}/{vehicle_id}`` -- :class:`PositionReport`, 10 Hz per vehicle; per section
  ``.../{section_id}/*``, per vehicle ``cvis/v1/position/*/{vehicle_id}``, all ``cvis/v1/position/**``;
* ``cvis/v1/alive/{role}/{daemon_id}`` -- liveliness token of a daemon (no payload), on change;
* ``cvis/v1/status/{role}/{daemon_id}`` -- queryable answering with a :class:`Heartbeat`;
* ``cvis/v1/latest/{vehicle_id}`` -- queryable answering with the vehicle's newest :class:`PositionReport`.

:data:`REGISTRY` holds the same as :class:`KeySpec` values, with each key's :class:`Qos`. Every ID is checked
(:func:`protocol.ids.check_id`); a bad ID or a malformed key raises :class:`protocol.errors.ProtocolError` naming it.
A vehicle not on any section (acquiring, lost) publishes under the reserved section chunk
:data:`protocol.ids.OFF_MAP_SECTION` (``~``).

This module does not import zenoh: :class:`Qos` names zenoh's enums by name; ``cvis.pubsub`` maps them.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Final, NamedTuple

from protocol.calibration import CalibrationMessage
from protocol.detector import LoopActuation
from protocol.envelope import Envelope
from protocol.errors import ProtocolError
from protocol.ids import OFF_MAP_SECTION, check_id
from protocol.position import PositionReport
from protocol.status import Heartbeat

PREFIX: Final = "cvis/v1"
"""The versioned root of every key: a new, incompatible protocol version gets a new prefix."""

PRIORITY_NAMES: Final = (
    "REAL_TIME",
    "INTERACTIVE_HIGH",
    "INTERACTIVE_LOW",
    "DATA_HIGH",
    "DATA",
    "DATA_LOW",
    "BACKGROUND",
)
"""The names of ``zenoh.Priority`` members, highest priority first."""


@dataclass(frozen=True)
class Qos:
    """Quality of service of a publication, zenoh-free: ``reliable`` (``zenoh.Reliability.RELIABLE`` else
    ``BEST_EFFORT``), ``congestion_block`` (``zenoh.CongestionControl.BLOCK`` else ``DROP``), ``priority`` (the name
    of a ``zenoh.Priority`` member, :data:`PRIORITY_NAMES`) and ``express`` (send at once, no batching)."""

    reliable: bool
    congestion_block: bool
    priority: str
    express: bool

    def __post_init__(self) -> None:
        if self.priority not in PRIORITY_NAMES:
            raise ValueError(f"Qos.priority: {self.priority!r} is not one of {', '.join(PRIORITY_NAMES)}")


CALIBRATION_QOS: Final = Qos(reliable=True, congestion_block=True, priority="REAL_TIME", express=True)
"""Calibrations must arrive, and fast: the OBU corrects for the latency (paper 3.3, x = v * t_latency), so they get
zenoh's highest priority, REAL_TIME, are never batched, and block rather than drop under congestion."""

DETECTOR_QOS: Final = Qos(reliable=True, congestion_block=True, priority="INTERACTIVE_HIGH", express=True)
"""Actuations feed calibrations: reliable, blocking, unbatched, just below calibrations."""

POSITION_QOS: Final = Qos(reliable=True, congestion_block=False, priority="DATA_HIGH", express=False)
"""A 10 Hz stream: reliable on the link (a subscriber sees every report the network could carry, and load tests
count what is lost), but dropped rather than blocking the OBU under congestion, where only the newest report
matters; batched."""

QUERY_QOS: Final = Qos(reliable=True, congestion_block=False, priority="DATA", express=False)
"""Queries to the status and latest-position queryables (zenoh sends the replies with the query's QoS)."""


class KeyKind(StrEnum):
    PUBLICATION = "publication"
    LIVELINESS = "liveliness"
    QUERYABLE = "queryable"


@dataclass(frozen=True)
class KeySpec:
    """One key expression family: its ``pattern`` (``{name}`` per ID chunk), what travels on it and how often.

    ``nominal_rate_hz`` is per key instance (one loop, one vehicle); None for event-only keys.
    """

    name: str
    pattern: str
    kind: KeyKind
    message_type: type[Envelope] | None
    nominal_rate_hz: float | None
    rate_note: str
    qos: Qos | None

    @property
    def fields(self) -> tuple[str, ...]:
        """The names of the ID chunks, in order."""
        return tuple(c[1:-1] for c in self.pattern.split("/") if c.startswith("{"))

    @property
    def root(self) -> str:
        """The constant part, e.g. ``cvis/v1/calibration``."""
        return self.pattern.split("/{", 1)[0]

    @property
    def all_selector(self) -> str:
        """Selects every key of this family, e.g. ``cvis/v1/calibration/**``."""
        return f"{self.root}/**"

    def build(self, *ids: str | None) -> str:
        """The key for ``ids`` (one per :attr:`fields`); raises :class:`ProtocolError` naming a bad ID."""
        if len(ids) != len(self.fields):
            raise TypeError(f"{self.name} key needs {len(self.fields)} IDs {self.fields}, got {len(ids)}")
        checked = [check_id(v, f"{self.name} key", f) for v, f in zip(ids, self.fields, strict=True)]
        return "/".join([self.root, *checked])

    def parse(self, key: str) -> tuple[str, ...]:
        """The IDs in ``key``, one per :attr:`fields`; raises :class:`ProtocolError` for a malformed key."""
        subject = f"{self.name} key"
        if not isinstance(key, str):
            raise ProtocolError(subject, "", f"a key must be a string, got {type(key).__name__}")
        prefix = self.root + "/"
        chunks = key[len(prefix) :].split("/") if key.startswith(prefix) else []
        if len(chunks) != len(self.fields):
            raise ProtocolError(subject, "", f"{key!r} is not of the form {self.pattern}")
        for value, field in zip(chunks, self.fields, strict=True):
            try:
                check_id(value, subject, field)
            except ProtocolError as exc:
                raise ProtocolError(subject, field, f"{exc.reason} (in {key!r})") from None
        return tuple(chunks)


CALIBRATION = KeySpec(
    "calibration", f"{PREFIX}/calibration/{{section_id}}/{{loop_id}}", KeyKind.PUBLICATION, CalibrationMessage,
    0.5, "one per actuation: 0.5 Hz per loop at a saturation flow of 1800 veh/h/lane", CALIBRATION_QOS,
)  # fmt: skip
DETECTOR = KeySpec(
    "detector", f"{PREFIX}/detector/{{rsu_id}}/{{loop_id}}", KeyKind.PUBLICATION, LoopActuation,
    0.5, "one per actuation: 0.5 Hz per loop at a saturation flow of 1800 veh/h/lane", DETECTOR_QOS,
)  # fmt: skip
POSITION = KeySpec(
    "position", f"{PREFIX}/position/{{section_id}}/{{vehicle_id}}", KeyKind.PUBLICATION, PositionReport,
    10.0, "10 Hz per vehicle (as a J2735 BSM)", POSITION_QOS,
)  # fmt: skip
ALIVE = KeySpec(
    "alive", f"{PREFIX}/alive/{{role}}/{{daemon_id}}", KeyKind.LIVELINESS, None,
    None, "liveliness token: appears when the daemon starts, disappears when it stops or is cut off", None,
)  # fmt: skip
STATUS = KeySpec(
    "status", f"{PREFIX}/status/{{role}}/{{daemon_id}}", KeyKind.QUERYABLE, Heartbeat,
    None, "queryable: one Heartbeat per query", QUERY_QOS,
)  # fmt: skip
LATEST = KeySpec(
    "latest", f"{PREFIX}/latest/{{vehicle_id}}", KeyKind.QUERYABLE, PositionReport,
    None, "queryable: the vehicle's newest PositionReport per query", QUERY_QOS,
)  # fmt: skip

REGISTRY: Final[tuple[KeySpec, ...]] = (CALIBRATION, DETECTOR, POSITION, ALIVE, STATUS, LATEST)
"""Every key family of the system."""


def spec_of_key(key: str) -> KeySpec:
    """The :class:`KeySpec` ``key`` belongs to (checked with its parser); :class:`ProtocolError` if none."""
    for spec in REGISTRY:
        if isinstance(key, str) and key.startswith(spec.root + "/"):
            spec.parse(key)
            return spec
    raise ProtocolError("key", "", f"{key!r} is not a {PREFIX} key of any kind ({', '.join(s.name for s in REGISTRY)})")


class CalibrationKey(NamedTuple):
    section_id: str
    loop_id: str


class DetectorKey(NamedTuple):
    rsu_id: str
    loop_id: str


class PositionKey(NamedTuple):
    section_id: str | None
    """None for :data:`OFF_MAP_SECTION`."""
    vehicle_id: str


class DaemonKey(NamedTuple):
    role: str
    daemon_id: str


# --- calibration -------------------------------------------------------------------------------------------------


def calibration_key(section_id: str, loop_id: str) -> str:
    """``cvis/v1/calibration/{section_id}/{loop_id}``: where loop ``loop_id``'s calibrations are published."""
    return CALIBRATION.build(section_id, loop_id)


def calibration_section_selector(section_id: str) -> str:
    """``cvis/v1/calibration/{section_id}/*``: every loop of one section."""
    return f"{CALIBRATION.root}/{check_id(section_id, 'calibration key', 'section_id')}/*"


def calibration_all_selector() -> str:
    """``cvis/v1/calibration/**``: every calibration."""
    return CALIBRATION.all_selector


def parse_calibration_key(key: str) -> CalibrationKey:
    """``(section_id, loop_id)`` of a calibration key; :class:`ProtocolError` if malformed."""
    return CalibrationKey(*CALIBRATION.parse(key))


def calibration_key_for(msg: CalibrationMessage) -> str:
    """The key ``msg`` is published at."""
    return calibration_key(msg.section_id, msg.loop_id)


# --- detector ----------------------------------------------------------------------------------------------------


def detector_key(rsu_id: str, loop_id: str) -> str:
    """``cvis/v1/detector/{rsu_id}/{loop_id}``: raw actuations of one loop, for its RSU."""
    return DETECTOR.build(rsu_id, loop_id)


def detector_rsu_selector(rsu_id: str) -> str:
    """``cvis/v1/detector/{rsu_id}/*``: every loop of one RSU."""
    return f"{DETECTOR.root}/{check_id(rsu_id, 'detector key', 'rsu_id')}/*"


def detector_all_selector() -> str:
    """``cvis/v1/detector/**``."""
    return DETECTOR.all_selector


def parse_detector_key(key: str) -> DetectorKey:
    """``(rsu_id, loop_id)`` of a detector key; :class:`ProtocolError` if malformed."""
    return DetectorKey(*DETECTOR.parse(key))


def detector_key_for(msg: LoopActuation) -> str:
    """The key ``msg`` is published at."""
    return detector_key(msg.rsu_id, msg.loop_id)


# --- position ----------------------------------------------------------------------------------------------------


def _section_chunk(section_id: str | None) -> str:
    return OFF_MAP_SECTION if section_id is None else section_id


def position_key(section_id: str | None, vehicle_id: str) -> str:
    """``cvis/v1/position/{section_id}/{vehicle_id}`` (section :data:`OFF_MAP_SECTION` when None)."""
    return POSITION.build(_section_chunk(section_id), vehicle_id)


def position_section_selector(section_id: str | None) -> str:
    """``cvis/v1/position/{section_id}/*``: every vehicle on one section."""
    return f"{POSITION.root}/{check_id(_section_chunk(section_id), 'position key', 'section_id')}/*"


def position_vehicle_selector(vehicle_id: str) -> str:
    """``cvis/v1/position/*/{vehicle_id}``: one vehicle wherever it is."""
    return f"{POSITION.root}/*/{check_id(vehicle_id, 'position key', 'vehicle_id')}"


def position_all_selector() -> str:
    """``cvis/v1/position/**``."""
    return POSITION.all_selector


def parse_position_key(key: str) -> PositionKey:
    """``(section_id, vehicle_id)`` of a position key (section None for :data:`OFF_MAP_SECTION`)."""
    section, vehicle = POSITION.parse(key)
    return PositionKey(None if section == OFF_MAP_SECTION else section, vehicle)


def position_key_for(msg: PositionReport) -> str:
    """The key ``msg`` is published at."""
    return position_key(msg.section_id, msg.vehicle_id)


# --- daemons: liveliness and status ------------------------------------------------------------------------------


def alive_key(role: str, daemon_id: str) -> str:
    """``cvis/v1/alive/{role}/{daemon_id}``: a daemon's liveliness token."""
    return ALIVE.build(role, daemon_id)


def alive_role_selector(role: str) -> str:
    """``cvis/v1/alive/{role}/*``: every daemon of one role."""
    return f"{ALIVE.root}/{check_id(role, 'alive key', 'role')}/*"


def alive_all_selector() -> str:
    """``cvis/v1/alive/**``."""
    return ALIVE.all_selector


def parse_alive_key(key: str) -> DaemonKey:
    """``(role, daemon_id)`` of a liveliness key; :class:`ProtocolError` if malformed."""
    return DaemonKey(*ALIVE.parse(key))


def status_key(role: str, daemon_id: str) -> str:
    """``cvis/v1/status/{role}/{daemon_id}``: a daemon's status queryable (replies with a Heartbeat)."""
    return STATUS.build(role, daemon_id)


def status_role_selector(role: str) -> str:
    """``cvis/v1/status/{role}/*``: query every daemon of one role."""
    return f"{STATUS.root}/{check_id(role, 'status key', 'role')}/*"


def status_all_selector() -> str:
    """``cvis/v1/status/**``."""
    return STATUS.all_selector


def parse_status_key(key: str) -> DaemonKey:
    """``(role, daemon_id)`` of a status key; :class:`ProtocolError` if malformed."""
    return DaemonKey(*STATUS.parse(key))


# --- latest position queryable -----------------------------------------------------------------------------------


def latest_key(vehicle_id: str) -> str:
    """``cvis/v1/latest/{vehicle_id}``: queryable of one vehicle's newest PositionReport."""
    return LATEST.build(vehicle_id)


def latest_all_selector() -> str:
    """``cvis/v1/latest/**``: query every vehicle's newest position."""
    return LATEST.all_selector


def parse_latest_key(key: str) -> str:
    """The vehicle ID of a latest-position key; :class:`ProtocolError` if malformed."""
    (vehicle_id,) = LATEST.parse(key)
    return vehicle_id
