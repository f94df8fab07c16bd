"""The decoded motion sample: the contract between CAN ingestion and the reckoning core.

Vehicle frame: x forward, y left, z up (ISO 8855). Angles in radians, positive counter-clockwise seen from above
(a steering-wheel angle > 0 steers left). Speeds in m/s, signed (negative when reversing) where the CAN signal
carries a sign, else >= 0. ``t_ns`` is the one time base of the OBU: nanoseconds on the clock shared with the RSUs
(the bus receive time of the frame that completed the sample). A field is ``None`` when the vehicle profile gives
no source for it.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Sample flags (bit field).
FLAG_STALE_STEERING = 1 << 0
"""The steering angle is older than the profile's freshness limit (it was held from an earlier frame)."""
FLAG_GAP = 1 << 1
"""The time since the previous sample exceeds the configured gap limit: integration across it is unreliable."""
FLAG_STALE_YAW_RATE = 1 << 2
"""The yaw rate is older than the freshness limit."""
FLAG_TIME_STEP = 1 << 3
"""The time line stepped back before this sample (the receive clock was set back): its time is earlier than the
previous sample's, and everything timed on the old line is void (:class:`obu.can.decoder.FrameDecoder`)."""


@dataclass(frozen=True, slots=True)
class MotionSample:
    """One motion sample in SI units (see the module docstring for frames)."""

    t_ns: int
    wheel_speed_fl_mps: float | None = None
    wheel_speed_fr_mps: float | None = None
    wheel_speed_rl_mps: float | None = None
    wheel_speed_rr_mps: float | None = None
    vehicle_speed_mps: float | None = None
    steering_wheel_angle_rad: float | None = None
    yaw_rate_rps: float | None = None
    flags: int = 0
