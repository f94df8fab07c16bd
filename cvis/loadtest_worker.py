"""The OBU worker process of ``cvis loadtest`` (wiring only): up to ``obus_per_worker`` OBU daemons in one process.

:func:`worker_main` runs in a process started with multiprocessing's ``spawn`` context: one zenoh client session,
every hosted :class:`obu.daemon.ObuDaemon` on it, and **one thread** doing all the CAN work: every ``tick_s``
(20 ms) each daemon's :meth:`step` reads its python-can bus (``poll_can``: no Notifier thread) -- every frame now
due --, processes samples and calibrations, publishes reports and serves its queries. No thread per OBU: at 50 Hz
CAN hundreds of threads waking 175 times a second cost more than the OBUs' work. ``can_bus`` is each OBU's bus:

* ``"replay"`` (default): a :class:`obu.can.replay_bus.ReplayBus`, the OBU's log as a python-can bus, paced by the
  clock (``can.replay_via = "bus"``);
* ``"virtual"``: the worker's :class:`obu.can_feed.FeedHub` sends every frame now due from all its OBUs' logs
  (merged in time order) onto each OBU's own python-can ``virtual`` channel, which the OBU reads: the two-hop path
  of ``cvis obu run --can-log``, kept to measure what that hop costs.

A turn that takes longer than ``tick_s`` is an overrun (counted; the next turn starts at once). The loop
statistics go to ``stats_path`` (JSON) at the end. Frames delivered more than ``late_after_s`` after their time are
counted ``feed_late_frames`` in each OBU's status.

A late start (the parent sets ``judge_from_ns``, the time the last process of the run became ready, once it knows
it): the worker notes its OBUs' frame counters (``start_frames_sent`` / ``start_frames_late`` in the statistics, at
``caught_up_ns``) at the first turn after a turn that began after that time and did not overrun, i.e. once the
backlog of the late start is delivered; the report judges the frames from there on (:mod:`cvis.loadtest_report`).

The mid-run state-file writes are at most one a minute per OBU (``state_interval_s``): each is two fsyncs that
stall every OBU of the worker; the final write at the end is kept.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from multiprocessing.context import SpawnContext, SpawnProcess
from multiprocessing.sharedctypes import Synchronized, SynchronizedArray
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from cvis.heap import freeze_startup_heap
from cvis.system import DaemonProcess, ExitInfo, SystemRunError

if TYPE_CHECKING:
    from obu.daemon import ObuDaemon

__all__ = ["ObuSpec", "WorkerProcess", "WorkerSpec", "worker_main"]


@dataclass(frozen=True)
class ObuSpec:
    """One OBU of a worker: its vehicle, CAN log, state file and start hint."""

    vehicle_id: str
    can_log: str
    state_file: str
    section_id: str | None = None
    lane_id: str | None = None


@dataclass(frozen=True)
class WorkerSpec:
    """What a worker runs (picklable: it crosses the spawn boundary)."""

    name: str
    endpoint: str
    road_db: str
    epoch_ns: int
    report_rate_hz: float
    obus: tuple[ObuSpec, ...]
    log_path: str
    max_runtime_s: float
    verbose: bool = False
    tick_s: float = 0.02
    stats_path: str | None = None
    late_after_s: float = 0.05
    state_interval_s: float = 60.0
    can_bus: str = "replay"
    """Each OBU's CAN bus: ``replay`` (its log as a python-can bus) or ``virtual`` (the hub's; module docstring)."""
    zenoh_mode: Literal["client", "peer"] = "client"
    """The worker's session: a client of the router, or a peer (:func:`cvis.collector.client_config`)."""
    profile_path: str | None = None
    """Measurement only: profile the loop (cProfile on this thread's CPU time, ``time.thread_time``) into this file."""


def _say(path: str, text: str) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(text + "\n")


def worker_main(spec: WorkerSpec, judge_from_ns: Synchronized[int] | None = None,
                frames: SynchronizedArray[int] | None = None) -> None:
    """The body of a worker process: open one zenoh session, start every OBU, step them in turn until SIGTERM /
    SIGINT or ``max_runtime_s``, close them (state files written) and the session. ``judge_from_ns``: shared with
    the parent, 0 until a late start is known (module docstring). ``frames``: shared with the parent, the CAN frames
    the OBUs got so far and how many late, written about once a second (the parent's progress line)."""
    import zenoh

    from cvis.collector import client_config
    from cvis.net import ZenohSettings
    from obu.can_feed import FeedHub, HubFeed
    from obu.daemon import ObuDaemon
    from obu.settings import CanFeedSettings, ObuSettings, StartHint, StateSettings, load_resources

    logging.basicConfig(filename=spec.log_path, level=logging.INFO if spec.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    settings = [ObuSettings(
        vehicle_id=o.vehicle_id, road_db=Path(spec.road_db), report_rate_hz=spec.report_rate_hz,
        zenoh=ZenohSettings(mode=spec.zenoh_mode, connect=[spec.endpoint]),
        can=CanFeedSettings(log_file=Path(o.can_log), epoch_ns=spec.epoch_ns,
                            replay_via="bus" if spec.can_bus == "replay" else "virtual",
                            late_after_s=spec.late_after_s),
        start=StartHint(section_id=o.section_id, lane_id=o.lane_id),
        state=StateSettings(path=Path(o.state_file), min_interval_s=spec.state_interval_s)) for o in spec.obus]
    index, profile = load_resources(settings[0], where=spec.name)
    deadline = time.monotonic() + spec.max_runtime_s
    hub = FeedHub(late_after_ns=round(spec.late_after_s * 1e9))
    loop = _LoopStats(spec.tick_s)
    rx_us: list[int] = []
    start_mark: dict[str, int] = {}
    with zenoh.open(client_config(spec.endpoint, spec.zenoh_mode)) as session:
        daemons = [ObuDaemon(s, session, index, profile, feed_opener=hub.open_feed, poll_can=True) for s in settings]
        started: list[ObuDaemon] = []
        try:
            for d in daemons:
                d.start()
                started.append(d)
            freeze_startup_heap()  # the OBUs' start-up objects out of the full collections (cvis.heap)
            feeds = [(d, d.feed if isinstance(d.feed, HubFeed) else None) for d in daemons]
            _say(spec.log_path, f"worker {spec.name} running: {len(daemons)} OBUs ({os.getpid()})")
            profiler = None
            if spec.profile_path is not None:
                import cProfile

                profiler = cProfile.Profile(time.thread_time)
                profiler.enable()
            loop.begin()
            prev_turn: tuple[int, bool] | None = None  # the previous turn's start (UTC ns) and whether it overran
            next_count = 0.0  # when the shared frame counts are written next (monotonic s)
            while not stop.is_set() and time.monotonic() < deadline:
                t0, c0, t0_ns, overruns = time.monotonic(), time.thread_time(), time.time_ns(), loop.overruns
                if frames is not None and t0 >= next_count:
                    totals = _frame_totals(daemons, t0_ns)
                    frames[0], frames[1] = totals["start_frames_sent"], totals["start_frames_late"]
                    next_count = t0 + 1.0
                if (not start_mark and judge_from_ns is not None and judge_from_ns.value and prev_turn is not None
                        and prev_turn[0] >= judge_from_ns.value and not prev_turn[1]):
                    start_mark = _frame_totals(daemons, t0_ns, per_vehicle=True)
                if spec.can_bus == "virtual":
                    hub.pump()
                for d, f in feeds:
                    n = f.take_unread() if f is not None else None
                    d.step(0.0, poll_bus=n is None or n > 0, frames=n, flush=False)
                for d, _ in feeds:  # the turn's reports together: zenoh batches them (obu.report_outbox)
                    d.flush_reports()
                stop.wait(loop.turn(t0, time.monotonic(), time.thread_time() - c0))
                prev_turn = (t0_ns, loop.overruns > overruns)
            loop.end()
            # every hosted OBU's arrival - actuation time of the calibrations it heard (the report's delivery latency)
            rx_us = [ns // 1000 for d in daemons for ns in d.calibration_rx_latencies_ns]
            if profiler is not None and spec.profile_path is not None:
                profiler.disable()
                profiler.dump_stats(spec.profile_path)
        finally:
            for d in started:
                d.close()
            hub.close()
    if spec.stats_path is not None:
        stats = {**loop.as_dict(), **start_mark, "calibration_rx_us": rx_us}
        Path(spec.stats_path).write_text(json.dumps(stats) + "\n", encoding="utf-8")
    _say(spec.log_path, f"worker {spec.name} stopped: {loop.as_dict()}")


def _frame_totals(daemons: list[ObuDaemon], now_ns: int, per_vehicle: bool = False) -> dict[str, Any]:
    """The CAN frames the OBUs got so far and how many of them late (a late start's, :func:`worker_main`);
    ``per_vehicle`` adds them by vehicle (``start_frames_by_vehicle``: vehicle -> [frames, late])."""
    counters = {d.vehicle_id: d.feed.counters for d in daemons if d.feed is not None}
    out: dict[str, Any] = {
        "caught_up_ns": now_ns, "start_frames_sent": sum(c.get("feed_frames_sent", 0) for c in counters.values()),
        "start_frames_late": sum(c.get("feed_late_frames", 0) for c in counters.values())}
    if per_vehicle:
        out["start_frames_by_vehicle"] = {v: [c.get("feed_frames_sent", 0), c.get("feed_late_frames", 0)]
                                          for v, c in counters.items()}
    return out


class _LoopStats:
    """A worker loop's turns: every ``tick_s`` (monotonic clock) the feed and every OBU's step; a turn that takes
    longer than ``tick_s`` is an overrun (the next starts at once, late ticks are not made up)."""

    def __init__(self, tick_s: float) -> None:
        self.tick_s = tick_s
        self.turns = self.overruns = 0
        self.busy_s = self.max_turn_s = 0.0
        self.thread_cpu_s = self.process_cpu_s = 0.0
        self._next: float | None = None
        self._cpu0 = (0.0, 0.0)
        self._t_begin = 0.0
        self.longest: list[tuple[float, float, float]] = []  # (wall ms, thread CPU ms, s since begin), top 10

    def begin(self) -> None:
        """The loop starts: CPU clocks from here (the loop's thread, the whole process with zenoh's threads)."""
        self._cpu0 = (time.thread_time(), time.process_time())
        self._t_begin = time.monotonic()

    def end(self) -> None:
        self.thread_cpu_s = time.thread_time() - self._cpu0[0]
        self.process_cpu_s = time.process_time() - self._cpu0[1]

    def turn(self, t0: float, t1: float, cpu_s: float = math.nan) -> float:
        """Record a turn from ``t0`` to ``t1`` (``cpu_s``: the loop thread's CPU in it); the seconds to wait before
        the next. The ten longest turns are kept with their CPU: a long turn with little CPU was preempted or
        blocked, one with as much CPU had that much work."""
        self.turns += 1
        self.busy_s += t1 - t0
        self.max_turn_s = max(self.max_turn_s, t1 - t0)
        if len(self.longest) < 10 or t1 - t0 > self.longest[-1][0] * 1e-3:
            self.longest.append((round(1e3 * (t1 - t0), 2), round(1e3 * cpu_s, 2), round(t0 - self._t_begin, 2)))
            self.longest.sort(reverse=True)
            del self.longest[10:]
        nxt = (self._next if self._next is not None else t0) + self.tick_s
        if nxt <= t1:
            self.overruns += 1
            nxt = t1
        self._next = nxt
        return nxt - t1

    def as_dict(self) -> dict[str, float | int | list[list[float]]]:
        return {"tick_ms": 1e3 * self.tick_s, "turns": self.turns, "overruns": self.overruns,
                "busy_s": round(self.busy_s, 3), "max_turn_ms": round(1e3 * self.max_turn_s, 2),
                "loop_thread_cpu_s": round(self.thread_cpu_s, 3), "process_cpu_s": round(self.process_cpu_s, 3),
                "longest_turns_ms_cpu_ms_at_s": [list(t) for t in self.longest]}


class WorkerProcess(DaemonProcess):
    """A worker (:func:`worker_main`) as the :class:`~cvis.system.System` sees a daemon: spawn, ready line in its
    log, signals, bounded stop (SIGKILL after the timeout)."""

    def __init__(self, spec: WorkerSpec, ctx: SpawnContext) -> None:
        super().__init__(spec.name, [], Path(spec.log_path), f"worker {spec.name} running")
        self.spec = spec
        self._ctx = ctx
        self.process: SpawnProcess | None = None
        self.judge_from_ns: Synchronized[int] = ctx.Value("q", 0)
        """Set by the parent on a late start: judge the frames from this UTC ns on (module docstring)."""
        self.frames: SynchronizedArray[int] = ctx.Array("q", 2)
        """Written by the worker about once a second: CAN frames its OBUs got so far, and how many late."""
        self._sent_at: float | None = None
        self._sent: int | None = None

    def spawn(self) -> None:
        if self.running:
            raise SystemRunError(f"{self.name}: already running")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log_start = self.log_path.stat().st_size if self.log_path.exists() else 0
        self.expected_down = False
        process = self._ctx.Process(target=worker_main, args=(self.spec, self.judge_from_ns, self.frames),
                                    name=self.name,
                                    daemon=True)
        process.start()  # kept only once started: stop() joins it
        self.process = process
        self.starts += 1

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.is_alive()

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None

    @property
    def exitcode(self) -> int | None:
        return self.process.exitcode if self.process is not None else None

    def is_ready(self) -> bool:
        if self.ready_text in self.log_text():
            return True
        if self.process is not None and not self.process.is_alive():
            raise SystemRunError(f"{self.name} exited with code {self.process.exitcode} before it was ready "
                                 f"(log {self.log_path}):\n{self.tail()}")
        return False

    def send(self, sig: int) -> None:
        self.expected_down = True
        if self.running and self.process is not None and self.process.pid is not None:
            os.kill(self.process.pid, sig)
            self._sent_at = time.monotonic()
            self._sent = sig

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> ExitInfo:
        proc = self.process
        if proc is None:
            return ExitInfo(self.name, None, 0.0, False, signal.Signals(sig).name)
        if proc.is_alive() and self._sent_at is None:
            self.send(sig)
        t0 = self._sent_at if self._sent_at is not None else time.monotonic()
        sent = self._sent if self._sent is not None else sig
        proc.join(max(0.0, timeout_s - (time.monotonic() - t0)))
        killed = proc.is_alive()
        if killed:
            proc.kill()
            proc.join(10.0)
        took_s = time.monotonic() - t0
        self._sent_at = self._sent = None
        self.expected_down = True
        return ExitInfo(self.name, proc.exitcode, took_s, killed, signal.Signals(sent).name)
