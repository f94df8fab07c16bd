"""Keep the cyclic garbage collector's full collections short in long-running daemons.

A daemon builds most of its objects at start-up (the road index, the vehicle profile, the decoder, a replayed CAN
log, subscriptions) and keeps them for its life. CPython's full (generation 2) collection walks every tracked
object: in a load-test worker hosting 50 OBUs that is ~190,000 objects and ~140 ms, a pause in which no CAN frame
is read and no report is sent (measured with ``gc.collect(2)`` after a 60 s run; 1.2 ms once the start-up objects
are frozen). :func:`freeze_startup_heap` moves everything alive now into the permanent generation, so later
collections only walk what the daemon allocated since. Call it once, when start-up is over.
"""

from __future__ import annotations

import gc

__all__ = ["freeze_startup_heap"]


def freeze_startup_heap() -> int:
    """Collect once, then freeze the surviving objects out of later collections. Returns how many were frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
