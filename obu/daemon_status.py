"""What an OBU daemon says about itself (pure): its counters, gathered under one flat set of names, and the flags of
its heartbeat (:meth:`obu.daemon.ObuDaemon.heartbeat`, where each is explained)."""

from __future__ import annotations

import re
from collections.abc import Mapping

from protocol.ids import MAX_FLAGS
from protocol.status import MAX_COUNTERS

__all__ = ["counter_name", "gather_counters", "heartbeat_flags"]


def counter_name(name: str) -> str:
    """A counter name as the heartbeat carries it: lower case, ``[a-z0-9_]``, at most 64 characters."""
    return re.sub(r"[^a-z0-9_]", "_", name.lower())[:64]


def gather_counters(*, daemon: Mapping[str, int], listener: Mapping[str, int], tracker: Mapping[str, int],
                    feed: Mapping[str, int] | None, state: Mapping[str, int] | None) -> dict[str, int]:
    """Every counter under one name: ``frames`` (the listener's frames), the listener's and decoder's as ``can_*``,
    the tracker's (its decisions ``decision_<decision>_<reason>``), the feed's, the state file's, the daemon's own,
    and ``bad_messages`` (the tracker's + bad payloads + key mismatches); non-negative integers, at most
    ``MAX_COUNTERS``."""
    out: dict[str, int] = {}
    can = dict(listener)
    out["frames"] = can.pop("listener_frames")
    for name, value in can.items():
        out[counter_name(f"can_{name}")] = value
    for name, value in tracker.items():
        out[counter_name(f"decision_{name}" if "." in name else name)] = value
    if feed is not None:
        out.update(feed)
    if state is not None:
        out.update(state)
    out.update(daemon)
    out["bad_messages"] = tracker["bad_messages"] + daemon["bad_payloads"] + daemon["key_mismatches"]
    return {k: max(int(v), 0) for k, v in list(out.items())[:MAX_COUNTERS]}


def heartbeat_flags(counters: Mapping[str, int], *, status: str | None, link_up: bool, can_silent: bool,
                    replay_done: bool, listening_all: bool, id_conflict: bool = False) -> tuple[str, ...]:
    """The heartbeat's flags, from the gathered ``counters`` and the daemon's state (at most ``MAX_FLAGS``)."""
    flags: list[str] = []
    if status is not None:
        flags.append(f"status_{status}")
    if not link_up:
        flags.append("no_router")
    if can_silent:
        flags.append("can_silent")
    if replay_done:
        flags.append("replay_done")
    if listening_all:
        flags.append("listening_all")
    if id_conflict:
        flags.append("id_conflict")  # another daemon answers for this vehicle ID: their positions interleave
    if counters.get("feed_bad_lines", 0) or counters.get("feed_read_errors", 0):
        flags.append("can_log_damaged")  # bad lines skipped, or a reader that could not go on
    if counters.get("can_time_outliers", 0):
        flags.append("can_time_outliers")  # frames stamped far ahead of the time line, dropped
    if counters.get("internal_errors", 0):
        flags.append("internal_errors")  # the tracker raised and was restarted (a defect: see the log)
    if counters.get("can_time_steps_back", 0):
        flags.append("can_time_stepped_back")  # the receive clock was set back: the time line restarted
    return tuple(flags[:MAX_FLAGS])
