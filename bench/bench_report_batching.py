"""What putting a turn's position reports together saves the router and a subscriber (:mod:`obu.report_outbox`).

The load test's traffic without the OBUs' work: a router (``cvis.router``'s zenoh router mode), four client
sessions standing for load-test workers, each with 50 position keys published at 10 Hz -- 2,000 reports a second
of ~1 kB, ``POSITION_QOS`` -- and one subscriber on ``cvis/v1/position/**`` standing for the collector, all
processes (spawned) on loopback. Each publisher runs 20 ms turns; it spends ``CVIS_BENCH_BUSY_MS`` (default 5) of
CPU per turn, as a worker's OBUs do, either between its puts (``spread``: one put after each OBU's share, as a
worker did before the outbox) or before putting the turn's reports at once (``together``). Reported: the CPU
share of the router and of the subscriber in each mode, and how many reports the subscriber got. Run:
``python -m bench report_batching`` (``CVIS_BENCH_DURATION=15`` seconds per mode).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from multiprocessing.queues import Queue as MpQueue

import zenoh

from cvis.net import ZenohSettings, zenoh_config
from cvis.pubsub import declare_publisher
from protocol.keys import POSITION_QOS, position_all_selector, position_key

PUBLISHERS = 4
KEYS = 50
TICK_S = 0.02
PAYLOAD = b'{"report":"' + b"x" * 880 + b'"}'


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _router(endpoint: str, run_s: float, out: MpQueue) -> None:
    with zenoh.open(zenoh_config(ZenohSettings(mode="router", listen=[endpoint]))):
        out.put(("ready", 0.0, 0))
        c0 = time.process_time()
        time.sleep(run_s)
        out.put(("router", time.process_time() - c0, 0))


def _spin(cpu_s: float) -> None:
    t0 = time.thread_time()
    while time.thread_time() - t0 < cpu_s:
        pass


def _publisher(endpoint: str, k: int, mode: str, duration_s: float, busy_s: float, out: MpQueue) -> None:
    with zenoh.open(zenoh_config(ZenohSettings(mode="client", connect=[endpoint]))) as session:
        pubs = [declare_publisher(session, position_key(f"s{j % 10}", f"w{k}v{j}"), POSITION_QOS)
                for j in range(KEYS)]
        time.sleep(1.0)
        start = time.monotonic()
        turn = sent = 0
        while time.monotonic() - start < duration_s:
            turn += 1
            due = [p for j, p in enumerate(pubs) if (j + turn) % 5 == 0]  # 10 Hz each at 50 Hz turns
            if mode == "spread":
                for j, p in enumerate(pubs):
                    _spin(busy_s / KEYS)
                    if (j + turn) % 5 == 0:
                        p.put(PAYLOAD)
            else:
                _spin(busy_s)
                for p in due:
                    p.put(PAYLOAD)
            sent += len(due)
            left = start + turn * TICK_S - time.monotonic()
            if left > 0:
                time.sleep(left)
        out.put((f"publisher{k}", 0.0, sent))
        time.sleep(0.5)


def _subscriber(endpoint: str, run_s: float, out: MpQueue) -> None:
    inbox: queue.SimpleQueue[tuple[int, bytes]] = queue.SimpleQueue()
    with zenoh.open(zenoh_config(ZenohSettings(mode="client", connect=[endpoint]))) as session:
        session.declare_subscriber(position_all_selector(),
                                   lambda s: inbox.put((time.time_ns(), s.payload.to_bytes())))
        c0 = time.process_time()
        end = time.monotonic() + run_s
        got = 0
        while time.monotonic() < end:
            time.sleep(0.05)
            while True:
                try:
                    inbox.get_nowait()
                except queue.Empty:
                    break
                got += 1
        out.put(("subscriber", time.process_time() - c0, got))


def measure(mode: str, duration_s: float, busy_s: float) -> dict[str, float]:
    ctx = mp.get_context("spawn")
    out: MpQueue = ctx.Queue()
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    run_s = duration_s + 3.0
    router = ctx.Process(target=_router, args=(endpoint, run_s + 2.0, out))
    router.start()
    if out.get(timeout=30)[0] != "ready":
        raise RuntimeError("router did not start")
    procs = [ctx.Process(target=_subscriber, args=(endpoint, run_s, out))]
    procs += [ctx.Process(target=_publisher, args=(endpoint, k, mode, duration_s, busy_s, out))
              for k in range(PUBLISHERS)]
    for p in procs:
        p.start()
    res = {}
    for _ in range(PUBLISHERS + 2):
        name, cpu_s, n = out.get(timeout=run_s + 60)
        res[name] = (cpu_s, n)
    for p in [*procs, router]:
        p.join(30)
        if p.is_alive():
            p.kill()
    sent = sum(n for name, (_, n) in res.items() if name.startswith("publisher"))
    return {"router_pct": 100 * res["router"][0] / run_s, "subscriber_pct": 100 * res["subscriber"][0] / run_s,
            "sent": float(sent), "received": float(res["subscriber"][1])}


def main() -> None:
    duration_s = float(os.environ.get("CVIS_BENCH_DURATION", "15"))
    busy_ms = float(os.environ.get("CVIS_BENCH_BUSY_MS", "5"))
    if not (1.0 <= duration_s <= 600.0 and 0.0 <= busy_ms <= 18.0):
        raise SystemExit(f"error: CVIS_BENCH_DURATION={duration_s:g} must be in [1, 600], "
                         f"CVIS_BENCH_BUSY_MS={busy_ms:g} in [0, 18]")
    for mode in ("spread", "together"):
        r = measure(mode, duration_s, busy_ms / 1e3)
        print(f"{mode:9s}: router {r['router_pct']:.1f} % CPU, subscriber {r['subscriber_pct']:.1f} % CPU "
              f"({PUBLISHERS} sessions x {KEYS} keys at 10 Hz, {busy_ms:g} ms of work per 20 ms turn; "
              f"{int(r['received'])} of {int(r['sent'])} reports received)")


if __name__ == "__main__":
    main()
