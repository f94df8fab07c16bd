"""Hypothesis strategies for valid protocol messages (every optional field sometimes set, sometimes None)."""

from __future__ import annotations

import base64
import math
from typing import TypeVar

from hypothesis import strategies as st

from protocol import (
    Auth,
    CalibrationMessage,
    DetectionZone,
    DownstreamPoint,
    ErrorEllipse,
    Heartbeat,
    LoopActuation,
    LoopFault,
    PositionFlag,
    PositionReport,
    PositionStatus,
    Provenance,
    Role,
    is_id,
)
from protocol.envelope import INT64_MAX, Envelope
from protocol.ids import FLAG_PATTERN, OFF_MAP_SECTION

T = TypeVar("T")

# Letters, digits, punctuation and non-ASCII letters; is_id drops what the ID rule forbids (leading '@', ...).
_ID_CHARS = st.characters(
    codec="utf-8", exclude_categories=("Cs", "Cc", "Cf", "Zs", "Zl", "Zp", "Co", "Cn"), exclude_characters="/*$#?"
)
ids = st.text(alphabet=_ID_CHARS, min_size=1, max_size=64).filter(is_id)
times_ns = st.integers(min_value=0, max_value=INT64_MAX)
flag_names = st.one_of(st.sampled_from([*LoopFault, *PositionFlag]), st.from_regex(FLAG_PATTERN, fullmatch=True))
flag_tuples = st.lists(flag_names, max_size=6).map(tuple)


def floats(lo: float, hi: float, *, exclude_max: bool = False, exclude_min: bool = False) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, exclude_max=exclude_max, exclude_min=exclude_min)


def opt(strategy: st.SearchStrategy[T]) -> st.SearchStrategy[T | None]:
    return st.one_of(st.none(), strategy)


auths = st.builds(
    Auth,
    key_id=ids,
    alg=st.sampled_from(["ed25519", "hmac-sha256", "ES256"]),
    signature=st.binary(min_size=3, max_size=96).map(lambda b: base64.b64encode(b).decode("ascii")),
)


@st.composite
def envelope_fields(draw: st.DrawFn) -> dict[str, object]:
    return {"sender_id": draw(ids), "seq": draw(times_ns), "sent_at_ns": draw(times_ns), "auth": draw(opt(auths))}


@st.composite
def _actuation_times(draw: st.DrawFn) -> tuple[int, int | None, float | None]:
    on = draw(st.integers(0, INT64_MAX - 4 * 10**12))
    off = draw(opt(st.integers(on, on + 3_600 * 10**9)))
    # occupancy_s must agree with the on and off times when both are known
    occupancy = draw(opt(floats(0.0, 3600.0) if off is None else st.just((off - on) / 1e9)))
    return on, off, occupancy


@st.composite
def loop_actuations(draw: st.DrawFn) -> LoopActuation:
    on, off, occupancy = draw(_actuation_times())
    return LoopActuation(
        **draw(envelope_fields()),
        rsu_id=draw(ids),
        loop_id=draw(ids),
        on_time_ns=on,
        off_time_ns=off,
        occupancy_s=occupancy,
        speed_mps=draw(opt(floats(0.0, 200.0))),
        vehicle_length_m=draw(opt(floats(0.0, 50.0, exclude_min=True))),
        faults=draw(flag_tuples),
    )


downstream_points = st.builds(
    DownstreamPoint, loop_id=ids, section_id=ids, lane_id=ids, distance_m=floats(0.0, 100_000.0, exclude_min=True)
)
zones = st.builds(DetectionZone, start_s_m=floats(0.0, 100_000.0), length_m=floats(0.0, 30.0, exclude_min=True))


@st.composite
def calibrations(draw: st.DrawFn) -> CalibrationMessage:
    on, off, occupancy = draw(_actuation_times())
    return CalibrationMessage(
        **draw(envelope_fields()),
        rsu_id=draw(ids),
        actuate_time_ns=on,
        section_id=draw(ids),
        loop_id=draw(ids),
        lane_id=draw(ids),
        zone=draw(zones),
        downstream=draw(st.lists(downstream_points, max_size=5, unique_by=lambda p: p.loop_id)),
        off_time_ns=off,
        occupancy_s=occupancy,
        speed_mps=draw(opt(floats(0.0, 200.0))),
        vehicle_length_m=draw(opt(floats(0.0, 50.0, exclude_min=True))),
    )


@st.composite
def error_ellipses(draw: st.DrawFn) -> ErrorEllipse:
    a, b = sorted(draw(st.lists(floats(0.0, 1e7), min_size=2, max_size=2)))
    return ErrorEllipse(semi_major_m=b, semi_minor_m=a, orientation_rad=draw(floats(0.0, math.pi, exclude_max=True)))


provenances = st.builds(
    Provenance,
    rsu_id=ids,
    loop_id=ids,
    actuate_time_ns=times_ns,
    distance_since_m=floats(0.0, 1e7),
    time_since_s=floats(0.0, 1e7),
)


@st.composite
def position_reports(draw: st.DrawFn) -> PositionReport:
    section = draw(opt(ids.filter(lambda i: i != OFF_MAP_SECTION)))  # reserved: the key chunk of no section
    lane = draw(opt(ids)) if section is not None else None
    on_map = section is not None
    xy = draw(opt(st.tuples(floats(-1e7, 1e7), floats(-1e7, 1e7))))
    latlon = draw(opt(st.tuples(floats(-90.0, 90.0), floats(-180.0, 180.0))))
    return PositionReport(
        **draw(envelope_fields()),
        vehicle_id=draw(ids),
        t_ns=draw(times_ns),
        status=draw(st.sampled_from(PositionStatus)),
        section_id=section,
        lane_id=lane,
        s_m=draw(opt(floats(0.0, 1e7))) if on_map else None,
        distance_to_stop_line_m=draw(opt(floats(-1e7, 1e7))) if on_map else None,
        lateral_offset_m=draw(opt(floats(-100.0, 100.0))) if lane is not None else None,
        x_m=None if xy is None else xy[0],
        y_m=None if xy is None else xy[1],
        lat_deg=None if latlon is None else latlon[0],
        lon_deg=None if latlon is None else latlon[1],
        heading_rad=draw(opt(floats(-math.pi, math.pi))),
        speed_mps=draw(opt(floats(0.0, 200.0))),
        yaw_rate_rps=draw(opt(floats(-100.0, 100.0))),
        sigma_along_m=draw(opt(floats(0.0, 1e7))),
        sigma_across_m=draw(opt(floats(0.0, 1e7))),
        error_ellipse=draw(opt(error_ellipses())),
        lane_confidence=draw(opt(floats(0.0, 1.0))),
        provenance=draw(opt(provenances)),
        flags=draw(flag_tuples),
    )


@st.composite
def heartbeats(draw: st.DrawFn) -> Heartbeat:
    return Heartbeat(
        **draw(envelope_fields()),
        role=draw(st.one_of(st.sampled_from(Role), ids)),
        uptime_s=draw(floats(0.0, 1e10)),
        counters=draw(st.dictionaries(st.from_regex(FLAG_PATTERN, fullmatch=True), times_ns, max_size=6)),
        flags=draw(flag_tuples),
        software_version=draw(opt(st.text(st.characters(codec="utf-8"), min_size=1, max_size=64))),
    )


messages: st.SearchStrategy[Envelope] = st.one_of(loop_actuations(), calibrations(), position_reports(), heartbeats())
