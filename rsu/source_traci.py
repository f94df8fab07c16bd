"""The ``traci`` detector source of the RSU daemon: a running SUMO, stepped by this client (:mod:`rsu.sources`)."""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from protocol.errors import ProtocolError
from rsu.detector_files import InputProblem
from rsu.source_base import DetectorSource, SourceError, SourceEvent, checked_actuation

__all__ = ["TraciSource", "import_traci"]

log = logging.getLogger(__name__)


def import_traci() -> Any:
    """The ``traci`` module: installed, or the one eclipse-sumo ships under ``SUMO_HOME/tools``."""
    try:
        import traci
    except ImportError:
        try:
            import sumo
        except ImportError:
            raise SourceError("source kind 'traci' needs SUMO: install the eclipse-sumo extra") from None
        tools = str(Path(sumo.SUMO_HOME) / "tools")
        if tools not in sys.path:
            sys.path.append(tools)
        try:
            import traci
        except ImportError as exc:
            raise SourceError(f"no traci module under {tools}: {exc}") from None
    return traci


class TraciSource(DetectorSource):
    """Induction loops of a running SUMO (``sumo --remote-port``): this client steps the simulation, in real time
    (step k due at ``epoch + k * step``) or as fast as possible, and reads ``getVehicleData`` of each detector
    that maps to one of its loops (:func:`road_db.formats.sumo_xml.sumo_id`). The step length is SUMO's own
    (``simulation.getDeltaT``); step k (sim time ``begin + k * step``) is due at ``epoch + begin + k * step``. Each
    vehicle entering a detector is one actuation: ``on_time_ns = epoch_ns + entry_time - step`` (SUMO reports the
    entry one step late), reported after the step in which it entered (latency <= one step); when its exit becomes
    known, the same actuation again with its off time (an off update, see :mod:`rsu.hygiene`)."""

    kind = "traci"

    def __init__(
        self, host: str, port: int, loop_ids: Sequence[str], *, rsu_id: str,
        realtime: bool = True, epoch_ns: int | None = None, lead_ns: int = 1_000_000_000, speed_trap: bool = False,
    ) -> None:
        super().__init__()
        from road_db.formats.sumo_xml import sumo_id

        self.host, self.port, self.rsu_id = host, port, rsu_id
        self._detectors = {sumo_id(loop_id): loop_id for loop_id in loop_ids}
        self.step_ns = 0
        self.begin_ns = 0
        self.realtime = realtime
        self.epoch_ns = epoch_ns
        self.lead_ns = lead_ns
        self.speed_trap = speed_trap
        self._conn: Any = None
        self._steps = 0
        self._seen: dict[tuple[str, str, float], str] = {}
        """(detector, vehicle, entry time) -> "on" (reported, exit unknown) or "off" (off time reported too)."""
        self._done = False
        self._seq = 0

    def start(self, session: zenoh.Session | None, now_ns: int) -> None:
        traci = import_traci()
        try:
            self._conn = traci.connect(port=self.port, host=self.host, numRetries=50, label=f"rsu-{id(self)}")
        except Exception as exc:  # traci raises FatalTraCIError / OSError
            raise SourceError(f"cannot connect to SUMO at {self.host}:{self.port}: {exc}") from None
        known = set(self._conn.inductionloop.getIDList())
        missing = sorted(set(self._detectors) - known)
        if missing:
            log.warning("SUMO has no induction loop %s of this RSU", ", ".join(missing))
        self._detectors = {d: loop for d, loop in self._detectors.items() if d in known}
        self.step_ns = round(float(self._conn.simulation.getDeltaT()) * 1e9)
        self.begin_ns = round(float(self._conn.simulation.getTime()) * 1e9)
        if self.epoch_ns is None:
            self.epoch_ns = now_ns + self.lead_ns if self.realtime else now_ns

    def next_due_ns(self) -> int | None:
        if self._done or self.epoch_ns is None:
            return None
        return self.epoch_ns + self.begin_ns + (self._steps + 1) * self.step_ns if self.realtime else 0

    @property
    def done(self) -> bool:
        return self._done

    def poll(self, now_ns: int, max_events: int = 1000) -> list[SourceEvent]:
        out: list[SourceEvent] = []
        due = self.next_due_ns()
        while not self._done and due is not None and due <= now_ns and len(out) < max_events:
            out.extend(self._step(now_ns))
            due = self.next_due_ns()
            if not self.realtime:
                break
        return out

    def _step(self, now_ns: int) -> list[SourceEvent]:
        conn = self._conn
        try:
            if conn.simulation.getMinExpectedNumber() <= 0:
                self._done = True
                return []
            conn.simulationStep()
            self._steps += 1
            data = {d: conn.inductionloop.getVehicleData(d) for d in self._detectors}
        except Exception as exc:  # SUMO went away: the source ends, the daemon keeps running
            log.warning("TraCI: SUMO connection lost: %s", exc)
            self._count("source_errors")
            self._done = True
            return []
        assert self.epoch_ns is not None
        out: list[SourceEvent] = []
        for det, vehicles in data.items():
            for veh_id, length_m, entry_s, exit_s, _vtype in vehicles:
                if entry_s < 0:
                    continue
                key = (det, veh_id, entry_s)
                state = self._seen.get(key)
                if state is None or (state == "on" and exit_s >= entry_s):
                    event = self._event(det, length_m, entry_s, exit_s, now_ns)
                    out.append(event)
                    # a vehicle that cannot be an actuation is one problem (not again with its off update)
                    self._seen[key] = "off" if exit_s >= entry_s or event.problem is not None else "on"
        if len(self._seen) > 100_000:
            self._seen = {k: v for k, v in self._seen.items() if v == "on"}  # bounded memory
        return out

    def _event(self, det: str, length_m: float, entry_s: float, exit_s: float, now_ns: int) -> SourceEvent:
        """One actuation (or, with the exit now known, its off update: same on time, with the off time)."""
        assert self.epoch_ns is not None
        # SUMO 1.28 reports entry and exit times one step after the front bumper's crossing (measured against
        # its FCD and instantInductionLoop output): take the step off.
        on = self.epoch_ns + round(entry_s * 1e9) - self.step_ns
        off = max(on, self.epoch_ns + round(exit_s * 1e9) - self.step_ns) if exit_s >= entry_s else None
        where = f"traci:{det}"
        try:
            act = checked_actuation(
                sender_id=f"traci-{self.rsu_id}"[:64], seq=self._seq, sent_at_ns=on, rsu_id=self.rsu_id,
                loop_id=self._detectors[det], on_time_ns=on, off_time_ns=off,
                occupancy_s=None if off is None else (off - on) / 1e9,
                vehicle_length_m=length_m if self.speed_trap and 0.0 < length_m <= 50.0 else None,
            )
        except ProtocolError as exc:
            return SourceEvent(now_ns, where, problem=InputProblem(where, "bad_time", (
                f"vehicle entering at SUMO time {entry_s:g} s, on the epoch {self.epoch_ns}: {exc}")))
        self._seq += 1
        return SourceEvent(now_ns if self.realtime else on, where, actuation=act,
                           wall_ns=None if self.realtime else now_ns)

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception as exc:
                log.debug("TraCI close: %s", exc)
            self._conn = None
