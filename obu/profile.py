"""Vehicle profiles: which CAN signals carry the motion of a car, in which units, and the car's geometry.

A profile is a TOML or JSON file (format and one example per supported car in ``obu/profiles/README.md``), read
by suffix: ``.json`` (any case) is JSON, anything else TOML. Both hold the same document (JSON: one object whose
keys are the TOML tables; duplicate keys are an error) and go through the same validation: pydantic into a frozen
:class:`VehicleProfile` and a cross-check against its DBC file (every named message and signal must exist there;
a steering-ratio polynomial must cover the steering-wheel angles the profile accepts). Relative paths (``dbc_path``)
are relative to the profile file's directory in either format. :func:`load_profile` is the only entry point that
reads files; everything else here is pure.

Sign conventions after decoding are those of :mod:`obu.sample` (ISO 8855: angles and yaw rate positive to the
left, counter-clockwise seen from above; speeds positive forward). A source's ``sign`` (+1 or -1) maps the DBC
value onto that convention. Units name the DBC signal's physical unit; the decoder converts to SI.
"""

from __future__ import annotations

import functools
import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

import cantools
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from obu.sample import MotionSample
from obu.vehicle import VehicleGeometry

__all__ = [
    "BUILTIN_PROFILES",
    "MessageSpec",
    "ProfileError",
    "SignalMap",
    "SignalSource",
    "SpeedSource",
    "VehicleProfile",
    "builtin_profile_path",
    "find_profile",
    "load_dbc",
    "load_profile",
]

PROFILES_DIR = Path(__file__).parent / "profiles"
BUILTIN_PROFILES = ("toyota_rav4_2017", "cvis_sim_car", "cvis_sim_car_obd")

#: Factor from a unit to SI (m/s, rad, rad/s), by the quantity kind each unit belongs to.
SPEED_UNITS: dict[str, float] = {"km/h": 1.0 / 3.6, "m/s": 1.0, "mph": 0.44704}
ANGLE_UNITS: dict[str, float] = {"deg": math.pi / 180.0, "rad": 1.0}
RATE_UNITS: dict[str, float] = {"deg/s": math.pi / 180.0, "rad/s": 1.0}

SpeedSource = Literal[
    "all_mean", "rear_mean", "front_mean", "front_left", "front_right", "rear_left", "rear_right", "vehicle"
]
#: Which SignalMap fields a speed source needs.
SPEED_SOURCE_FIELDS: dict[str, tuple[str, ...]] = {
    "all_mean": ("wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr"),
    "rear_mean": ("wheel_speed_rl", "wheel_speed_rr"),
    "front_mean": ("wheel_speed_fl", "wheel_speed_fr"),
    "front_left": ("wheel_speed_fl",),
    "front_right": ("wheel_speed_fr",),
    "rear_left": ("wheel_speed_rl",),
    "rear_right": ("wheel_speed_rr",),
    "vehicle": ("vehicle_speed",),
}
#: SignalMap field -> MotionSample field.
SAMPLE_FIELDS: dict[str, str] = {
    "wheel_speed_fl": "wheel_speed_fl_mps",
    "wheel_speed_fr": "wheel_speed_fr_mps",
    "wheel_speed_rl": "wheel_speed_rl_mps",
    "wheel_speed_rr": "wheel_speed_rr_mps",
    "vehicle_speed": "vehicle_speed_mps",
    "steering_wheel_angle": "steering_wheel_angle_rad",
    "road_wheel_angle": "steering_wheel_angle_rad",
    "yaw_rate": "yaw_rate_rps",
}
_UNITS_BY_FIELD: dict[str, dict[str, float]] = {
    "wheel_speed_fl": SPEED_UNITS,
    "wheel_speed_fr": SPEED_UNITS,
    "wheel_speed_rl": SPEED_UNITS,
    "wheel_speed_rr": SPEED_UNITS,
    "vehicle_speed": SPEED_UNITS,
    "steering_wheel_angle": ANGLE_UNITS,
    "road_wheel_angle": ANGLE_UNITS,
    "yaw_rate": RATE_UNITS,
}


class ProfileError(ValueError):
    """A profile file is missing, malformed, or inconsistent with its DBC. The message names file and field."""


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SignalSource(_Frozen):
    """Where one physical quantity comes from: a message and the signal(s) whose values are summed."""

    message: str = Field(min_length=1, description="DBC message name")
    signals: list[str] = Field(
        min_length=1, description="DBC signal names in that message, summed (RAV4: STEER_ANGLE + STEER_FRACTION)"
    )
    unit: str = Field(description="physical unit of the DBC value: km/h, m/s, mph | deg, rad | deg/s, rad/s")
    sign: Literal[1, -1] = Field(default=1, description="multiplier onto the ISO 8855 convention (left/forward +)")
    resolution: float = Field(gt=0.0, description="one step of the CAN value, in `unit`")
    valid_range: tuple[float, float] | None = Field(
        default=None, description="plausible [min, max] of the summed value in `unit`; outside -> dropped"
    )
    use_dbc_range: bool = Field(
        default=True, description="also drop a value outside a signal's DBC [min|max] (ignored where min >= max)"
    )
    fault_signals: list[str] = Field(default=[], description="signals in the same message; non-zero -> fault")

    @field_validator("valid_range")
    @classmethod
    def _check_range(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None and not value[0] < value[1]:
            raise ValueError(f"valid_range must be [min, max] with min < max, got {list(value)}")
        return value

    def si_factor(self, units: dict[str, float]) -> float:
        """Factor (sign included) from the summed DBC value to SI."""
        return self.sign * units[self.unit]


class SignalMap(_Frozen):
    """The sources of each MotionSample field. Any may be absent; see VehicleProfile for what is required.

    ``road_wheel_angle`` is the bicycle-model (centre) front-wheel angle; the decoder converts it to a
    steering-wheel angle through the geometry's steering ratio table. Give at most one of the two angles. With
    neither, the car has no steering source: samples carry ``steering_wheel_angle_rad = None`` and the reckoning
    must hold its heading (reckon straight along the lane, as the paper's OBD field test did).
    """

    wheel_speed_fl: SignalSource | None = None
    wheel_speed_fr: SignalSource | None = None
    wheel_speed_rl: SignalSource | None = None
    wheel_speed_rr: SignalSource | None = None
    vehicle_speed: SignalSource | None = None
    steering_wheel_angle: SignalSource | None = None
    road_wheel_angle: SignalSource | None = None
    yaw_rate: SignalSource | None = None

    @model_validator(mode="after")
    def _check(self) -> SignalMap:
        for name, units in _UNITS_BY_FIELD.items():
            src: SignalSource | None = getattr(self, name)
            if src is not None and src.unit not in units:
                raise ValueError(f"{name}.unit: {src.unit!r} is not one of {sorted(units)}")
        if self.steering_wheel_angle is not None and self.road_wheel_angle is not None:
            raise ValueError("road_wheel_angle: give steering_wheel_angle or road_wheel_angle, not both")
        return self

    def present(self) -> dict[str, SignalSource]:
        """The configured sources by field name."""
        return {name: src for name in SAMPLE_FIELDS if (src := getattr(self, name)) is not None}


class MessageSpec(_Frozen):
    """Per-message properties: nominal rate and integrity checks."""

    rate_hz: float = Field(gt=0.0, le=1000.0, description="nominal transmit rate")
    checksum: Literal["none", "toyota"] = Field(
        default="none", description="'toyota': last byte = (id bytes + length + other bytes) & 0xFF"
    )
    counter_signal: str | None = Field(default=None, description="rolling counter signal; jumps are counted")
    counter_modulo: int = Field(default=16, ge=2, le=1 << 16)
    match: dict[str, int] = Field(
        default={}, description="signal values a frame must carry to be used (e.g. OBD-II service 0x41, PID 0x0D)"
    )


class Limits(_Frozen):
    freshness_limit_s: float = Field(gt=0.0, le=10.0, description="a held value older than this is stale")
    gap_limit_s: float = Field(gt=0.0, le=60.0, description="a sample later than this after the previous -> gap")
    jump_limit_s: float = Field(
        default=2.0, gt=0.0, le=3600.0,
        description="a frame this much later than the last sample is believed only once the next sample confirms it "
        "(a lone frame stamped in the future would otherwise make every later frame 'out of order')")


class VehicleProfile(_Frozen):
    """One car: DBC, signal map, geometry, rates, limits. Paths are absolute once loaded."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    dbc_path: Path = Field(description="DBC file; relative paths are resolved against the profile's directory")
    geometry: VehicleGeometry
    speed_source: SpeedSource = Field(description="which speed the reckoning uses as the vehicle's")
    signals: SignalMap
    messages: dict[str, MessageSpec] = Field(description="every message the signals use, by DBC name")
    limits: Limits

    @field_validator("dbc_path")
    @classmethod
    def _resolve_dbc(cls, value: Path, info: ValidationInfo) -> Path:
        base = (info.context or {}).get("base_dir")
        if base is not None and not value.is_absolute():
            value = Path(base) / value
        return value

    @model_validator(mode="after")
    def _check(self) -> VehicleProfile:
        present = self.signals.present()
        needed = SPEED_SOURCE_FIELDS[self.speed_source]
        problems = []
        missing = [f for f in needed if f not in present]
        if missing:
            problems.append(f"speed_source: {self.speed_source!r} needs signals.{', signals.'.join(missing)}")
        elif len(trigger := {present[f].message for f in needed}) != 1:
            problems.append(f"speed_source: the signals of {self.speed_source!r} must share one message, got {trigger}")
        for name, src in present.items():
            if src.message not in self.messages:
                problems.append(f"signals.{name}.message: {src.message!r} has no [messages.{src.message}] table")
        unused = set(self.messages) - {src.message for src in present.values()}
        if unused:
            problems.append(f"messages: {sorted(unused)} not used by any signal")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    @property
    def trigger_message(self) -> str:
        """The message whose arrival emits a MotionSample (the one carrying the speed source)."""
        return self.signals.present()[SPEED_SOURCE_FIELDS[self.speed_source][0]].message

    @property
    def has_steering(self) -> bool:
        """False for a car read without any steering angle (reckon straight along the lane)."""
        return self.signals.steering_wheel_angle is not None or self.signals.road_wheel_angle is not None

    @property
    def has_yaw_rate(self) -> bool:
        return self.signals.yaw_rate is not None

    def speed_mps(self, sample: MotionSample) -> float | None:
        """The speed the profile names as the vehicle's (``speed_source``) from a sample; None if unavailable."""
        values = [getattr(sample, SAMPLE_FIELDS[f]) for f in SPEED_SOURCE_FIELDS[self.speed_source]]
        if any(v is None for v in values):
            return None
        return float(sum(values)) / len(values)

    def resolution_si(self, field: str) -> float | None:
        """One CAN step of a SignalMap field in SI units (m/s, rad, rad/s); None when the field has no source."""
        src: SignalSource | None = getattr(self.signals, field)
        if src is None:
            return None
        return src.resolution * _UNITS_BY_FIELD[field][src.unit]

    def si_factor(self, field: str) -> float:
        """Factor (sign included) from a field's summed DBC value to SI; the field must have a source."""
        src: SignalSource | None = getattr(self.signals, field)
        if src is None:
            raise KeyError(f"profile {self.name} has no source for {field}")
        return src.si_factor(_UNITS_BY_FIELD[field])


# -- loading -------------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _load_dbc_cached(path: Path, mtime_ns: int) -> cantools.database.Database:
    db = cantools.database.load_file(str(path), strict=False)
    if not isinstance(db, cantools.database.Database):
        raise ProfileError(f"{path}: not a CAN database (DBC/KCD/SYM)")
    return db


def load_dbc(profile: VehicleProfile) -> cantools.database.Database:
    """The profile's CAN database (cached per file and modification time). Raises ProfileError."""
    path = profile.dbc_path
    try:
        return _load_dbc_cached(path, path.stat().st_mtime_ns)
    except ProfileError:
        raise
    except FileNotFoundError:
        raise ProfileError(f"profile {profile.name}: dbc_path: no such file {path}") from None
    except Exception as exc:
        raise ProfileError(f"profile {profile.name}: dbc_path: cannot load {path}: {exc}") from exc


def check_against_dbc(profile: VehicleProfile, db: cantools.database.Database) -> list[str]:
    """Every inconsistency between the profile and a database, as 'field: problem' strings (empty if none)."""
    problems: list[str] = []
    for msg_name, spec in profile.messages.items():
        try:
            message = db.get_message_by_name(msg_name)
        except KeyError:
            problems.append(f"messages.{msg_name}: no message {msg_name!r} in {profile.dbc_path.name}")
            continue
        names = {s.name for s in message.signals}
        extra = [spec.counter_signal] if spec.counter_signal else []
        for sig in [*extra, *spec.match]:
            if sig not in names:
                problems.append(f"messages.{msg_name}: message {msg_name} has no signal {sig!r}")
        cycle_ms = message.cycle_time
        if cycle_ms and abs(1000.0 / spec.rate_hz - cycle_ms) > 0.2 * cycle_ms:
            problems.append(
                f"messages.{msg_name}.rate_hz: {spec.rate_hz} Hz disagrees with the DBC cycle time {cycle_ms} ms"
            )
        if spec.checksum == "toyota" and message.length < 2:
            problems.append(f"messages.{msg_name}.checksum: a toyota checksum needs >= 2 bytes")
    for field, src in profile.signals.present().items():
        try:
            message = db.get_message_by_name(src.message)
        except KeyError:
            problems.append(f"signals.{field}.message: no message {src.message!r} in {profile.dbc_path.name}")
            continue
        names = {s.name for s in message.signals}
        for key, sigs in (("signals", src.signals), ("fault_signals", src.fault_signals)):
            for sig in sigs:
                if sig not in names:
                    problems.append(f"signals.{field}.{key}: message {src.message} has no signal {sig!r}")
        if field == "steering_wheel_angle" and profile.geometry.steering_ratio_poly is not None:
            problems.extend(_check_poly_range(profile, src, message))
    return problems


def _check_poly_range(profile: VehicleProfile, src: SignalSource, message: cantools.database.Message) -> list[str]:
    """A ratio polynomial must cover every steering-wheel angle the profile accepts (valid_range, DBC ranges)."""
    bounds: list[tuple[float, str]] = []  # (largest accepted |angle| in `unit`, where that limit comes from)
    if src.valid_range is not None:
        bounds.append((max(abs(v) for v in src.valid_range), "valid_range"))
    if src.use_dbc_range:
        extents = [max(abs(s.minimum), abs(s.maximum)) for s in message.signals if s.name in src.signals
                   and s.minimum is not None and s.maximum is not None and s.minimum < s.maximum]
        if len(extents) == len(src.signals):  # every summed signal bounded by its DBC range
            bounds.append((sum(extents), f"the DBC range of {', '.join(src.signals)}"))
    if not bounds:
        return []
    bound, origin = min(bounds)
    bound_deg = math.degrees(bound * ANGLE_UNITS[src.unit])
    max_deg = profile.geometry.steering_ratio_poly_max_deg
    if bound_deg <= max_deg * (1.0 + 1e-9):
        return []
    return [f"geometry.steering_ratio_poly_max_deg: {max_deg:g} deg does not cover the steering-wheel angles up to "
            f"{bound_deg:g} deg that signals.steering_wheel_angle accepts ({origin}); raise it (the polynomial is "
            "checked > 0 up to it) or narrow signals.steering_wheel_angle.valid_range"]


def load_profile(path: str | Path) -> VehicleProfile:
    """Read, validate and DBC-check a profile: JSON if the suffix is ``.json``, else TOML.

    Raises ProfileError naming the file and the field (or the line and column of a syntax error).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such profile file") from None
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc}") from exc
    data = _parse_json(path, text) if path.suffix.lower() == ".json" else _parse_toml(path, text)
    try:
        profile = VehicleProfile.model_validate(data, context={"base_dir": path.resolve().parent})
    except ValidationError as exc:
        raise ProfileError(f"{path}: {_format_errors(exc)}") from None
    problems = check_against_dbc(profile, load_dbc(profile))
    if problems:
        raise ProfileError(f"{path}: " + "; ".join(problems))
    return profile


def _parse_toml(path: Path, text: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: invalid TOML: {exc}") from exc


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """object_pairs_hook: a key given twice is an error (as in TOML), not silently the last value."""
    obj: dict[str, Any] = {}
    for key, value in pairs:
        if key in obj:
            raise ProfileError(f"duplicate key {key!r}")
        obj[key] = value
    return obj


def _parse_json(path: Path, text: str) -> dict[str, Any]:
    try:
        data = json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except json.JSONDecodeError as exc:
        raise ProfileError(f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except ProfileError as exc:
        raise ProfileError(f"{path}: invalid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ProfileError(f"{path}: invalid JSON: the top level must be an object {{...}}, got {type(data).__name__}")
    return data


def _format_errors(exc: ValidationError) -> str:
    """'loc: message' per error; a validator message starting 'sub.field: ' extends the location."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        msg = re.sub(r"^Value error, ", "", err["msg"])
        if loc and re.match(r"^[A-Za-z_][\w.]*: ", msg):
            parts.append(f"{loc}.{msg}")
        else:
            parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


def builtin_profile_path(name: str) -> Path:
    """Path of a profile shipped in obu/profiles/ ("toyota_rav4_2017", "cvis_sim_car", "cvis_sim_car_obd")."""
    path = PROFILES_DIR / f"{name}.toml"
    if name not in BUILTIN_PROFILES or not path.is_file():
        raise ProfileError(f"no built-in profile {name!r}; available: {', '.join(BUILTIN_PROFILES)}")
    return path


def find_profile(name_or_path: str | Path) -> VehicleProfile:
    """Load a profile given either a file path or a built-in profile name (for CLI options like --profile)."""
    text = str(name_or_path)
    if text in BUILTIN_PROFILES and not Path(text).exists():
        return load_profile(builtin_profile_path(text))
    return load_profile(text)
