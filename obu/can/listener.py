"""A python-can Listener that decodes frames into MotionSamples and hands them to a callback.

python-can's Notifier runs every listener in one thread; an exception escaping ``on_message_received`` ends that
thread, and with it delivery to every listener on the bus. :class:`SampleListener` therefore catches every
``Exception`` raised while decoding or inside the callback, counts and logs it, and goes on. (``KeyboardInterrupt``
and ``SystemExit`` are not swallowed.) It also implements ``on_error``, so a bus read error is counted and logged
and the Notifier keeps reading instead of stopping -- after a pause (10 ms, doubling to 1 s while the errors
follow each other, back to 10 ms after a good frame): python-can retries at once, and a bus that keeps failing
(unplugged adapter) would otherwise spin a core. :meth:`SampleListener.record_bus_error` counts without pausing
(a caller that paces itself, e.g. a daemon polling the bus from its main loop).

The callback runs in the Notifier's thread: it must be quick and must not block (hand the sample to a queue).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import can

from obu.can.decoder import FrameDecoder
from obu.can.source import message_t_ns
from obu.sample import MotionSample

__all__ = ["SampleListener"]

logger = logging.getLogger(__name__)

_LOG_FIRST = 10
_LOG_EVERY = 1000


def _should_log(count: int) -> bool:
    return count <= _LOG_FIRST or count % _LOG_EVERY == 0


class SampleListener(can.Listener):
    """Feeds each received frame to ``decoder`` and calls ``on_sample`` with every completed MotionSample.

    ``time_ns`` maps a frame to the OBU time base (default: its bus receive timestamp in ns). Counters:
    ``frames`` (data frames fed), ``ignored`` (error and remote frames), ``decoder_errors``, ``callback_errors``,
    ``bus_errors``; ``last_error`` holds the text of the latest exception.
    """

    def __init__(
        self,
        decoder: FrameDecoder,
        on_sample: Callable[[MotionSample], object],
        *,
        time_ns: Callable[[can.Message], int] = message_t_ns,
        sleep: Callable[[float], object] = time.sleep,
        error_backoff_s: tuple[float, float] = (0.01, 1.0),
    ) -> None:
        self.decoder = decoder
        self.on_sample = on_sample
        self.time_ns = time_ns
        self.frames = 0
        self.ignored = 0
        self.decoder_errors = 0
        self.callback_errors = 0
        self.bus_errors = 0
        self.last_error: str | None = None
        self._sleep = sleep
        self._backoff_s = error_backoff_s
        self._error_streak = 0

    def on_message_received(self, msg: can.Message) -> None:
        try:
            if msg.is_error_frame or msg.is_remote_frame:
                self.ignored += 1
                return
            self.frames += 1
            self._error_streak = 0
            time_ns = self.time_ns
            # message_t_ns written out (the default: a call less a frame)
            t_ns = round(msg.timestamp * 1e9) if time_ns is message_t_ns else time_ns(msg)
            sample = self.decoder.feed(msg.arbitration_id, msg.data, t_ns)
        except Exception as exc:
            self.decoder_errors += 1
            self._record("decoding frame 0x%X failed", exc, self.decoder_errors, msg.arbitration_id)
            return
        if sample is None:
            return
        try:
            self.on_sample(sample)
        except Exception as exc:
            self.callback_errors += 1
            self._record("sample callback failed at t_ns=%d", exc, self.callback_errors, sample.t_ns)

    def on_error(self, exc: Exception) -> None:
        """Called by the Notifier when reading the bus raised: count, log, pause (module docstring), keep the
        Notifier running."""
        self.record_bus_error(exc)
        first, most = self._backoff_s
        self._sleep(min(most, first * 2.0 ** min(self._error_streak, 30)))
        self._error_streak += 1

    def record_bus_error(self, exc: Exception) -> None:
        """Count and log a failed bus read (no pause)."""
        self.bus_errors += 1
        self._record("CAN bus read failed", exc, self.bus_errors)

    def _record(self, what: str, exc: Exception, count: int, *args: object) -> None:
        self.last_error = f"{type(exc).__name__}: {exc}"
        if _should_log(count):
            logger.error(what + " (%d so far): %s", *args, count, self.last_error, exc_info=exc)

    def counters(self) -> dict[str, int]:
        """The listener's and its decoder's counters, merged."""
        return {
            "listener_frames": self.frames,
            "listener_ignored": self.ignored,
            "decoder_errors": self.decoder_errors,
            "callback_errors": self.callback_errors,
            "bus_errors": self.bus_errors,
            **self.decoder.counters,
        }
