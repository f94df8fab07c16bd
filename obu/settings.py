"""Settings of the OBU daemon (``cvis obu run``): pydantic-settings, CLI > environment > TOML file > defaults.

* CLI flags arrive as a nested dict of overrides (``{"can": {"log_file": "car0.log"}}``);
* environment variables ``CVIS_OBU_<FIELD>``, nested with ``__``: ``CVIS_OBU_VEHICLE_ID=car0``,
  ``CVIS_OBU_CAN__INTERFACE=socketcan``, ``CVIS_OBU_ZENOH__CONNECT='["tcp/10.0.0.1:7447"]'`` (lists as JSON);
* a TOML file (``--config obu.toml``) with the same field names, tables for the groups (``[zenoh]``, ``[can]``,
  ``[start]``, ``[subscriptions]``, ``[state]``); see ``obu/examples/obu.toml``.

Unknown fields are errors everywhere (a typo must not pass silently). :func:`load_settings` raises
:class:`SettingsError` with one ``<file>: <field>: <reason>`` per problem. Paths in a TOML file are relative to the
file's folder (``profile`` too, when it names a file rather than a built-in profile).

Units are in the field names (``_s`` seconds, ``_hz`` hertz, ``_m`` metres, ``_ns`` UTC nanoseconds since the epoch).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_settings import SettingsConfigDict

from cvis.net import ZenohSettings
from cvis.settings_files import SettingsError, TomlLayeredSettings, load_layered
from obu.association import AcquireMode, AssociationConfig
from obu.can.source import log_format_problem
from obu.profile import BUILTIN_PROFILES, ProfileError, VehicleProfile, find_profile
from obu.tracker import Method, Tracker, TrackerConfig
from obu.vehicle import VehicleGeometry
from protocol.ids import Id
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex

__all__ = [
    "ENV_PREFIX",
    "CanFeedSettings",
    "ObuSettings",
    "SettingsError",
    "StartHint",
    "StartPose",
    "StateSettings",
    "SubscriptionSettings",
    "apply_start_pose",
    "load_resources",
    "load_settings",
    "start_pose",
    "tracker_config",
]

ENV_PREFIX = "CVIS_OBU_"


class _Group(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class CanFeedSettings(_Group):
    """Where the CAN frames come from: a live bus, or a recorded log replayed as a python-can bus.

    * live: ``interface`` (``socketcan``, ``pcan``, ``kvaser``, ``virtual``, ...) + ``channel`` (+ ``bitrate``);
      frame times are the bus receive times;
    * replay: ``log_file`` (any format ``can.LogReader`` reads, e.g. a sim run's ``can/<vehicle>.log``). By default
      (``replay_via = "bus"``) the daemon's python-can bus is a :class:`obu.can.replay_bus.ReplayBus` reading the
      log itself (interface ``cvis_replay``), paced by the daemon's clock, with the bus's ID filters applied before
      a frame is built; with ``replay_via = "virtual"`` a thread of the daemon (:mod:`obu.can_feed`) sends the
      frames onto the ``virtual`` channel ``channel`` (default ``obu_<vehicle_id>``), which the OBU reads as it
      would a vehicle's bus. Either way a frame recorded at ``t`` is given the time ``t + epoch_ns - file_t0_ns`` (the
      common clock shared with the RSUs); ``replay = "realtime"`` delivers it when the wall clock reaches that time,
      ``"fast"`` as fast as possible. The epoch is ``epoch_ns`` or, if not given, the daemon's start time plus
      ``lead_s``; ``file_t0_ns`` defaults to the sim run's ``t0_ns`` when the log lies in a sim run
      (``<run>/can/<vehicle>.log`` next to ``<run>/summary.json``, as the RSU's ``sim`` source maps it) and else to
      the log's first frame. Give the OBUs and RSUs of a demo the same ``epoch_ns`` to share one time base.

    Frame times must be on the common clock: ``timestamps = "bus"`` takes the bus receive time (UTC on socketcan
    and for the replay); ``"clock"`` stamps each frame with the daemon's clock when python-can hands it over, for
    interfaces whose hardware timestamps count from the device's start.
    """

    interface: str | None = Field(default=None, description="python-can interface of a live bus")
    channel: str | None = Field(default=None, description="bus channel (virtual: any name)")
    bitrate: int | None = Field(default=None, gt=0, le=8_000_000, description="bit/s, where the interface sets it")
    log_file: Path | None = Field(default=None, description="a CAN log to replay instead of a live bus")
    replay: Literal["realtime", "fast"] = "realtime"
    epoch_ns: int | None = Field(default=None, ge=0, description="UTC ns that the log's file_t0_ns maps to")
    lead_s: float = Field(default=1.0, ge=0.0, le=3600.0, description="epoch = start + lead_s when epoch_ns unset")
    file_t0_ns: int | None = Field(default=None, ge=0, description="the log time mapped onto the epoch")
    exit_at_end: bool = Field(default=False, description="stop the daemon once the replay is done and processed")
    replay_via: Literal["virtual", "bus"] = Field(
        default="bus", description="bus: the daemon's python-can bus is the log itself (obu.can.replay_bus, "
        "interface cvis_replay: no second thread, no copy, the bus's ID filters); virtual: a feeder thread sends "
        "the log onto a python-can virtual channel the daemon reads")
    late_after_s: float = Field(default=0.005, gt=0.0, le=60.0,
                                description="a replayed frame delivered later than this after its time is late")
    timestamps: Literal["bus", "clock"] = Field(
        default="bus", description="frame times: the bus's (UTC on socketcan and the replay) or the daemon's clock "
        "when the frame is read (for interfaces whose timestamps are not UTC)")

    @model_validator(mode="after")
    def _check(self) -> CanFeedSettings:
        if self.log_file is None and self.interface is None:
            raise ValueError("give can.interface (a live bus) or can.log_file (a replay)")
        if self.log_file is not None and self.interface not in (None, "virtual"):
            raise ValueError(f"can.log_file is replayed onto a 'virtual' bus; interface {self.interface!r} given")
        return self

    @property
    def is_replay(self) -> bool:
        return self.log_file is not None


class StartHint(_Group):
    """Where the vehicle starts, if known.

    * A hint (``acquire = "hint"``): its first calibration must come from a loop of ``section_id`` (and
      ``lane_id``), and before that the OBU subscribes to that section and the ones downstream only.
    * A start pose (``acquire = "pose"``, the default when a pose is given), e.g. where the car was parked at the
      end of the last trip: the reckoner starts from it in the map frame, so the first crossing is gated on the
      reckoned position like any later one (:meth:`obu.tracker.Tracker.set_start_pose`). The pose is the **front
      bumper centre** (as in a position report), either in the database's local frame (``x_m``, ``y_m``,
      ``heading_deg`` counter-clockwise from east) or on a lane (``section_id``, ``lane_id``, ``s_m`` along the
      section, heading the lane's), with its 1-sigma uncertainties along and across the heading and of the heading.
      Give ``section_id`` with an ``x_m``/``y_m`` pose too, to narrow the first subscriptions.
    """

    section_id: Id | None = None
    lane_id: Id | None = None
    acquire: Literal["hint", "first", "pose"] | None = Field(
        default=None, description="hint: only a crossing on the hint; first: the first lone crossing; pose: gate "
        "on the start pose. Default: pose with a pose, else hint with a section_id, else first")
    x_m: float | None = Field(default=None, ge=-1e7, le=1e7, description="front bumper, local frame")
    y_m: float | None = Field(default=None, ge=-1e7, le=1e7)
    heading_deg: float | None = Field(default=None, ge=-360.0, le=360.0, description="counter-clockwise from east")
    s_m: float | None = Field(default=None, ge=0.0, le=100_000.0, description="front bumper along section_id")
    sigma_along_m: float = Field(default=5.0, gt=0.0, le=10_000.0)
    sigma_across_m: float = Field(default=1.0, gt=0.0, le=10_000.0)
    sigma_heading_deg: float = Field(default=5.0, gt=0.0, le=180.0)

    @model_validator(mode="after")
    def _check(self) -> StartHint:
        if self.lane_id is not None and self.section_id is None:
            raise ValueError("start.lane_id needs start.section_id")
        if self.acquire == "hint" and self.section_id is None:
            raise ValueError("start.acquire 'hint' needs start.section_id (else the OBU never acquires)")
        xyh = (self.x_m, self.y_m, self.heading_deg)
        if any(v is not None for v in xyh) and any(v is None for v in xyh):
            raise ValueError("a start pose in the local frame needs all of start.x_m, start.y_m, start.heading_deg")
        if self.s_m is not None:
            if self.lane_id is None:
                raise ValueError("start.s_m (a pose on a lane) needs start.section_id and start.lane_id")
            if self.x_m is not None:
                raise ValueError("give the start pose either as x_m/y_m/heading_deg or as a lane's s_m, not both")
        if self.acquire == "pose" and not self.has_pose:
            raise ValueError("start.acquire 'pose' needs a pose: x_m, y_m, heading_deg, or section_id, lane_id, s_m")
        if self.has_pose and self.acquire in ("hint", "first"):
            raise ValueError(f"a start pose is used with start.acquire 'pose', not {self.acquire!r}")
        return self

    @property
    def has_pose(self) -> bool:
        return self.x_m is not None or self.s_m is not None

    @property
    def mode(self) -> AcquireMode:
        """The acquisition rule: as given, else pose / hint / first (see ``acquire``)."""
        if self.acquire is not None:
            return AcquireMode(self.acquire)
        if self.has_pose:
            return AcquireMode.POSE
        return AcquireMode.HINT if self.section_id is not None else AcquireMode.FIRST


@dataclass(frozen=True, slots=True)
class StartPose:
    """A start pose as :meth:`obu.tracker.Tracker.set_start_pose` takes it: the **rear-axle centre** in the local
    frame (m), heading (rad, counter-clockwise from east), 1-sigma along / across the heading (m) and of it (rad)."""

    x_m: float
    y_m: float
    heading_rad: float
    sigma_along_m: float
    sigma_across_m: float
    sigma_heading_rad: float


def start_pose(hint: StartHint, index: RoadIndex, geometry: VehicleGeometry) -> StartPose | None:
    """The start pose of the settings (front bumper moved back to the rear axle by ``wheelbase + front overhang``),
    None without one. Raises ``ValueError`` when ``s_m`` is not on the section or the lane does not exist there."""
    if hint.s_m is not None and hint.section_id is not None and hint.lane_id is not None:
        length = index.section_length_m(hint.section_id)
        if hint.s_m > length:
            raise ValueError(f"{hint.s_m:g} m is beyond the end of section {hint.section_id!r} ({length:.1f} m)")
        if hint.lane_id not in {la.id for la in index.lanes_at(hint.section_id, hint.s_m)}:
            raise ValueError(f"lane {hint.lane_id!r} does not exist at s = {hint.s_m:g} m of {hint.section_id!r}")
        pose = index.pose_at(hint.section_id, hint.s_m, index.lane(hint.lane_id).centre_offset_m)
        x_m, y_m, heading = pose.x_m, pose.y_m, pose.heading_rad
    elif hint.x_m is not None and hint.y_m is not None and hint.heading_deg is not None:
        x_m, y_m, heading = hint.x_m, hint.y_m, math.radians(hint.heading_deg)
    else:
        return None
    lever = geometry.wheelbase_m + geometry.front_overhang_m
    return StartPose(x_m - lever * math.cos(heading), y_m - lever * math.sin(heading), heading,
                     hint.sigma_along_m, hint.sigma_across_m, math.radians(hint.sigma_heading_deg))


def apply_start_pose(tracker: Tracker, hint: StartHint, index: RoadIndex, t_ns: int) -> bool:
    """Give ``tracker`` the settings' start pose at ``t_ns`` (before its first sample); False without a pose."""
    pose = start_pose(hint, index, tracker.geometry)
    if pose is None:
        return False
    tracker.set_start_pose(t_ns, pose.x_m, pose.y_m, pose.heading_rad, sigma_along_m=pose.sigma_along_m,
                           sigma_across_m=pose.sigma_across_m, sigma_heading_rad=pose.sigma_heading_rad)
    return True


class SubscriptionSettings(_Group):
    """Which sections' calibrations the OBU listens to (see :mod:`obu.subscriptions`)."""

    depth: int = Field(default=2, ge=0, le=10, description="connections followed downstream of the current section")
    max_distance_m: float = Field(default=600.0, ge=0.0, le=100_000.0,
                                  description="downstream sections starting farther ahead are left out")
    keep_previous: bool = Field(default=True, description="keep the section just left subscribed")


class StateSettings(_Group):
    """The learned-parameter file (see :mod:`obu.state_file`); no file, no persistence."""

    path: Path | None = None
    min_interval_s: float = Field(default=10.0, ge=0.0, le=86_400.0, description="at most one write this often")


class ObuSettings(TomlLayeredSettings):
    """Everything the OBU daemon needs for one vehicle."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, env_nested_delimiter="__", extra="forbid", frozen=True, case_sensitive=False
    )

    vehicle_id: Id
    profile: str = Field(default="cvis_sim_car", min_length=1,
                         description=f"vehicle profile: a built-in name ({', '.join(BUILTIN_PROFILES)}) or a file")
    road_db: Path | None = Field(default=None, description="road database JSON (default: the bundled corridor)")
    method: Method = Method.OURS
    report_rate_hz: float = Field(default=10.0, gt=0.0, le=1000.0, description="position reports; <= the CAN rate")
    can_silence_s: float = Field(default=0.5, gt=0.0, le=60.0,
                                 description="no sample this long: reports go on from the clock (flag can_timeout)")
    queue_size: int = Field(default=100_000, ge=16, le=10_000_000, description="input queue before overflow")
    startup_connect_timeout_s: float = Field(default=30.0, ge=0.0, le=3600.0, description="wait for the router")
    reconnect_period_max_s: float = Field(default=1.0, gt=0.0, le=60.0, description="zenoh reconnect retry cap")
    id_check_s: float = Field(
        default=10.0, ge=0.0, le=3600.0,
        description="ask this vehicle's status key this often whether another daemon answers for the same "
        "vehicle_id (flag id_conflict, logged); 0: never")
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    can: CanFeedSettings
    start: StartHint = Field(default_factory=StartHint)
    subscriptions: SubscriptionSettings = Field(default_factory=SubscriptionSettings)
    state: StateSettings = Field(default_factory=StateSettings)


    @model_validator(mode="after")
    def _check_pose_method(self) -> ObuSettings:
        if self.start.mode is AcquireMode.POSE and self.method is Method.PAPER:
            raise ValueError("start.acquire 'pose' needs method 'ours' (the paper's method has no covariance)")
        return self

    @property
    def can_channel(self) -> str | None:
        """The bus channel: as given, or ``obu_<vehicle_id>`` for a replay."""
        if self.can.channel is not None:
            return self.can.channel
        return f"obu_{self.vehicle_id}" if self.can.is_replay else None


_FILE_FIELDS = (("road_db",), ("can", "log_file"), ("zenoh", "config_file"), ("state", "path"))


def _profile_relative_to(data: dict[str, Any], base: Path) -> dict[str, Any]:
    """A profile given as a path in a TOML file is relative to the file's folder (a built-in name is not a path)."""
    profile = data.get("profile")
    if isinstance(profile, str) and profile not in BUILTIN_PROFILES:
        value = Path(profile).expanduser()
        data["profile"] = str(value if value.is_absolute() else base / value)
    return data


def load_settings(config: Path | None = None, overrides: Mapping[str, Any] | None = None) -> ObuSettings:
    """Settings from CLI ``overrides`` (``None`` values ignored) > ``CVIS_OBU_*`` environment > ``config`` TOML.

    Raises :class:`SettingsError` naming the file (or the environment) and the field of each problem.
    """
    return load_layered(ObuSettings, config, overrides, env_prefix=ENV_PREFIX, file_fields=_FILE_FIELDS,
                        adjust_toml=_profile_relative_to)


def load_resources(settings: ObuSettings, where: str = "settings") -> tuple[RoadIndex, VehicleProfile]:
    """The road index and vehicle profile the settings name, checked against the start hint, the CAN log and the
    report rate. Raises :class:`SettingsError` ``<where>: <field>: <reason>``."""

    def fail(field: str, reason: object) -> SettingsError:
        return SettingsError(f"{where}: {field}: {reason}")

    try:
        profile = find_profile(settings.profile)
    except ProfileError as exc:
        raise fail("profile", exc) from None
    db_path = settings.road_db if settings.road_db is not None else default_db_path()
    try:
        index = RoadIndex.build(load_road_db(Path(db_path)))
    except (OSError, ValueError) as exc:
        raise fail("road_db", exc) from None
    hint = settings.start
    if hint.section_id is not None:
        try:
            index.section(hint.section_id)
        except LookupError as exc:
            raise fail("start.section_id", exc) from None
    if hint.lane_id is not None:
        try:
            lane_section = index.lane_section_id(hint.lane_id)
        except LookupError as exc:
            raise fail("start.lane_id", exc) from None
        if lane_section != hint.section_id:
            raise fail("start.lane_id", f"lane {hint.lane_id!r} is on section {lane_section!r}, not on "
                       f"start.section_id {hint.section_id!r}")
    try:
        start_pose(hint, index, profile.geometry)
    except ValueError as exc:
        raise fail("start.s_m", exc) from None
    log_file = settings.can.log_file
    if log_file is not None and not log_file.is_file():
        raise fail("can.log_file", f"no such file {log_file}")
    if log_file is not None and (problem := log_format_problem(log_file)) is not None:
        raise fail("can.log_file", f"{log_file}: {problem}")
    can_rate_hz = profile.messages[profile.trigger_message].rate_hz
    if settings.report_rate_hz > can_rate_hz + 1e-9:
        raise fail("report_rate_hz", f"{settings.report_rate_hz:g} Hz is above the CAN sample rate of profile "
                   f"{profile.name} ({can_rate_hz:g} Hz, message {profile.trigger_message})")
    return index, profile


def tracker_config(settings: ObuSettings) -> TrackerConfig:
    """The tracker's configuration: defaults plus the start hint's acquisition rule (with ``acquire = "pose"``
    the daemon also gives the tracker the pose: :func:`apply_start_pose`)."""
    hint = settings.start
    return TrackerConfig(association=AssociationConfig(acquire=hint.mode, start_section_id=hint.section_id,
                                                       start_lane_id=hint.lane_id))
