"""What the two tests of OBU daemons polling their buses (a load-test worker's loop) share: the two-car platoon
sim run they replay, and what each daemon's counters must show afterwards."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import zenoh

from obu.can_feed import first_frame_t_ns
from obu.daemon import ObuDaemon
from obu.settings import load_resources, load_settings

REPO = Path(__file__).resolve().parents[2]


def simulate_two_car_platoon(out: Path) -> int:
    """Simulate the platoon scenario with two cars (car0, car1) for 8 s into ``out``; the first CAN frame's time,
    ns (the first car departs 4 s into the run)."""
    subprocess.run([sys.executable, "-m", "cvis", "sim", "run", "--scenario", "platoon", "--option", "vehicles=2",
                    "--duration", "8", "--out", str(out), "-q", "--truth-format", "npz"], check=True, cwd=REPO,
                   capture_output=True, timeout=60)
    return first_frame_t_ns(out / "can" / "car0.log")


def check_polled_counters(counters: dict[str, dict[str, int]]) -> None:
    """Every daemon read every frame of its log, in time, and tracked and reported from it."""
    for vid, c in counters.items():
        assert c["feed_frames_sent"] > 500 and c["frames"] == c["feed_frames_sent"], (vid, c)
        assert c["samples"] > 120 and c["reports_published"] >= 30, (vid, c)
        assert c["feed_late_frames"] == 0 and c["can_callback_errors"] == 0, (vid, c)


def replay_bus_daemons(session: zenoh.Session, out: Path, first_ns: int, epoch_ns: int) -> list[ObuDaemon]:
    """car0 and car1 of :func:`simulate_two_car_platoon`'s run as polled OBU daemons on ``session``, each reading its
    log as its python-can bus (``replay_via = "bus"``) from ``epoch_ns``, reporting at 10 Hz (not started)."""
    daemons = []
    for vid in ("car0", "car1"):
        settings = load_settings(None, {"vehicle_id": vid, "report_rate_hz": 10.0, "can": {
            "log_file": str(out / "can" / f"{vid}.log"), "epoch_ns": epoch_ns, "file_t0_ns": first_ns,
            "replay_via": "bus", "late_after_s": 0.5}})
        index, profile = load_resources(settings)
        daemons.append(ObuDaemon(settings, session, index, profile, poll_can=True))
    return daemons
