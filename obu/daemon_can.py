"""The OBU daemon's CAN side, opened from its settings: a python-can bus (any interface; a replayed log as its own
bus, :class:`obu.can.replay_bus.ReplayBus`, or onto a ``virtual`` channel fed by a replay feed). Nothing is
started here: the daemon starts its Notifier (unless it polls) and then the feed."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import can

from obu.can.replay_bus import ReplayBus
from obu.can.source import CanSettings, open_bus
from obu.can_feed import FeedError, FeedOpener, LogFeed, log_offset_ns
from obu.settings import ObuSettings

__all__ = ["DaemonError", "open_can"]


class DaemonError(RuntimeError):
    """The daemon cannot start: the message names the setting and the problem."""


def open_can(settings: ObuSettings, filters: list[dict[str, Any]], clock_ns: Callable[[], int],
             feed_opener: FeedOpener) -> tuple[can.BusABC, LogFeed | None]:
    """The bus and the replay feed (None on a live bus; the bus itself with ``replay_via = "bus"``), not started.
    ``filters``: the decoder's ID filters. Raises :class:`DaemonError` naming the setting."""
    cfg = settings.can
    channel = settings.can_channel
    if cfg.log_file is not None and cfg.replay_via == "bus":
        try:
            offset_ns = log_offset_ns(cfg.log_file, cfg.epoch_ns, cfg.lead_s, cfg.file_t0_ns, clock_ns)
            bus = ReplayBus(cfg.log_file, can_filters=filters, offset_ns=offset_ns, realtime=cfg.replay == "realtime",
                            clock_ns=clock_ns, late_after_ns=round(cfg.late_after_s * 1e9))
        except FeedError as exc:
            raise DaemonError(f"can.log_file: {exc}") from None
        return bus, bus
    if cfg.log_file is not None:
        bus_settings = CanSettings(interface="virtual", channel=channel)
    else:
        bus_settings = CanSettings(interface=cfg.interface, channel=channel, bitrate=cfg.bitrate)
    try:
        bus_ = open_bus(bus_settings, can_filters=filters)
    except (can.CanError, OSError, ValueError) as exc:
        raise DaemonError(f"can: cannot open {bus_settings.interface} channel {channel}: {exc}") from None
    if cfg.log_file is None:
        return bus_, None
    try:
        feed = feed_opener(cfg.log_file, channel or f"obu_{settings.vehicle_id}", epoch_ns=cfg.epoch_ns,
                           lead_s=cfg.lead_s, file_t0_ns=cfg.file_t0_ns, realtime=cfg.replay == "realtime",
                           clock_ns=clock_ns)
    except FeedError as exc:
        bus_.shutdown()
        raise DaemonError(f"can.log_file: {exc}") from None
    return bus_, feed
