"""Commands that start processes, stopped by SIGTERM (``kill``, ``timeout``): ``cvis loadtest`` stops every process
it started, removes its temporary directory and exits 143; ``cvis eval paper`` ends its worker pool (before, both
left them running, re-parented to init); ``cvis demo`` stops its daemons and summarises."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

REPO = Path(__file__).resolve().parents[2]


def _reap(proc: subprocess.Popen[str] | subprocess.Popen[bytes]) -> None:
    """Kill ``proc`` if it still runs (a failed test must not leave it behind)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _left_running(children: list[psutil.Process]) -> list[tuple[int, str]]:
    """The children still running 10 s on (pid, command tail); killed, so that none is left behind even when the
    test fails."""
    _, alive = psutil.wait_procs(children, timeout=10.0)
    left = [(p.pid, " ".join(p.cmdline()[-4:])) for p in alive]
    for p in alive:
        p.kill()
    return left


@pytest.mark.slow
def test_sigterm_mid_run_stops_every_child_and_removes_the_work_dir() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "cvis", "loadtest", "--vehicles", "6", "--duration", "30"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 120.0
        assert proc.stdout is not None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "worker processes running" in line:
                break
        text = "".join(lines)
        assert "worker processes running" in text, text
        m = re.search(r"simulated \d+ vehicles for \S+ s in \S+ s: (\S+)/run", text)
        assert m is not None, text
        work_dir = Path(m.group(1))
        assert work_dir.is_dir()
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 4, children  # the router, two RSUs, a worker (and the spawn helpers)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60.0)
        rest = proc.stdout.read()
    finally:
        _reap(proc)
    assert rc == 143  # 128 + SIGTERM, after the cleanup
    said = r"interrupted \(SIGTERM\) at [\d.]+ s of simulated time: every process stopped, no report written"
    assert re.search(said, rest), rest
    assert _left_running(children) == []
    assert not work_dir.exists()


@pytest.mark.slow
def test_sigterm_mid_demo_stops_the_router_the_rsus_and_the_obus() -> None:
    """In its live stage the demo takes SIGTERM as it takes Ctrl-C, by design: stop, summarise what came, go on
    (exit 0); no daemon is left either way."""
    proc = subprocess.Popen([sys.executable, "-m", "cvis", "demo"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    children: list[psutil.Process] = []
    out: list[str] = []
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            out.append(line)
            if not line or "3. The system" in line:
                break
        while time.monotonic() < deadline and len(children) < 7:  # the router, two RSUs, the OBUs
            time.sleep(0.5)
            children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 7, children
        time.sleep(3.0)  # into the live table
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=90.0)
        rc = proc.returncode
    finally:
        _reap(proc)
    assert rc == 0, "".join(out) + rest
    assert "stopped early: summarising what was received" in rest
    assert _left_running(children) == []


@pytest.mark.slow
def test_sigterm_ends_the_worker_pool_of_eval_paper() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "cvis", "eval", "paper", "--workers", "2", "--quiet"], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and len(children) < 3:  # the pool's two workers and the manager
            time.sleep(0.5)
            children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 3, children
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60.0)
    finally:
        _reap(proc)
    assert rc != 0
    assert _left_running(children) == []
