"""``cvis loadtest``: many vehicles through the networked system on loopback (wiring only; the report is
:mod:`cvis.loadtest_report`, the traffic :mod:`sim.load_scenario`, the OBU workers :mod:`cvis.loadtest_worker`,
sweeps :mod:`cvis.loadtest_sweep`).

:func:`run_loadtest` has a **world writer** (:data:`WorldWriter`, default :func:`simulated_world`: the ``load``
scenario simulated by :func:`sim.demo_scenario.write_run`) make a sim run directory and name its road database,
then runs :class:`LoadSystem`: the router and RSU daemons of :class:`cvis.system.System`, and the OBUs hosted in
**worker processes** started with multiprocessing's ``spawn`` context, up to ``obus_per_worker`` per worker (default:
spread over two workers per core), each OBU with its own CAN log replayed through python-can onto its own
``virtual`` channel. The collector (in this process) records every stream. Progress is reported every ``tick_s``;
the run stops by itself at the end of the simulated time. Every loop is bounded in count and time: a worker stops at
``max_runtime_s`` whatever happens, the run loop after ``duration_s + 30 s`` of wall time. CPU and memory of every
process are sampled with psutil; CPU is also taken over the simulated run alone (sim time 0 to the end), which is
what the per-OBU cost (CPU seconds per simulated second per OBU) is computed from.

The common epoch lies :func:`start_lead_s` after the router is up, time for every process (RSUs and workers) to
start. A **late start** (the last process ready after the first CAN frame's time) is reported
(``realtime.late_start_s``) and not held against the OBUs: each worker is told the time the last process became
ready and notes its frame counters once it has caught up from there (:mod:`cvis.loadtest_worker`); the frames
before, and each vehicle's reports computed before, are left out of the real-time verdict (:func:`judge_start`).

Times: ``epoch_ns`` / receive times are UTC ns (the common clock); ``*_s`` seconds.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import multiprocessing
import os
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import psutil

from cvis.loadtest_report import (
    ProcessStats,
    build_report,
    judge_start,
    late_after_ms,
    late_share_pct,
    verdict_text,
)
from cvis.loadtest_worker import ObuSpec, WorkerProcess, WorkerSpec
from cvis.scoring import PositionError, RunScore, latency_stats
from cvis.system import DaemonProcess, ExitInfo, System, SystemConfig, SystemRunError, load_actuations
from cvis.termination import sigterm_raises
from protocol.status import Heartbeat

__all__ = ["CAN_RATE_RANGE_HZ", "LoadSystem", "LoadTestConfig", "LoadTestResult", "PreparedWorld", "Progress",
           "WorldWriter", "default_obus_per_worker", "judge_start", "run_loadtest", "simulated_world", "start_lead_s",
           "verdict_text", "write_json"]

log = logging.getLogger(__name__)

CAN_RATE_RANGE_HZ = (10.0, 100.0)
"""Accepted CAN sample rates of the sim cars (below 10 Hz every sample is a gap for the profile's 0.1 s limit)."""


# --- the system with workers ---------------------------------------------------------------------------------------


class LoadSystem(System):
    """:class:`~cvis.system.System` with the OBUs hosted ``obus_per_worker`` to a worker process
    (:attr:`obus` is keyed by worker name; :attr:`worker_vehicles` says who runs where)."""

    def __init__(self, config: SystemConfig, obus_per_worker: int, max_runtime_s: float,
                 profile_dir: Path | None = None, worker_tick_s: float = 0.02, can_bus: str = "replay") -> None:
        if obus_per_worker < 1:
            raise SystemRunError(f"obus_per_worker must be >= 1, got {obus_per_worker}")
        super().__init__(config)
        self.obus_per_worker = obus_per_worker
        self.max_runtime_s = max_runtime_s
        self.profile_dir = profile_dir
        self.worker_tick_s = worker_tick_s
        self.can_bus = can_bus
        self._ctx = multiprocessing.get_context("spawn")
        vids = list(self.vehicle_ids)
        self.worker_vehicles: dict[str, tuple[str, ...]] = {
            f"worker{k // obus_per_worker:02d}": tuple(vids[k:k + obus_per_worker])
            for k in range(0, len(vids), obus_per_worker)}

    def _obu_processes(self) -> dict[str, DaemonProcess]:
        out: dict[str, DaemonProcess] = {}
        for name, vids in self.worker_vehicles.items():
            obus = []
            for vid in vids:
                hint = self.hints.get(vid)
                obus.append(ObuSpec(vid, str(self.run.can_log(vid)), str(self.state_dir / f"{vid}.json"),
                                    hint.section_id if hint else None, hint.lane_id if hint else None))
            spec = WorkerSpec(name, self.endpoint, str(self.road_db), self.epoch_ns, self.config.report_rate_hz,
                              tuple(obus), str(self.log_dir / f"{name}.log"), self.max_runtime_s, self.config.verbose,
                              tick_s=self.worker_tick_s, late_after_s=late_after_ms(self.worker_tick_s) / 1e3,
                              stats_path=str(self.stats_path(name)), can_bus=self.can_bus,
                              zenoh_mode=self.config.zenoh_mode,
                              profile_path=str(self.profile_dir / f"{name}.prof") if self.profile_dir else None)
            out[name] = WorkerProcess(spec, self._ctx)
        return out

    def obus_running_text(self) -> str:
        n = sum(len(v) for v in self.worker_vehicles.values())
        return f"{n} OBUs in {len(self.obus)} worker process{'es' if len(self.obus) != 1 else ''}"

    def stats_path(self, worker: str) -> Path:
        """Where a worker writes its loop statistics at the end (:mod:`cvis.loadtest_worker`)."""
        return self.log_dir / f"{worker}.stats.json"

    def loop_stats(self) -> dict[str, dict[str, Any]]:
        """Each worker's loop statistics (empty for a worker that wrote none)."""
        out: dict[str, dict[str, Any]] = {}
        for name in self.worker_vehicles:
            try:
                out[name] = json.loads(self.stats_path(name).read_text(encoding="utf-8"))
            except (OSError, ValueError):
                out[name] = {}
        return out

    def live_frames(self) -> tuple[int, int]:
        """CAN frames every worker's OBUs got so far and how many late (as the workers last wrote them)."""
        sent = late = 0
        for w in self.workers:
            sent += w.frames[0]
            late += w.frames[1]
        return sent, late

    @property
    def workers(self) -> list[WorkerProcess]:
        return [p for p in self.obus.values() if isinstance(p, WorkerProcess)]

    def check_alive(self) -> None:
        super().check_alive()
        for w in self.workers:
            if w.process is not None and not w.process.is_alive() and not w.expected_down:
                raise SystemRunError(f"{w.name} exited with code {w.exitcode} (log {w.log_path}):\n{w.tail()}")

    def query_all_status(self, timeout_s: float = 5.0) -> dict[str, Heartbeat | None]:
        """Every RSU's and every hosted OBU's heartbeat (``obu_<vehicle>``; None when it did not answer)."""
        if self.collector is None:
            raise SystemRunError("LoadSystem.query_all_status: not started")
        out: dict[str, Heartbeat | None] = {}
        for rsu_id, proc in self.rsus.items():
            out[proc.name] = self.collector.query_status("rsu", rsu_id, timeout_s) if proc.running else None
        for name, vids in self.worker_vehicles.items():
            alive = self.obus[name].running
            for vid in vids:
                out[f"obu_{vid}"] = self.collector.query_status("obu", vid, timeout_s) if alive else None
        return out

    def pids(self) -> dict[str, int]:
        """Process name -> pid of every running process (the collector is this process)."""
        out = {"collector": os.getpid()}
        for proc in [self.router, *self.rsus.values()]:
            if proc.popen is not None and proc.running:
                out[proc.name] = proc.popen.pid
        for w in self.workers:
            if w.pid is not None and w.running:
                out[w.name] = w.pid
        return out


# --- the run --------------------------------------------------------------------------------------------------------


START_S_PER_PROCESS = 0.9
"""Seconds of start lead per process that must start (each RSU, each worker), measured from spawn to the "running"
line in the logs of ``cvis loadtest --road-db road_db/data/ring.json --vehicles 10 --duration 15`` on 2 cores (10
RSUs and 4 workers, 14 processes spawned at once): with other work on the machine (load average 7) the RSUs were
running 6.2-6.9 s after their spawn, the workers (they import more) 11.2-11.6 s after: 11.6 s / 14 = 0.83 s per
process, rounded up; on a quiet machine 5.2-5.4 s and 6.6-6.8 s (0.49 s per process). The old lead (1 s per worker,
RSUs not counted: 8.5 s there) started 1.0-2.6 s late."""
START_S_PER_OBU = 0.05
"""Seconds of start lead per hosted OBU (each worker starts its OBUs one after the other; there a worker with 3 OBUs
was ready 0.3 s after one with 1, with 4 workers in parallel)."""


def start_lead_s(processes: int, obus: int) -> float:
    """How long after the router is up the common epoch lies: 3 s plus :data:`START_S_PER_PROCESS` for every
    process that must start (RSUs and workers) plus :data:`START_S_PER_OBU` per OBU."""
    return 3.0 + START_S_PER_PROCESS * processes + START_S_PER_OBU * obus


def default_obus_per_worker(vehicles: int, cores: int | None = None) -> int:
    """Two workers per core (at least one OBU, at most 100 per worker)."""
    n_cores = cores if cores is not None else (os.cpu_count() or 1)
    return min(max(1, math.ceil(vehicles / (2 * n_cores))), 100)


@dataclass(frozen=True)
class LoadTestConfig:
    """A load test: ``vehicles`` cars for ``duration_s`` of simulated time (:func:`sim.load_scenario.load_scenario`
    options ``headway_s``, ``seed``, ``lanes``, ``streams``; every CAN message of the sim cars at ``can_rate_hz``,
    50: the profile's own rates), ``obus_per_worker`` OBUs per worker (None: :func:`default_obus_per_worker`),
    position reports at ``report_rate_hz``, files under ``work_dir``."""

    vehicles: int
    duration_s: float
    work_dir: Path
    road_db: Path | None = None
    headway_s: float = 1.0
    seed: int = 0
    obus_per_worker: int | None = None
    report_rate_hz: float = 10.0
    can_rate_hz: float = 50.0
    lanes: tuple[int, ...] | None = None
    streams: str = "auto"
    tick_s: float = 1.0
    """Progress every this many seconds."""
    worker_tick_s: float = 0.02
    """How often a worker steps its OBUs (each reads the CAN frames now due; :mod:`cvis.loadtest_worker`)."""
    can_bus: str = "replay"
    """Each OBU's CAN bus: ``replay`` (its log as a python-can bus) or ``virtual`` (a feeder sends it onto a
    python-can virtual channel): :mod:`cvis.loadtest_worker`."""
    zenoh_mode: Literal["client", "peer"] = "peer"
    """How the processes join zenoh: peers connected to each other directly (the default: in every measured pair
    of runs it fell behind less and took less CPU, README "Where it stands"), or clients of the router
    (:attr:`cvis.system.SystemConfig.zenoh_mode`)."""
    verbose: bool = False
    profile_dir: Path | None = None
    """Measurement only (``bench``): each worker profiles its loop into ``<profile_dir>/<worker>.prof``."""


@dataclass(frozen=True)
class PreparedWorld:
    """What a world writer made: a sim run directory (as :func:`sim.demo_scenario.write_run` writes it) and the
    road database it was simulated on; ``options`` go into the report's config."""

    run_dir: Path
    road_db: Path
    description: str = ""
    """One line on the world (printed after it is written)."""
    options: Mapping[str, Any] = field(default_factory=dict)
    vehicles: int | None = None
    """How many vehicles the world simulated (None: the config's ``vehicles``, as the simulated world does)."""
    equipped: int | None = None
    """How many of them have an OBU, i.e. should get a start hint (None: all ``vehicles``)."""


WorldWriter = Callable[[LoadTestConfig, Path], PreparedWorld]
"""``(config, run_dir) -> PreparedWorld``: writes the world of a load test into ``run_dir`` (``ValueError`` when the
world cannot host the asked traffic). :func:`simulated_world` is the default; a SUMO co-simulation is another."""


def simulated_world(cfg: LoadTestConfig, run_dir: Path) -> PreparedWorld:
    """The ``load`` scenario on ``cfg.road_db`` (default: the bundled corridor), simulated as fast as possible."""
    from road_db import default_db_path
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex
    from sim.demo_scenario import write_run
    from sim.ecu import REALISTIC
    from sim.load_scenario import load_scenario

    lo, hi = CAN_RATE_RANGE_HZ
    if not lo <= cfg.can_rate_hz <= hi:
        raise ValueError(f"CAN rate {cfg.can_rate_hz:g} Hz: must be in [{lo:g}, {hi:g}] Hz")
    road_db = cfg.road_db or default_db_path()
    index = RoadIndex.build(load_road_db(road_db))
    sensors = REALISTIC if cfg.can_rate_hz == 50.0 else REALISTIC.model_copy(
        update={"name": f"realistic_{cfg.can_rate_hz:g}hz", "rate_hz": cfg.can_rate_hz})
    scenario = load_scenario(index, cfg.seed, vehicles=cfg.vehicles, duration_s=cfg.duration_s,
                             headway_s=cfg.headway_s, lanes=list(cfg.lanes) if cfg.lanes is not None else None,
                             streams=cfg.streams, sensors=sensors)
    write_run(index, scenario, run_dir)
    return PreparedWorld(run_dir, road_db, scenario.description,
                         {"road_db_name": index.db.name, "streams": scenario.options.get("streams"),
                          "lanes": scenario.options.get("lanes"), "groups": scenario.options.get("groups", {})})


@dataclass(frozen=True)
class Progress:
    """One progress line: sim seconds elapsed, reports/s received over the last tick, calibrations so far, and how
    the run keeps up: the CAN frames delivered late over the last few seconds (%, None before any frame) and the p99
    lag of the newest report of each vehicle that arrived over the last tick (ms, None when none arrived)."""

    sim_s: float
    duration_s: float
    reports_per_s: float
    reports: int
    calibrations: int
    accepted_reports: int
    late_frames_pct: float | None = None
    report_lag_p99_ms: float | None = None


@dataclass
class LoadTestResult:
    """The report (:func:`cvis.loadtest_report.build_report`), the score, and the data the plots need."""

    report: dict[str, Any]
    score: RunScore
    calibration_latencies_ms: list[float] = field(default_factory=list)
    """Actuation -> collector of every calibration (ms)."""
    obu_calibration_latencies_ms: list[float] = field(default_factory=list)
    """Actuation -> arrival in the OBU's process of every delivery to an OBU (ms)."""
    exits: dict[str, ExitInfo] = field(default_factory=dict)

    @property
    def errors(self) -> list[PositionError]:
        return [e for errs in self.score.errors.values() for e in errs]


class _ProcSampler:
    """Peak RSS and CPU times of processes by name (psutil; a process that is gone keeps its last values), and the
    CPU since :meth:`mark` (the simulated run's start)."""

    def __init__(self) -> None:
        self.procs: dict[str, psutil.Process] = {}
        self.cpu_s: dict[str, float] = {}
        self.rss_mb: dict[str, float] = {}
        self.first_mono: dict[str, float] = {}
        self.mark_cpu_s: dict[str, float] = {}
        self.mark_mono: float | None = None
        self.last_mono: float | None = None

    def sample(self, pids: Mapping[str, int]) -> None:
        now = time.monotonic()
        for name, pid in pids.items():
            try:
                p = self.procs.get(name)
                if p is None or p.pid != pid:
                    p = self.procs[name] = psutil.Process(pid)
                    self.first_mono[name] = now
                t = p.cpu_times()
                self.cpu_s[name] = float(t.user + t.system)
                self.rss_mb[name] = max(self.rss_mb.get(name, 0.0), p.memory_info().rss / 1e6)
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
        self.last_mono = now

    def mark(self) -> None:
        """Take the CPU times sampled last as the start of the measured window."""
        self.mark_cpu_s = dict(self.cpu_s)
        self.mark_mono = self.last_mono

    def stats(self, obus: Mapping[str, int]) -> list[ProcessStats]:
        now = time.monotonic()
        window_s = (self.last_mono - self.mark_mono) if self.mark_mono is not None and self.last_mono else 0.0
        return [ProcessStats(n, p.pid, self.cpu_s.get(n, 0.0), now - self.first_mono[n], self.rss_mb.get(n, 0.0),
                             obus.get(n, 0), self.cpu_s.get(n, 0.0) - self.mark_cpu_s.get(n, 0.0) if n in
                             self.mark_cpu_s else None, window_s)
                for n, p in self.procs.items()]


def _p99_ms(lags_ns: list[int]) -> float | None:
    p99 = latency_stats(lags_ns).p99_ms
    return None if math.isnan(p99) else p99


def run_loadtest(cfg: LoadTestConfig, on_progress: Callable[[Progress], None] | None = None,
                 on_message: Callable[[str], None] | None = None,
                 world: WorldWriter = simulated_world) -> LoadTestResult:
    """Write the world, run, score (module docstring). :class:`SystemRunError` when a process fails;
    ``ValueError`` for a world that cannot be built. SIGTERM (in the main thread) raises
    :class:`cvis.termination.Terminated` and stops every process started, as Ctrl-C does."""
    with sigterm_raises():
        return _run_loadtest(cfg, on_progress, on_message, world)


def _run_loadtest(cfg: LoadTestConfig, on_progress: Callable[[Progress], None] | None,
                  on_message: Callable[[str], None] | None, world: WorldWriter) -> LoadTestResult:
    say = on_message or (lambda _m: None)
    run_dir = cfg.work_dir / "run"
    if world is simulated_world:  # the simulation takes a while (~50 s for hundreds of cars): say so first
        say(f"simulating {cfg.vehicles} vehicles for {cfg.duration_s:g} s on "
            f"{cfg.road_db or 'the bundled corridor'} ...")
    else:
        say(f"writing the world for up to {cfg.vehicles} vehicles with an OBU, {cfg.duration_s:g} s ...")
    t_sim = time.monotonic()
    prepared = world(cfg, run_dir)
    n_vehicles = prepared.vehicles if prepared.vehicles is not None else cfg.vehicles
    n_equipped = prepared.equipped if prepared.equipped is not None else n_vehicles
    say(f"simulated {n_vehicles} vehicles for {cfg.duration_s:g} s in {time.monotonic() - t_sim:.1f} s: "
        f"{prepared.run_dir}")
    if prepared.description:
        say(f"world: {prepared.description}")
    from cvis.sim_run import start_hints
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex

    index = RoadIndex.build(load_road_db(prepared.road_db))
    hinted = tuple(v for v in start_hints(prepared.run_dir, index))
    if len(hinted) < n_equipped:
        say(f"{n_equipped - len(hinted)} vehicles cross no loop within the run: left out")
    if not hinted:
        if n_vehicles == 0:
            raise ValueError(f"no vehicle departed before the end of the run ({cfg.duration_s:g} s of simulated "
                             "time): nothing to load-test (a longer duration, or earlier departures)")
        if n_equipped == 0:
            raise ValueError(f"none of the {n_vehicles} vehicles can have an OBU (all are traffic): nothing to "
                             "load-test")
        raise ValueError("no vehicle crosses a loop within the run: nothing to load-test")
    per_worker = cfg.obus_per_worker or default_obus_per_worker(len(hinted))
    n_workers = -(-len(hinted) // per_worker)
    lead_s = start_lead_s(len(index.db.rsus) + n_workers, len(hinted))
    max_runtime_s = lead_s + cfg.duration_s + 60.0
    system = LoadSystem(SystemConfig(run_dir=prepared.run_dir, road_db=prepared.road_db, vehicle_ids=hinted,
                                     lead_s=lead_s, report_rate_hz=cfg.report_rate_hz, log_dir=cfg.work_dir / "logs",
                                     start_timeout_s=30.0 + 2.0 * n_workers, verbose=cfg.verbose,
                                     zenoh_mode=cfg.zenoh_mode),
                        per_worker, max_runtime_s, cfg.profile_dir, cfg.worker_tick_s, cfg.can_bus)
    sampler = _ProcSampler()
    marked = False
    try:
        system.start(say)
        ready_ns = time.time_ns()  # every process is ready (System.start measured the late start just before)
        if system.late_start_s > 0.0:  # judge the frames from here on (cvis.loadtest_worker)
            ready_ns = system.wall_ns(system.run.first_frame_s) + round(system.late_start_s * 1e9)
            for w in system.workers:
                w.judge_from_ns.value = ready_ns
        sampler.sample(system.pids())
        col = system.collector
        if col is None:
            raise SystemRunError("the collector did not start")
        end_s = system.run.duration_s + 0.5
        wall_deadline = time.monotonic() + lead_s + cfg.duration_s + 30.0
        last_n, last_t = 0, time.monotonic()
        counts: deque[tuple[float, int, int]] = deque()  # (monotonic s, frames, late): the late share's window
        for _ in range(100_000):
            now_s = system.sim_s()
            if now_s >= end_s or time.monotonic() > wall_deadline:
                break
            system.wait_sim(min(max(now_s, 0.0) + cfg.tick_s, end_s) if now_s >= 0.0 else 0.0)
            gc.freeze()  # the collector keeps every report: spare them the full collections (pauses of 100s of ms)
            sampler.sample(system.pids())
            if not marked and system.sim_s() >= 0.0:
                sampler.mark()
                marked = True
            t = time.monotonic()
            n = col.report_count
            if on_progress is not None:
                tracking = sum(1 for r in col.latest.values() if r.status.value == "tracking")
                on_progress(Progress(system.sim_s(), system.run.duration_s, (n - last_n) / max(t - last_t, 1e-3), n,
                                     len(col.calibrations), tracking, late_share_pct(counts, t, system.live_frames()),
                                     _p99_ms(col.take_fresh_lags_ns())))
            last_n, last_t = n, t
        sampler.sample(system.pids())
        procs = sampler.stats({w.name: len(system.worker_vehicles[w.name]) for w in system.workers})
        final = system.query_all_status()
        exits = system.shutdown()
        score = system.score(final)
    finally:
        system.close()
        gc.unfreeze()
    calib = [(c.message.loop_id, c.message.actuate_time_ns) for c in col.calibrations]
    first: dict[tuple[str, int], int] = {}
    for c in col.calibrations:
        key = (c.message.loop_id, c.message.actuate_time_ns)
        first[key] = min(first.get(key, c.received_ns), c.received_ns)
    config = {"vehicles": cfg.vehicles, "obus": len(hinted), "duration_s": cfg.duration_s,
              "headway_s": cfg.headway_s, "seed": cfg.seed, "obus_per_worker": per_worker, "workers": n_workers,
              "rsus": len(system.rsus), "report_rate_hz": cfg.report_rate_hz, "can_rate_hz": cfg.can_rate_hz,
              "worker_tick_s": cfg.worker_tick_s, "can_bus": cfg.can_bus, "zenoh_mode": cfg.zenoh_mode,
              "road_db": str(prepared.road_db), **dict(prepared.options), "run_dir": str(prepared.run_dir)}
    reports = [(r.received_ns, r.report.t_ns, r.report.vehicle_id, r.report.seq) for r in col.reports]
    loops = system.loop_stats()
    report = build_report(config=config, score=score, actuations=load_actuations(prepared.run_dir),
                          calibrations_received=calib, reports=reports, final_status=final, processes=procs,
                          offset_ns=system.offset_ns, worker_loops=loops)
    answered = {hb.daemon_id for hb in final.values() if hb is not None and hb.role == "obu"}
    judge_start(report["realtime"], system.late_start_s, loops, system.worker_vehicles, ready_ns, reports, answered)
    obu_ms = [int(us) / 1e3 for lp in loops.values() for us in lp.get("calibration_rx_us", ())]
    return LoadTestResult(report, score, [(t - k[1]) / 1e6 for k, t in first.items()], obu_ms, exits)


def write_json(report: Mapping[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, sort_keys=False) + "\n", encoding="utf-8")
