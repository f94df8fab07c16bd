"""Settings of the RSU daemon (``cvis rsu run``): pydantic-settings, CLI > environment > TOML file > defaults.

* CLI flags arrive as a nested dict of overrides (``{"source": {"kind": "jsonl"}}``);
* environment variables ``CVIS_RSU_<FIELD>``, nested with ``__``: ``CVIS_RSU_RSU_ID=rsu_I1``,
  ``CVIS_RSU_SOURCE__KIND=jsonl``, ``CVIS_RSU_ZENOH__CONNECT='["tcp/10.0.0.1:7447"]'`` (lists as JSON);
* a TOML file (``--config rsu.toml``) with the same field names, tables for the groups (``[zenoh]``,
  ``[source]``, ``[hygiene]``, ``[delivery]``); see ``rsu/examples/rsu_I1.toml``.

Unknown fields are errors everywhere (a typo must not pass silently). :func:`load_settings` raises
:class:`SettingsError` with one ``<file>: <field>: <reason>`` line per problem.

Units are in the field names (``_s`` seconds, ``_ms`` milliseconds, ``_ns`` UTC nanoseconds since the epoch).
Numbers must be finite (``inf`` and ``nan`` are errors) and every duration has an upper bound.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator
from pydantic_settings import (
    SettingsConfigDict,
)

from cvis.net import ZenohSettings
from cvis.settings_files import SettingsError, TomlLayeredSettings, load_layered
from protocol.envelope import INT64_MAX
from protocol.ids import Id

__all__ = [
    "ENV_PREFIX",
    "DeliverySettings",
    "HygieneSettings",
    "RsuSettings",
    "SettingsError",
    "SourceKind",
    "SourceSettings",
    "load_settings",
]

ENV_PREFIX = "CVIS_RSU_"

DAY_S = 86_400.0
"""Upper bound of the hygiene durations: longer thresholds mean the rule is off in practice."""

SourceKind = Literal["zenoh", "jsonl", "sumo-instant", "sim", "traci"]


class _Group(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class SourceSettings(_Group):
    """Where actuations come from.

    * ``zenoh`` -- live: ``LoopActuation`` messages on ``cvis/v1/detector/{rsu_id}/*``;
    * ``jsonl`` -- ``path``: a file of ``LoopActuation`` JSON Lines;
    * ``sumo-instant`` -- ``path``: SUMO ``instantInductionLoop`` output XML (``enter`` events; times are seconds
      since the SUMO start, so the file's time 0 is SUMO's time 0);
    * ``sim`` -- ``path``: a sim run directory (``cvis sim run --out DIR``): its actuations file
      (``sim_actuations_file``) replayed with the run's ``t0_ns`` (from ``summary.json``) as the file's time 0;
    * ``traci`` -- live SUMO through TraCI on ``traci_host:traci_port``.

    Replays (``jsonl``, ``sumo-instant``, ``sim``): with ``realtime`` each actuation is emitted when the wall clock
    reaches ``epoch + (t - file_t0) / speed``, its times rewritten onto that clock; the epoch is ``epoch_ns`` or, if
    not given, the daemon's start time plus ``lead_s``; ``file_t0_ns`` defaults to the first actuation (``jsonl``),
    0 (``sumo-instant``) or the run's ``t0_ns`` (``sim``). Give every process of a demo the same ``epoch_ns`` to
    share one time base. Without ``realtime`` the file is emitted as fast as possible, times unchanged unless
    ``epoch_ns`` is given.
    """

    kind: SourceKind = "zenoh"
    path: Path | None = None
    realtime: bool = True
    speed: float = Field(default=1.0, gt=0.0, le=1000.0, description="replay speed factor (2 = twice real time)")
    epoch_ns: int | None = Field(default=None, ge=0, le=INT64_MAX, description="UTC ns that the file's time 0 maps to")
    lead_s: float = Field(default=1.0, ge=0.0, le=3600.0, description="epoch = start + lead_s when epoch_ns unset")
    file_t0_ns: int | None = Field(default=None, ge=0, le=INT64_MAX, description="the file time mapped onto the epoch")
    exit_at_end: bool = Field(default=False, description="stop the daemon once a replay is done and delivered")
    speed_trap: bool = Field(default=False, description="sumo-instant/traci: copy SUMO's speed and length")
    sim_actuations_file: str = Field(default="actuations.jsonl", min_length=1)
    traci_host: str = "127.0.0.1"
    traci_port: int | None = Field(default=None, ge=1, le=65535)

    @model_validator(mode="after")
    def _needs(self) -> SourceSettings:
        if self.kind in ("jsonl", "sumo-instant", "sim") and self.path is None:
            raise ValueError(f"source kind {self.kind!r} needs source.path")
        if self.kind == "traci" and self.traci_port is None:
            raise ValueError("source kind 'traci' needs source.traci_port")
        return self


class HygieneSettings(_Group):
    """Detector hygiene thresholds (see :mod:`rsu.hygiene`)."""

    debounce_ms: float = Field(default=20.0, ge=0.0, le=1000.0, description="on-off-on within this = one vehicle")
    stuck_on_s: float = Field(default=120.0, gt=0.0, le=DAY_S, description="occupied longer than this: stuck on")
    silent_s: float = Field(default=600.0, gt=0.0, le=DAY_S,
                            description="no actuation this long while others are active")
    silent_abs_s: float | None = Field(default=None, gt=0.0, le=DAY_S,
                                       description="no actuation this long, whatever others do")
    max_skew_s: float = Field(default=2.0, gt=0.0, le=DAY_S,
                              description="reject on times farther than this from the clock")
    chatter_fault_count: int = Field(default=10, ge=0, le=1_000_000,
                                     description="this many bounces merged within chatter_window_s: fault "
                                     "chattering (0: never)")
    chatter_window_s: float = Field(default=60.0, gt=0.0, le=DAY_S, description="the window of chatter_fault_count")


class DeliverySettings(_Group):
    """When calibrations go out (see :mod:`rsu.daemon`).

    A calibration is published as soon as its loop's publisher has a matching subscriber; until then (no router, no
    OBU listening yet, or within ``reconnect_settle_s`` after the router link came back) it is held, and dropped
    with a counter once it has been held longer than ``hold_max_age_s``: the age counts from when the daemon
    accepted its actuation (the RSU clock at that moment), not from the actuation's on time.

    ``reconnect_period_max_s`` caps zenoh's reconnect backoff. ``[zenoh] reconnect_period_max_s`` is the same knob:
    when only that one is given it is honoured; giving both with different values is an error.
    """

    hold_max_age_s: float = Field(default=5.0, ge=0.0, le=600.0)
    reconnect_settle_s: float = Field(default=1.0, ge=0.0, le=60.0)
    reconnect_period_max_s: float = Field(default=1.0, gt=0.0, le=60.0, description="zenoh reconnect retry cap")
    startup_connect_timeout_s: float = Field(default=30.0, ge=0.0, le=3600.0, description="wait for the router")


class RsuSettings(TomlLayeredSettings):
    """Everything the RSU daemon needs. ``loops``: an explicit subset of the RSU's loops (default: all of them)."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, env_nested_delimiter="__", extra="forbid", frozen=True, case_sensitive=False,
        allow_inf_nan=False,
    )

    rsu_id: Id
    road_db: Path | None = Field(default=None, description="road database JSON (default: the bundled corridor)")
    loops: list[Id] | None = Field(default=None, description="at least one loop; unset: all the RSU's loops")
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings, description="mode client or peer (not router)")
    source: SourceSettings = Field(default_factory=SourceSettings)
    hygiene: HygieneSettings = Field(default_factory=HygieneSettings)
    delivery: DeliverySettings = Field(default_factory=DeliverySettings)
    latency_model: Literal["none"] = Field(
        default="none", description="processing latency model: none (sent_at is the real publication time)"
    )
    tick_ms: float = Field(
        default=100.0, gt=0.0, le=1000.0,
        description="main loop period when idle: link checks, held calibrations, status queries (live data and a "
        "replay's due times wake the loop at once)")
    queue_size: int = Field(default=100_000, ge=16, le=10_000_000, description="zenoh feed queue before overflow")
    id_check_s: float = Field(
        default=10.0, ge=0.0, le=3600.0,
        description="ask this RSU's status key this often whether another daemon answers for the same rsu_id "
        "(flag id_conflict, logged); 0: never")

    @field_validator("loops")
    @classmethod
    def _some_loops(cls, loops: list[str] | None) -> list[str] | None:
        if loops is not None and not loops:
            raise ValueError("an empty list: give at least one loop of the RSU, or leave loops out for all of them")
        return loops

    @field_validator("zenoh")
    @classmethod
    def _client_or_peer(cls, zenoh: ZenohSettings) -> ZenohSettings:
        if zenoh.mode not in ("client", "peer"):
            raise ValueError(f"mode {zenoh.mode!r}: the RSU joins the zenoh network as a 'client' or a 'peer' "
                             "(run `cvis router` for a router)")
        return zenoh

    @field_validator("delivery")
    @classmethod
    def _one_reconnect_cap(cls, d: DeliverySettings, info: ValidationInfo) -> DeliverySettings:
        z = info.data.get("zenoh")  # validated before delivery (field order); absent if it was invalid
        name = "reconnect_period_max_s"
        if (isinstance(z, ZenohSettings) and name in z.model_fields_set and name in d.model_fields_set
                and z.reconnect_period_max_s != d.reconnect_period_max_s):
            raise ValueError(
                f"reconnect_period_max_s {d.reconnect_period_max_s:g} but zenoh.reconnect_period_max_s "
                f"{z.reconnect_period_max_s:g}: the same setting, give one of them (or the same value)")
        return d

    def session_settings(self) -> ZenohSettings:
        """The zenoh settings the daemon opens its session with: ``zenoh`` with the reconnect cap of ``delivery``,
        or the one of ``[zenoh]`` when only that one was given (see :class:`DeliverySettings`)."""
        name = "reconnect_period_max_s"
        if name in self.zenoh.model_fields_set and name not in self.delivery.model_fields_set:
            return self.zenoh
        return self.zenoh.model_copy(update={name: self.delivery.reconnect_period_max_s})


_FILE_FIELDS = (("road_db",), ("source", "path"), ("zenoh", "config_file"))


def load_settings(config: Path | None = None, overrides: Mapping[str, Any] | None = None) -> RsuSettings:
    """Settings from CLI ``overrides`` (``None`` values ignored) > ``CVIS_RSU_*`` environment > ``config`` TOML.

    Raises :class:`SettingsError` naming the file (or the environment) and the field of each problem.
    """
    return load_layered(RsuSettings, config, overrides, env_prefix=ENV_PREFIX, file_fields=_FILE_FIELDS)
