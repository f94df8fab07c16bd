"""Instructions per unit of work on the OBU's hot paths, counted by valgrind (cachegrind, no cache simulation).

This VM's wall-clock speed drifts by tens of per cent from one day to the next, and with other work on the cores;
an instruction count does not (repeat runs agree within ~0.5 %, with the hash seed and BLAS threads pinned). Each
figure is ``(I(N) - I(0)) / N``: a child process does the same setup with N = 0 and with N units of work, under
valgrind. Units: a reckoner sample (:meth:`obu.reckoning.ekf.Reckoner.step`, steering and fused yaw sources, the
synthetic drive of :mod:`bench.bench_reckoning`); a CAN frame on the OBU's receive path (the daemon's
:class:`obu.can.replay_bus.ReplayBus` ``recv`` and the listener's decode, a simulated car's log); a position
report (:meth:`obu.tracker.Tracker.report` and :func:`protocol.codec.encode`, a load-test car tracking on the ring,
a report every 100 ms with its samples in between). Needs ``valgrind`` on the PATH (skipped without it).

Run: ``python -m bench instructions`` (a few minutes: valgrind runs Python ~50 times slower).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

WORK = {"reckoning_steering": 20_000, "reckoning_fused": 20_000, "can_frame": 8_000, "report": 300}
WARM_S = 20.0  # the report workload: calibrated and tracking by then
PERIOD_NS = 100_000_000


def _ring_run(out: Path) -> Path:
    """A 3-car, 70 s load scenario on the ring (CAN logs, actuations): the CAN and report workloads' input."""
    from road_db import default_db_path
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex
    from sim.demo_scenario import write_run
    from sim.load_scenario import load_scenario

    index = RoadIndex.build(load_road_db(Path(default_db_path()).with_name("ring.json")))
    write_run(index, load_scenario(index, 1, vehicles=3, duration_s=70.0), out)
    return out


def _reckoning(n: int, mode: str) -> None:
    from bench.bench_reckoning import GEOMETRY, synthetic_samples
    from obu.reckoning.ekf import Reckoner
    from obu.reckoning.types import ReckonerConfig, YawSource

    samples = synthetic_samples(WORK["reckoning_steering"])
    step = Reckoner(GEOMETRY, config=ReckonerConfig(yaw_source=YawSource(mode))).step
    for s in samples[:n]:
        step(s)


def _first_car(run: Path) -> tuple[str, Path]:
    log = sorted((run / "can").glob("*.log"))[0]
    return log.stem, log


def _can_frames(n: int, run: Path) -> None:
    from obu.can.decoder import FrameDecoder
    from obu.can.listener import SampleListener
    from obu.can.source import can_filters_for
    from obu.daemon_can import open_can
    from obu.profile import find_profile
    from obu.settings import CanFeedSettings, ObuSettings

    vid, log = _first_car(run)
    epoch = 1_700_000_000 * 10**9
    settings = ObuSettings(vehicle_id=vid, can=CanFeedSettings(log_file=log, epoch_ns=epoch, replay_via="bus",
                                                               replay="fast", late_after_s=60.0))
    decoder = FrameDecoder(find_profile("cvis_sim_car"))
    samples: list[object] = []
    listener = SampleListener(decoder, samples.append)
    bus, _ = open_can(settings, can_filters_for(decoder), lambda: epoch, None)
    bus.start()  # type: ignore[attr-defined]
    recv, on_message = bus.recv, listener.on_message_received
    try:
        for _ in range(n):
            msg = recv(0.0)
            if msg is None:
                raise SystemExit(f"the log has fewer than {n} frames")
            on_message(msg)
    finally:
        bus.shutdown()


def _reports(n: int, run: Path) -> None:
    from cvis.sim_run import start_hints
    from obu.association import AssociationConfig
    from obu.can.source import iter_log_samples
    from obu.profile import find_profile
    from obu.settings import StartHint, apply_start_pose
    from obu.tracker import Tracker, TrackerConfig
    from protocol.codec import decode_loop_actuation, encode
    from road_db import default_db_path
    from road_db.formats.json import load_road_db
    from road_db.index import RoadIndex
    from rsu.calibration import build_calibration

    index = RoadIndex.build(load_road_db(Path(default_db_path()).with_name("ring.json")))
    profile = find_profile("cvis_sim_car")
    vid, log = _first_car(run)
    h = start_hints(run, index)[vid]
    hint = StartHint(section_id=h.section_id, lane_id=h.lane_id)
    acts = sorted((decode_loop_actuation(line.encode()) for line in
                   (run / "actuations.jsonl").read_text(encoding="utf-8").splitlines()), key=lambda a: a.on_time_ns)
    cals = [build_calibration(index, a, sender_id=a.rsu_id, seq=k, sent_at_ns=a.on_time_ns + 1_000_000)
            for k, a in enumerate(acts)]
    samples = list(iter_log_samples(profile, log))
    cfg = TrackerConfig(association=AssociationConfig(acquire=hint.mode, start_section_id=hint.section_id,
                                                      start_lane_id=hint.lane_id))
    tr = Tracker(index, profile, vehicle_id=vid, config=cfg)
    apply_start_pose(tr, hint, index, samples[0].t_ns)
    warm_end = samples[0].t_ns + round(WARM_S * 1e9)
    nxt = -(-samples[0].t_ns // PERIOD_NS) * PERIOD_NS
    ci = made = 0
    for smp in samples:  # the daemon's order: calibrations due, the report on the grid, then the sample
        while nxt < smp.t_ns:
            while ci < len(cals) and cals[ci].sent_at_ns <= nxt:
                tr.on_calibration(cals[ci], cals[ci].sent_at_ns)
                ci += 1
            if nxt < warm_end or made < n:  # the warm-up's reports in every run, then n more
                encode(tr.report(nxt, seq=made))
                made += nxt >= warm_end
            nxt += PERIOD_NS
        tr.on_sample(smp)
    if made < n:
        raise SystemExit(f"the drive gave only {made} reports after the warm-up, {n} asked")


def child(workload: str, n: int, run: Path | None) -> None:
    if workload.startswith("reckoning_"):
        _reckoning(n, workload.removeprefix("reckoning_"))
    elif workload == "can_frame":
        assert run is not None
        _can_frames(n, run)
    elif workload == "report":
        assert run is not None
        _reports(n, run)
    else:
        raise SystemExit(f"unknown workload {workload!r}")


def _count(workload: str, n: int, run: Path) -> int:
    env = {**os.environ, "PYTHONHASHSEED": "0", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    cmd = ["valgrind", "--tool=cachegrind", "--cache-sim=no", "--cachegrind-out-file=/dev/null", sys.executable,
           "-m", "bench.bench_instructions", workload, str(n), str(run)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800, check=False,
                         cwd=Path(__file__).resolve().parents[1])
    m = re.search(r"I\s+refs:\s+([\d,]+)", out.stderr)
    if out.returncode != 0 or m is None:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {out.returncode}): {out.stderr[-2000:]}")
    return int(m.group(1).replace(",", ""))


def main() -> None:
    if shutil.which("valgrind") is None:
        print("valgrind not found on the PATH: instruction counts skipped")
        return
    with tempfile.TemporaryDirectory(prefix="cvis-bench-instr-") as tmp:
        run = _ring_run(Path(tmp) / "run")
        for workload, n in WORK.items():
            per = (_count(workload, n, run) - _count(workload, 0, run)) / n
            unit = {"can_frame": "frame", "report": "report"}.get(workload, "sample")
            print(f"{workload:20s} {per:10,.0f} instructions per {unit}   (N = {n:,})", flush=True)


if __name__ == "__main__":
    child(sys.argv[1], int(sys.argv[2]), Path(sys.argv[3]) if len(sys.argv) > 3 else None)
