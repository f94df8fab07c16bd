"""The networked system on one machine, for demos, end-to-end tests and load tests (wiring only).

Given a sim run directory (``cvis sim run --out DIR`` or :func:`sim.demo_scenario.write_demo_run`), :class:`System`
starts, as separate processes on loopback (``sys.executable -m cvis ...``, each logging to
``<log_dir>/<name>.log``):

* a router (``cvis router``) on a free port of 127.0.0.1;
* one RSU daemon per RSU of the road database (``cvis rsu run --source sim``), replaying the run's actuations;
* one OBU daemon per simulated vehicle (``cvis obu run --can-log <run>/can/<vehicle>.log``), whose CAN log is
  replayed in real time onto its own python-can ``virtual`` channel, with a start hint (:func:`start_hints`) and a
  state file;

all on one **common epoch** (UTC ns) a few seconds in the future: the run's ``t0_ns`` (sim time 0) is mapped onto
it, so sim time ``t`` happens at wall time ``epoch_ns + (t - t0_ns)`` for every process (:attr:`System.offset_ns`).
A :class:`Collector` (an in-process zenoh client) records every position report and calibration message with its
receive time, and queries every daemon's status at the end. Helpers stop and restart one RSU or the router mid-run.

Every wait is bounded (``timeout_s``), every loop bounded in count and time; a daemon that dies or does not start
raises :class:`SystemRunError` carrying the tail of its log. Shutdown: SIGTERM (or SIGINT), wait, SIGKILL after the
timeout; :meth:`System.close` never leaves a process behind.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Literal

from cvis.collector import PEER_LISTEN, Collector, ReceivedCalibration, ReceivedReport
from cvis.scoring import RunScore, score_run
from cvis.sim_run import SimRun, StartHint, SystemRunError, load_actuations, load_truth, start_hints
from protocol.status import Heartbeat
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex

__all__ = [
    "Collector",
    "DaemonProcess",
    "ExitInfo",
    "ReceivedCalibration",
    "ReceivedReport",
    "SimRun",
    "StartHint",
    "System",
    "SystemConfig",
    "SystemRunError",
    "free_port",
    "load_actuations",
    "load_truth",
    "start_hints",
]

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- processes -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExitInfo:
    """How a daemon ended: its exit code, the seconds from the signal to its exit, and whether it had to be killed."""

    name: str
    returncode: int | None
    took_s: float
    killed: bool
    signal_name: str


class DaemonProcess:
    """One ``python -m cvis ...`` subprocess logging to ``log_path`` (appended to across restarts)."""

    def __init__(self, name: str, args: Sequence[str], log_path: Path, ready_text: str,
                 env: Mapping[str, str] | None = None, python: str = sys.executable) -> None:
        self.name = name
        self.args = list(args)
        self.log_path = log_path
        self.ready_text = ready_text
        self.env = dict(env or {})
        self.python = python
        self.popen: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None
        self._log_start = 0
        self._signalled_at: float | None = None
        self._signal: int | None = None
        self.starts = 0
        self.expected_down = False
        """True once stopped on purpose (an exit then is no failure)."""

    def spawn(self) -> None:
        """Start the process (its previous run, if any, must have ended)."""
        if self.running:
            raise SystemRunError(f"{self.name}: already running")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._close_log()
        self._log = self.log_path.open("ab")
        self._log_start = self._log.tell()
        self._log.write(f"--- start {self.starts + 1}: cvis {' '.join(self.args)}\n".encode())
        self._log.flush()
        self.expected_down = False
        self.popen = subprocess.Popen([self.python, "-m", "cvis", *self.args], stdout=self._log,
                                      stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=REPO,
                                      env={**os.environ, **self.env}, start_new_session=True)
        self.starts += 1

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def log_text(self, since_start: bool = True) -> str:
        try:
            with self.log_path.open("rb") as f:
                if since_start:
                    f.seek(self._log_start)
                return f.read().decode("utf-8", "replace")
        except OSError:
            return ""

    def tail(self, lines: int = 25) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def is_ready(self) -> bool:
        """The ready line is in the log of this run; :class:`SystemRunError` if the process has exited."""
        if self.ready_text in self.log_text():
            return True
        if self.popen is not None and self.popen.poll() is not None:
            raise SystemRunError(f"{self.name} exited with code {self.popen.returncode} before it was ready "
                              f"(log {self.log_path}):\n{self.tail()}")
        return False

    def send(self, sig: int) -> None:
        """Send ``sig`` (if running) and mark the process as stopped on purpose (:attr:`expected_down`)."""
        self.expected_down = True
        if self.popen is not None and self.popen.poll() is None:
            self.popen.send_signal(sig)
            self._signalled_at = time.monotonic()
            self._signal = sig

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> ExitInfo:
        """Send ``sig`` (unless :meth:`send` already did), wait up to ``timeout_s``, then SIGKILL. Idempotent.

        ``took_s`` counts from the signal to the exit."""
        popen = self.popen
        if popen is None:
            return ExitInfo(self.name, None, 0.0, False, signal.Signals(sig).name)
        if popen.poll() is None and self._signalled_at is None:
            self.send(sig)
        t0 = self._signalled_at if self._signalled_at is not None else time.monotonic()
        sent = self._signal if self._signal is not None else sig
        killed = False
        if popen.poll() is None:
            try:
                popen.wait(timeout=max(0.0, timeout_s - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:
                popen.kill()
                killed = True
                popen.wait(timeout=10.0)
        took_s = time.monotonic() - t0
        self._signalled_at = None
        self._signal = None
        self.expected_down = True
        self._close_log()
        return ExitInfo(self.name, popen.returncode, took_s, killed, signal.Signals(sent).name)

    def _close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


def wait_ready(procs: Sequence[DaemonProcess], timeout_s: float, poll_s: float = 0.05) -> None:
    """Wait until every process printed its ready line; :class:`SystemRunError` naming the laggards at the deadline."""
    deadline = time.monotonic() + timeout_s
    pending = list(procs)
    while pending:
        pending = [p for p in pending if not p.is_ready()]
        if not pending:
            return
        if time.monotonic() >= deadline:
            raise SystemRunError(f"not ready within {timeout_s:g} s: " + "; ".join(
                f"{p.name} (log {p.log_path}):\n{p.tail(10)}" for p in pending))
        time.sleep(poll_s)


# --- the system ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SystemConfig:
    """What to run. ``vehicle_ids`` / ``rsu_ids``: a subset (default: every vehicle of the run, every RSU of the
    database). ``lead_s``: the common epoch is this long after the router is up. ``log_dir`` / ``state_dir`` default
    to ``<run>/logs`` and ``<run>/state``. The daemons run in their own sessions (a Ctrl-C at the terminal reaches
    the caller only, which then stops them in order)."""

    run_dir: Path
    road_db: Path | None = None
    vehicle_ids: tuple[str, ...] | None = None
    rsu_ids: tuple[str, ...] | None = None
    lead_s: float | None = None
    """None: 2 s plus 0.6 s per daemon (they start in parallel on a couple of cores)."""
    report_rate_hz: float = 10.0
    start_timeout_s: float = 30.0
    stop_timeout_s: float = 5.0
    log_dir: Path | None = None
    state_dir: Path | None = None
    verbose: bool = False
    env: Mapping[str, str] = field(default_factory=dict)
    zenoh_mode: Literal["client", "peer"] = "client"
    """How the daemons and the collector join: clients of the router (every message takes the router hop), or
    peers that also listen on a free loopback port and, told of each other by the router's gossip, connect directly
    (a calibration goes from its RSU straight to the OBUs' processes)."""


class System:
    """The processes of one run (module docstring). Use as a context manager, or :meth:`start` / :meth:`close`."""

    def __init__(self, config: SystemConfig) -> None:
        self.config = config
        self.run = SimRun.load(config.run_dir)
        self.road_db = config.road_db or default_db_path()
        self.index = RoadIndex.build(load_road_db(self.road_db))
        self.log_dir = config.log_dir or self.run.path / "logs"
        self.state_dir = config.state_dir or self.run.path / "state"
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.vehicle_ids = config.vehicle_ids or self.run.vehicle_ids
        unknown = set(self.vehicle_ids) - set(self.run.vehicle_ids)
        if unknown:
            raise SystemRunError(f"vehicles {sorted(unknown)} have no CAN log in {self.run.path / 'can'}")
        self.rsu_ids = config.rsu_ids or tuple(r.id for r in self.index.db.rsus)
        self.hints = start_hints(self.run.path, self.index)
        self.epoch_ns = 0
        self.router = DaemonProcess("router", ["router", "--listen", self.endpoint], self.log_dir / "router.log",
                                    "listening on", config.env)
        self.rsus: dict[str, DaemonProcess] = {}
        self.obus: dict[str, DaemonProcess] = {}
        self.retired_status: dict[str, list[Heartbeat]] = {}
        """Heartbeats of daemons taken just before they were stopped mid-run (their counters restart at 0)."""
        self.collector: Collector | None = None
        self.late_start_s = 0.0
        """How long after the first CAN frame's time the last daemon was ready (0: in time)."""

    @property
    def offset_ns(self) -> int:
        """Wall (common) clock minus sim clock: a sim time ``t`` happens at ``t + offset_ns``."""
        return self.epoch_ns - self.run.t0_ns

    def sim_s(self, wall_ns: int | None = None) -> float:
        """Seconds of sim time (since the run's ``t0_ns``) at ``wall_ns`` (default now)."""
        return ((time.time_ns() if wall_ns is None else wall_ns) - self.epoch_ns) / 1e9

    def wall_ns(self, sim_s: float) -> int:
        """UTC ns at which sim second ``sim_s`` happens."""
        return self.epoch_ns + round(sim_s * 1e9)

    @property
    def daemons(self) -> list[DaemonProcess]:
        return [*self.rsus.values(), *self.obus.values()]

    # -- start ------------------------------------------------------------------------------------------------------

    def _verbosity(self) -> list[str]:
        return ["-v"] if self.config.verbose else []

    def _zenoh_args(self) -> list[str]:
        """The daemons' zenoh options: connect to the router; as peers also listen (:attr:`SystemConfig.zenoh_mode`)."""
        if self.config.zenoh_mode == "peer":
            return ["--connect", self.endpoint, "--mode", "peer", "--listen", PEER_LISTEN]
        return ["--connect", self.endpoint]

    def _rsu_process(self, rsu_id: str) -> DaemonProcess:
        args = ["rsu", "run", "--rsu-id", rsu_id, "--road-db", str(self.road_db), *self._zenoh_args(),
                "--source", "sim", "--path", str(self.run.path), "--epoch-ns", str(self.epoch_ns),
                *self._verbosity()]
        return DaemonProcess(f"rsu_{rsu_id}" if not rsu_id.startswith("rsu") else rsu_id, args,
                             self.log_dir / f"{rsu_id}.log", f"rsu {rsu_id} running", self.config.env)

    def _obu_process(self, vehicle_id: str) -> DaemonProcess:
        args = ["obu", "run", "--vehicle-id", vehicle_id, "--road-db", str(self.road_db), *self._zenoh_args(),
                "--can-log", str(self.run.can_log(vehicle_id)), "--epoch-ns", str(self.epoch_ns),
                "--rate-hz", f"{self.config.report_rate_hz:g}",
                "--state-file", str(self.state_dir / f"{vehicle_id}.json"), *self._verbosity()]
        hint = self.hints.get(vehicle_id)
        if hint is not None:
            args += ["--start-section", hint.section_id, "--start-lane", hint.lane_id]
        return DaemonProcess(f"obu_{vehicle_id}", args, self.log_dir / f"obu_{vehicle_id}.log",
                             f"obu {vehicle_id} running", self.config.env)

    def _obu_processes(self) -> dict[str, DaemonProcess]:
        """The OBU processes by name, not started: one ``cvis obu run`` per vehicle (a subclass may host several
        OBUs per process, :class:`cvis.loadtest.LoadSystem`)."""
        return {v: self._obu_process(v) for v in self.vehicle_ids}

    def start(self, on_progress: Callable[[str], None] | None = None) -> None:
        """Router, then (common epoch fixed) every RSU and OBU, then the collector; waits until all are ready.

        :class:`SystemRunError` (with the laggard's log) when something does not start within ``start_timeout_s``.
        """
        say = on_progress or (lambda _msg: None)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        try:
            self.router.spawn()
            wait_ready([self.router], self.config.start_timeout_s)
            say(f"router listening on {self.endpoint}")
            n = len(self.rsu_ids) + len(self.vehicle_ids)
            lead_s = self.config.lead_s if self.config.lead_s is not None else 2.0 + 0.6 * n
            self.epoch_ns = time.time_ns() + round(lead_s * 1e9)
            self.rsus = {r: self._rsu_process(r) for r in self.rsu_ids}
            self.obus = self._obu_processes()
            for proc in self.daemons:
                proc.spawn()
            self.collector = Collector(self.endpoint, mode=self.config.zenoh_mode).__enter__()
            wait_ready(self.daemons, self.config.start_timeout_s)
            first_can_ns = self.wall_ns(self.run.first_frame_s)
            late_s = (time.time_ns() - first_can_ns) / 1e9
            self.late_start_s = max(late_s, 0.0)
            say(f"{len(self.rsus)} RSUs and {self.obus_running_text()} running; first CAN frame "
                + (f"{-late_s:.1f} s from now" if late_s < 0 else f"{late_s:.1f} s ago (late start)"))
        except BaseException:
            self.close()
            raise

    def obus_running_text(self) -> str:
        """How the OBU processes are counted in the start-up line (one process per OBU here)."""
        return f"{len(self.obus)} OBUs"

    def __enter__(self) -> System:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- mid-run ----------------------------------------------------------------------------------------------------

    def check_alive(self) -> None:
        """:class:`SystemRunError` naming any daemon (or the router) that exited on its own."""
        for proc in [self.router, *self.daemons]:
            if proc.popen is not None and proc.popen.poll() is not None and not proc.expected_down:
                raise SystemRunError(f"{proc.name} exited with code {proc.popen.returncode} (log {proc.log_path}):\n"
                                  f"{proc.tail()}")

    def _stop(self, proc: DaemonProcess, sig: int) -> ExitInfo:
        return proc.stop(sig, self.config.stop_timeout_s)

    def _restart(self, proc: DaemonProcess) -> None:
        proc.spawn()
        wait_ready([proc], self.config.start_timeout_s)

    def stop_rsu(self, rsu_id: str, sig: int = signal.SIGTERM) -> ExitInfo:
        """Stop one RSU (its status is kept in :attr:`retired_status` first)."""
        proc = self.rsus[rsu_id]
        self._retire("rsu", rsu_id, proc.name)
        return self._stop(proc, sig)

    def start_rsu(self, rsu_id: str) -> None:
        """Start a stopped RSU again, on the same epoch (its replay skips nothing: actuations it missed while down
        are emitted at once and judged by its hygiene, like a detector card's buffer after a reboot)."""
        self._restart(self.rsus[rsu_id])

    def stop_router(self, sig: int = signal.SIGTERM) -> ExitInfo:
        return self._stop(self.router, sig)

    def start_router(self) -> None:
        """Start the router again on the same port (the clients reconnect by themselves)."""
        self._restart(self.router)

    def _retire(self, role: str, daemon_id: str, name: str) -> None:
        if self.collector is not None:
            hb = self.collector.query_status(role, daemon_id, timeout_s=3.0)
            if hb is not None:
                self.retired_status.setdefault(name, []).append(hb)

    def wait_sim(self, sim_s: float, poll: Callable[[], None] | None = None, tick_s: float = 0.1) -> None:
        """Sleep until sim second ``sim_s``, draining the collector and checking the daemons every ``tick_s``."""
        deadline = self.wall_ns(sim_s)
        while (left_s := (deadline - time.time_ns()) / 1e9) > 0:
            time.sleep(min(tick_s, left_s))
            if self.collector is not None:
                self.collector.drain()
            self.check_alive()
            if poll is not None:
                poll()

    # -- end --------------------------------------------------------------------------------------------------------

    def query_all_status(self, timeout_s: float = 5.0) -> dict[str, Heartbeat | None]:
        """Every running daemon's heartbeat by process name (None for one that did not answer)."""
        if self.collector is None:
            raise SystemRunError("System.query_all_status: not started")
        out: dict[str, Heartbeat | None] = {}
        for rsu_id, proc in self.rsus.items():
            out[proc.name] = self.collector.query_status("rsu", rsu_id, timeout_s) if proc.running else None
        for vid, proc in self.obus.items():
            out[proc.name] = self.collector.query_status("obu", vid, timeout_s) if proc.running else None
        return out

    def score(self, final_status: Mapping[str, Heartbeat | None], decided_margin_s: float = 2.5) -> RunScore:
        """Score what the collector got against the run's truth (:func:`cvis.scoring.score_run`); actuations
        later than ``decided_margin_s`` before the end of what was collected are not counted as missed."""
        col = self.collector
        if col is None:
            raise SystemRunError("System.score: not started")
        col.drain()
        last_ns = max((r.received_ns for r in col.reports), default=self.epoch_ns)
        return score_run(
            reports=[(r.received_ns, r.report) for r in col.reports],
            calibrations=[(c.received_ns, c.message) for c in col.calibrations],
            truth={v: t for v, t in load_truth(self.run, self.index).items() if v in self.vehicle_ids},
            actuations=load_actuations(self.run.path), offset_ns=self.offset_ns, t0_ns=self.run.t0_ns,
            final_status=final_status, retired_status=self.retired_status,
            decided_before_ns=last_ns - self.offset_ns - round(decided_margin_s * 1e9))

    def shutdown(self, signals: Mapping[str, int] | None = None) -> dict[str, ExitInfo]:
        """Stop the daemons (``signals[name]``, default SIGTERM), then the collector, then the router."""
        chosen = signals or {}
        out: dict[str, ExitInfo] = {}
        procs = self.daemons
        for proc in procs:  # signal them all first, then wait: they stop in parallel
            proc.send(chosen.get(proc.name, signal.SIGTERM))
        for proc in procs:
            out[proc.name] = proc.stop(chosen.get(proc.name, signal.SIGTERM), self.config.stop_timeout_s)
        if self.collector is not None:
            self.collector.close()
        out[self.router.name] = self._stop(self.router, chosen.get(self.router.name, signal.SIGTERM))
        return out

    def close(self) -> None:
        """Stop everything that still runs (SIGTERM, then SIGKILL after the timeout); idempotent."""
        for proc in self.daemons:
            proc.stop(signal.SIGTERM, self.config.stop_timeout_s)
        if self.collector is not None:
            self.collector.close()
        self.router.stop(signal.SIGTERM, self.config.stop_timeout_s)
