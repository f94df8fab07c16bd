"""``cvis status``: which daemons are on the network and how they are, from their liveliness tokens and heartbeats.

One look, then exit: the liveliness tokens (``cvis/v1/alive/**``) say who is alive, a status query
(``cvis/v1/status/**``, consolidation off, so that two daemons answering for one ID both answer) what each says of
itself (:class:`protocol.status.Heartbeat`: uptime, flags, counters). A daemon alive but not answering within the
timeout is listed too (``no status reply``: busy, or hung); so are two daemons answering for one ID (each row
flagged ``two answer for this id``, whatever the daemons found themselves: :mod:`cvis.id_conflict`).

:func:`gather` is the pure part (tokens and replies in, rows out); :func:`status` the command.
"""

from __future__ import annotations

import json
import sys
import threading
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Annotated

import typer
import zenoh
from rich.console import Console
from rich.table import Table

from cvis.errors import CliError
from cvis.net import DEFAULT_ROUTER_ENDPOINT, ZenohSettings, open_session_retrying
from protocol import keys
from protocol.codec import decode_heartbeat
from protocol.errors import ProtocolError
from protocol.ids import check_id
from protocol.status import Heartbeat

__all__ = ["DaemonRow", "gather", "rows_table", "status"]

TWO_ANSWER = "two answer for this id"
NO_REPLY = "no status reply"
KEY_COUNTERS: dict[str, tuple[str, ...]] = {
    "rsu": ("actuations_seen", "messages_sent", "calibrations_held", "calibrations_expired", "rejected_time_skew"),
    "obu": ("frames", "samples", "calibrations_accepted", "calibrations_rejected", "reports_published",
            "bad_messages"),
}
"""The counters the table shows per role (``--json`` has them all)."""


@dataclass
class DaemonRow:
    """One daemon: its role and ID, its session's zenoh id (None for a token with no reply), its heartbeat."""

    role: str
    daemon_id: str
    zid: str | None = None
    heartbeat: Heartbeat | None = None
    alive: bool = False
    notes: list[str] = field(default_factory=list)


Reply = tuple[str | None, str, bytes]
"""A status reply: the replier's zenoh id (if zenoh says), the key, the payload."""


def gather(alive_keys: Iterable[str], replies: Iterable[Reply]) -> tuple[list[DaemonRow], list[str]]:
    """Rows from the liveliness ``alive_keys`` and the status ``replies`` (replier zenoh id, key, payload), sorted
    by role and ID; and the problems met (a malformed key, an undecodable heartbeat), one line each."""
    problems: list[str] = []
    alive: set[tuple[str, str]] = set()
    for key in alive_keys:
        try:
            d = keys.parse_alive_key(key)
            alive.add((d.role, d.daemon_id))
        except ProtocolError as exc:
            problems.append(f"{key}: {exc}")
    rows: list[DaemonRow] = []
    for zid, key, payload in replies:
        try:
            role, daemon_id = keys.parse_status_key(key)
            hb = decode_heartbeat(payload)
        except ProtocolError as exc:
            problems.append(f"{key} (session {zid}): {exc}")
            continue
        rows.append(DaemonRow(role, daemon_id, zid, hb, alive=(role, daemon_id) in alive))
    answered = Counter((r.role, r.daemon_id) for r in rows)
    for r in rows:
        if answered[(r.role, r.daemon_id)] > 1:
            r.notes.append(TWO_ANSWER)
    for role, daemon_id in alive - set(answered):
        rows.append(DaemonRow(role, daemon_id, alive=True, notes=[NO_REPLY]))
    rows.sort(key=lambda r: (r.role, r.daemon_id, r.zid or ""))
    return rows, problems


def _uptime(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def rows_table(rows: Sequence[DaemonRow]) -> Table:
    """The rows as a table: role, ID, session (first 8 hex digits), uptime, flags and notes, the role's key
    counters (:data:`KEY_COUNTERS`; others with ``--json``)."""
    table = Table("role", "id", "session", "up", "flags", "counters", title="daemons")
    for r in rows:
        hb = r.heartbeat
        flags = " ".join([*r.notes, *(hb.flags if hb else ())]) or "-"
        counters = "-"
        if hb is not None:
            shown = [f"{name} {hb.counters[name]}" for name in KEY_COUNTERS.get(r.role, ()) if name in hb.counters]
            counters = ", ".join(shown) or f"{len(hb.counters)} counters (--json)"
        table.add_row(r.role, r.daemon_id, (r.zid or "-")[:8], _uptime(hb.uptime_s) if hb else "-", flags, counters)
    return table


def row_json(r: DaemonRow) -> str:
    """One row as a JSON line: role, id, zid, alive, notes, and the heartbeat as on the wire (or null)."""
    return json.dumps({"role": r.role, "id": r.daemon_id, "zid": r.zid, "alive": r.alive, "notes": r.notes,
                       "heartbeat": None if r.heartbeat is None else r.heartbeat.model_dump(mode="json")})


def _ask(session: zenoh.Session, role: str | None, daemon_id: str | None, timeout_s: float
         ) -> tuple[list[str], list[Reply]]:
    if daemon_id is not None:
        alive_sel = keys.alive_key(role or "*", daemon_id) if role else f"{keys.ALIVE.root}/*/{daemon_id}"
        status_sel = keys.status_key(role, daemon_id) if role else f"{keys.STATUS.root}/*/{daemon_id}"
    elif role is not None:
        alive_sel, status_sel = keys.alive_role_selector(role), keys.status_role_selector(role)
    else:
        alive_sel, status_sel = keys.alive_all_selector(), keys.status_all_selector()
    alive = [str(rep.ok.key_expr) for rep in session.liveliness().get(alive_sel, timeout=timeout_s)
             if rep.ok is not None]
    replies: list[Reply] = []
    for rep in session.get(status_sel, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                           timeout=timeout_s):
        if rep.ok is not None:
            rid = rep.replier_id
            replies.append((None if rid is None else str(rid.zid), str(rep.ok.key_expr), rep.ok.payload.to_bytes()))
    return alive, replies


def status(
    role: Annotated[str | None, typer.Option("--role", help="only daemons of this role (rsu, obu, ...)")] = None,
    daemon_id: Annotated[str | None, typer.Option("--id", help="only the daemon(s) with this ID")] = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", "-e", help=f"router endpoint (default {DEFAULT_ROUTER_ENDPOINT})")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="one JSON line per daemon, every counter")] = False,
    timeout: Annotated[float, typer.Option("--timeout", min=0.1, max=60.0,
                                           help="seconds to wait for the daemons' replies")] = 2.0,
    connect_timeout: Annotated[float, typer.Option(
        "--connect-timeout", min=0.0, max=3600.0, help="seconds to keep trying to reach the router")] = 10.0,
) -> None:
    """Which daemons are on the network, with their flags and counters (one look, then exit).

    Exit 0 when at least one daemon was found, 1 when none was (or the router cannot be reached), 2 on bad options.
    """
    for name, value in (("--role", role), ("--id", daemon_id)):
        if value is not None:
            try:
                check_id(value, "status key", name.lstrip("-"))
            except ProtocolError as exc:
                raise CliError(f"{name}: {exc}") from None
    settings = ZenohSettings(mode="client", connect=connect or [DEFAULT_ROUTER_ENDPOINT])
    session = open_session_retrying(settings, threading.Event(), connect_timeout)  # ConnectionError: exit 1
    if session is None:
        return
    with session:
        alive, replies = _ask(session, role, daemon_id, timeout)
    rows, problems = gather(alive, replies)
    err = Console(stderr=True)
    for problem in problems:
        err.print(f"bad status: {problem}", markup=False, highlight=False)
    if as_json:
        for r in rows:
            sys.stdout.write(row_json(r) + "\n")
    elif rows:
        Console().print(rows_table(rows))
    if not rows:
        what = (role or "daemon") + ("" if daemon_id is None else f" with id {daemon_id!r}")
        err.print(f"no {what} found on {', '.join(settings.connect)}", markup=False, highlight=False)
        raise typer.Exit(1)
