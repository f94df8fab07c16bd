"""cvis.heap: start-up objects leave the cyclic collector's walks (checked in a child process: freezing the test
process would keep the suite's own cycles for ever)."""

from __future__ import annotations

import subprocess
import sys

_CHILD = """
import gc
from cvis.heap import freeze_startup_heap
kept = [[i] for i in range(100_000)]   # a daemon's start-up objects (tracked containers)
before = len(gc.get_objects())
frozen = freeze_startup_heap()
after = len(gc.get_objects())
later = [[i] for i in range(1000)]          # allocated once running: still collected as usual
print(before, frozen, after, len(gc.get_objects()) - after)
"""


def test_the_start_up_heap_is_frozen_out_of_later_collections() -> None:
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, check=True, timeout=60)
    before, frozen, after, new = (int(v) for v in out.stdout.split())
    assert before > 100_000 and frozen >= 100_000
    assert after < 1_000  # what the full collections still walk
    assert new >= 1_000
