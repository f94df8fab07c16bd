"""Commands that start processes, stopped by SIGTERM (``kill``, ``timeout``): ``cvis loadtest`` stops every process
it started and removes its temporary directory, ``cvis eval paper`` ends its worker pool (before, they went on
running, re-parented to init)."""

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
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc != 0
    _, alive = psutil.wait_procs(children, timeout=10.0)
    left = [(p.pid, " ".join(p.cmdline()[-4:])) for p in alive]
    for p in alive:  # never leave them behind, even when the test fails
        p.kill()
    assert left == []
    assert not work_dir.exists()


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
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc != 0
    _, alive = psutil.wait_procs(children, timeout=10.0)
    left = [(p.pid, " ".join(p.cmdline()[-4:])) for p in alive]
    for p in alive:
        p.kill()
    assert left == []
