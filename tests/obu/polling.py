"""What the two tests of OBU daemons polling their buses (a load-test worker's loop) share: the two-car platoon
sim run they replay, and what each daemon's counters must show afterwards."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from obu.can_feed import first_frame_t_ns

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
