"""The CPU cost of one hosted OBU, measured apart from real time: a load-test worker's loop
(:mod:`cvis.loadtest_worker`: every :class:`obu.daemon.ObuDaemon` polling its python-can bus -- its log as a
:class:`obu.can.replay_bus.ReplayBus`, or with ``CVIS_BENCH_CAN_BUS=virtual`` a ``virtual`` channel that one
:class:`obu.can_feed.FeedHub` sends onto --, one zenoh session) run as fast as it goes on an injected clock, 20 ms
per turn, over a simulated run of the load-test ring where every car drives for the whole run. The calibrations
the RSUs would send (:func:`rsu.calibration.build_calibration` of every actuation) are put on the session when due,
so the OBUs track as in a load test. Reported: CPU seconds per simulated second per OBU, of the process (zenoh's
threads included) and of the loop's thread alone; the loop's share by part with ``CVIS_BENCH_PROFILE=1`` (cProfile
on the thread's CPU time, which slows it down). ``CVIS_BENCH_TICK_MS`` (default 20) sets the simulated turn;
``CVIS_BENCH_SLEEP_MS`` (default 0) sleeps that long of wall time after each turn, as a paced loop does (on this VM
the same code then costs more: caches and the CPU's state go cold while the process sleeps).

This is what ``cvis loadtest`` spends per hosted OBU, without the wait for the wall clock, so it is robust to other
work sharing the CPU (that work still slows the caches). Run: ``python -m bench loadtest_cost``
(``CVIS_BENCH_OBUS=25``, ``CVIS_BENCH_DURATION=60``, ``CVIS_BENCH_CAN_BUS=replay``, ``CVIS_BENCH_TICK_MS=20``,
``CVIS_BENCH_SLEEP_MS=0``).
"""

from __future__ import annotations

import cProfile
import io
import os
import pstats
import tempfile
import time
from pathlib import Path

import zenoh

from cvis.net import ZenohSettings, zenoh_config
from cvis.sim_run import start_hints
from obu.can_feed import FeedHub, HubFeed
from obu.daemon import ObuDaemon
from obu.settings import CanFeedSettings, ObuSettings, StartHint, load_resources
from protocol.codec import decode_loop_actuation, encode
from protocol.keys import calibration_key
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from sim.demo_scenario import write_run
from sim.load_scenario import load_scenario

RING = Path(default_db_path()).with_name("ring.json")
TICK_NS = 20_000_000


def measure(obus: int, duration_s: float, profile: bool = False, can_bus: str = "replay", tick_ns: int = TICK_NS,
            sleep_s: float = 0.0) -> dict[str, float]:
    index = RoadIndex.build(load_road_db(RING))
    with tempfile.TemporaryDirectory(prefix="cvis-bench-cost-") as tmp:
        run = Path(tmp) / "run"
        write_run(index, load_scenario(index, 1, vehicles=obus, duration_s=duration_s), run)
        hints = start_hints(run, index)
        t0_ns = 1_700_000_000 * 10**9
        epoch = t0_ns  # the injected clock runs on the sim clock itself
        acts = sorted((decode_loop_actuation(line.encode())
                       for line in (run / "actuations.jsonl").read_text(encoding="utf-8").splitlines()),
                      key=lambda a: a.on_time_ns)
        cals = [(a.on_time_ns + 1_000_000, build_calibration(index, a, sender_id=a.rsu_id, seq=k,
                                                             sent_at_ns=a.on_time_ns + 1_000_000))
                for k, a in enumerate(acts)]
        now = [epoch]
        hub = FeedHub(clock_ns=lambda: now[0], late_after_ns=10**12)
        settings = [ObuSettings(vehicle_id=v, road_db=RING, zenoh=ZenohSettings(mode="peer"),
                                can=CanFeedSettings(log_file=run / "can" / f"{v}.log", epoch_ns=epoch,
                                                    replay_via="bus" if can_bus == "replay" else "virtual",
                                                    late_after_s=60.0),
                                start=StartHint(section_id=h.section_id, lane_id=h.lane_id))
                    for v, h in sorted(hints.items())]
        _, profile_ = load_resources(settings[0])
        conf = zenoh_config(ZenohSettings(mode="peer", connect=[], listen=["tcp/127.0.0.1:0"]))
        with zenoh.open(conf) as session:
            daemons = [ObuDaemon(s, session, index, profile_, clock_ns=lambda: now[0],
                                 monotonic_s=lambda: now[0] / 1e9, feed_opener=hub.open_feed, poll_can=True)
                       for s in settings]
            for d in daemons:
                d.start()
            feeds = [(d, d.feed if isinstance(d.feed, HubFeed) else None) for d in daemons]
            end = epoch + round(duration_s * 1e9)
            ci = 0
            prof = cProfile.Profile(time.thread_time) if profile else None
            c0, th0, w0 = time.process_time(), time.thread_time(), time.perf_counter()
            if prof is not None:
                prof.enable()
            while now[0] < end:
                if sleep_s > 0.0:
                    time.sleep(sleep_s)
                now[0] += tick_ns
                sent = 0
                while ci < len(cals) and cals[ci][0] <= now[0]:
                    msg = cals[ci][1]
                    session.put(calibration_key(msg.section_id, msg.loop_id), encode(msg))
                    ci += 1
                    sent += 1
                if sent:
                    time.sleep(0.002)  # let zenoh's callback threads hand them over
                if can_bus == "virtual":
                    hub.pump()
                for d, f in feeds:
                    n = f.take_unread() if f is not None else None
                    d.step(0.0, poll_bus=n is None or n > 0, frames=n, flush=False)
                for d, _ in feeds:  # the turn's reports together: zenoh batches them (obu.report_outbox)
                    d.flush_reports()
            if prof is not None:
                prof.disable()
            c1, th1, w1 = time.process_time(), time.thread_time(), time.perf_counter()
            counters = [d.all_counters() for d in daemons]
            for d in daemons:
                d.close()
            hub.close()
    n = len(daemons)
    out = {"obus": float(n), "sim_s": duration_s, "wall_s": w1 - w0,
           "process_ms_per_sim_s_per_obu": 1e3 * (c1 - c0) / duration_s / n,
           "loop_thread_ms_per_sim_s_per_obu": 1e3 * (th1 - th0) / duration_s / n,
           "accepted": float(sum(c.get("calibrations_accepted", 0) for c in counters)),
           "frames": float(sum(c.get("frames", 0) for c in counters))}
    if prof is not None:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(30)
        print(s.getvalue())
    return out


def main() -> None:
    obus = int(os.environ.get("CVIS_BENCH_OBUS", "25"))
    duration_s = float(os.environ.get("CVIS_BENCH_DURATION", "60"))
    can_bus = os.environ.get("CVIS_BENCH_CAN_BUS", "replay")
    if can_bus not in ("replay", "virtual"):
        raise SystemExit(f"error: CVIS_BENCH_CAN_BUS={can_bus!r}: one of replay, virtual")
    tick_ms = float(os.environ.get("CVIS_BENCH_TICK_MS", "20"))
    sleep_ms = float(os.environ.get("CVIS_BENCH_SLEEP_MS", "0"))
    if not (1.0 <= tick_ms <= 1000.0 and 0.0 <= sleep_ms <= 1000.0):
        raise SystemExit(f"error: CVIS_BENCH_TICK_MS={tick_ms:g} must be in [1, 1000], "
                         f"CVIS_BENCH_SLEEP_MS={sleep_ms:g} in [0, 1000]")
    r = measure(obus, duration_s, profile=os.environ.get("CVIS_BENCH_PROFILE") == "1", can_bus=can_bus,
                tick_ns=round(tick_ms * 1e6), sleep_s=sleep_ms / 1e3)
    print(f"{int(r['obus'])} OBUs on the ring ({can_bus} CAN bus, {tick_ms:g} ms turns, {sleep_ms:g} ms sleeps), "
          f"{r['sim_s']:g} s simulated in "
          f"{r['wall_s']:.1f} s of wall time: "
          f"{r['process_ms_per_sim_s_per_obu']:.2f} ms CPU per simulated s per OBU (process), "
          f"{r['loop_thread_ms_per_sim_s_per_obu']:.2f} ms (the loop's thread); {int(r['frames'])} CAN frames, "
          f"{int(r['accepted'])} calibrations accepted")
    print(f"  projection to 200 OBUs: {0.2 * r['process_ms_per_sim_s_per_obu']:.2f} cores for the workers "
          f"(load average now {' '.join(f'{x:.2f}' for x in os.getloadavg())})")


if __name__ == "__main__":
    main()
