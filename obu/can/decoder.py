"""CAN frames -> MotionSamples, per a vehicle profile (pure: no I/O, no clock; time comes with each frame).

:class:`FrameDecoder` keeps a dict from arbitration ID to a precompiled plan for the few messages the profile uses,
so the many frames it does not need cost one dict lookup. A needed frame is checked in this order, and dropped and
counted at the first failure:

1. ``wrong_length``: payload length differs from the DBC message length (DLC);
2. ``checksum_errors``: the message's checksum (profile ``messages.X.checksum``) does not match;
3. ``decode_errors``: the decoder raised, or a value is not finite;
4. not matching the profile's ``match`` values (e.g. another OBD-II PID): counted as ``frames_skipped``;
5. ``out_of_order``: older than the last sample (speed message) or than the value already held (other messages).
6. a jump ahead in time: a frame more than ``limits.jump_limit_s`` (at least the gap limit) after the last sample is
   believed only when the next speed frame confirms the new time line: a speed frame is held (no sample) until the
   next one, which either confirms it (``time_jumps``: that next one is emitted, with FLAG_GAP; the held one is not)
   or shows it a lone outlier (``time_outliers``: dropped, the time line unchanged); any other frame that far ahead
   of the last sample is dropped as ``time_outliers``. Without this, one frame stamped an hour ahead would make
   every good frame of that hour ``out_of_order``.
7. a step back in time: a speed frame more than ``limits.jump_limit_s`` before the last sample is held likewise;
   the next speed frame either confirms a new time line (at most that far after the held one and not before it:
   the receive clock was set back, e.g. stepped by NTP; ``time_steps_back``) or shows it a lone outlier
   (``time_outliers``). On a new time line every time held from the old one is forgotten (the other messages'
   last times and held values: the first samples may be flagged stale) and the first sample on it carries
   FLAG_TIME_STEP, for the tracker to restart its time line (:meth:`obu.tracker.Tracker.restart_time_line`).
   Without this, a clock set back by an hour would make every frame of that hour ``out_of_order``. A smaller
   step back (up to the jump limit) drops the frames until the clock has passed its old time. Before the first
   speed sample there is no time line to confirm: another message's frame far behind its last time is taken when
   that last time is itself far ahead of the samples (or no sample was made yet), and a held value far newer than
   a sample is flagged stale.

A frame that passes is counted ``decoded``; a rolling-counter jump is counted in ``counter_errors`` (the frame is
kept). Each value is then checked on its own: a non-zero fault signal (``fault_flagged``, checked first), or
outside the profile's ``valid_range`` or a signal's DBC [min|max] (``out_of_range``); a bad value is dropped, the
frame's other values are kept (each counter counts frames, at most once per frame).

The speed message (``profile.trigger_message``) emits a sample holding the latest other values: steering angle and
yaw rate are kept when older than ``limits.freshness_limit_s`` but flagged stale (``None`` plus the stale flag if
none has arrived yet), other speeds are given only while fresh. A sample more than ``limits.gap_limit_s`` after the
previous one carries FLAG_GAP. If a speed the ``speed_source`` needs is bad, no sample is emitted.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cantools

from obu.can.fastdecode import UnsupportedSignal, extraction_source, finite_sum, motion_sample_twin
from obu.profile import (
    SAMPLE_FIELDS,
    SPEED_SOURCE_FIELDS,
    ProfileError,
    VehicleProfile,
    check_against_dbc,
    load_dbc,
)
from obu.sample import FLAG_GAP, FLAG_STALE_STEERING, FLAG_STALE_YAW_RATE, FLAG_TIME_STEP, MotionSample
from obu.vehicle import VehicleGeometry

__all__ = ["COUNTER_NAMES", "FrameDecoder", "steering_wheel_from_road_wheel"]

COUNTER_NAMES = (
    "frames_seen",
    "frames_skipped",
    "decoded",
    "decode_errors",
    "wrong_length",
    "checksum_errors",
    "counter_errors",
    "out_of_range",
    "fault_flagged",
    "out_of_order",
    "time_outliers",
    "time_jumps",
    "time_steps_back",
    "gaps",
    "samples",
)

_INF = math.inf
_SAMPLE_ATTRS = tuple(f.name for f in dataclasses.fields(MotionSample))


_TWIN = motion_sample_twin(_SAMPLE_ATTRS)


@dataclass(frozen=True, slots=True)
class _SourcePlan:
    field: str  # SignalMap field name
    sample_field: str  # MotionSample attribute
    signals: tuple[str, ...]
    factor: float  # summed DBC value -> SI, sign included
    lo: float  # plausible range of the summed value, DBC unit
    hi: float
    dbc_ranges: tuple[tuple[str, float, float], ...]
    faults: tuple[str, ...]
    road_wheel: bool
    finite: bool = False  # the summed value cannot be inf or NaN (integer signals of bounded scale and offset)


@dataclass(frozen=True, slots=True)
class _MessagePlan:
    name: str
    frame_id: int
    length: int
    checksum: str
    counter_signal: str | None
    counter_modulo: int
    match: tuple[tuple[str, int], ...]
    sources: tuple[_SourcePlan, ...]
    trigger: bool
    needed: frozenset[str]  # sample fields that must be valid to emit a sample (trigger message only)
    wanted: tuple[str, ...]  # the signals the frame is decoded for


@dataclass(frozen=True, slots=True)
class _HeldField:
    sample_field: str
    stale_flag: int  # 0: a speed, given only while fresh


def steering_wheel_from_road_wheel(geometry: VehicleGeometry, road_wheel_angle_rad: float) -> float:
    """Invert ``geometry.road_wheel_angle_rad``: the steering-wheel angle (rad) giving a centre road-wheel angle.

    Assumes ``gamma / ratio(gamma)`` increases with ``gamma`` (true for any sane ratio table); solved by bisection.
    """
    target = abs(road_wheel_angle_rad)
    ratios = [r for _, r in geometry.steering_ratio_table]
    lo, hi = target * min(ratios), target * max(ratios)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if geometry.road_wheel_angle_rad(mid) < target:
            lo = mid
        else:
            hi = mid
    return math.copysign(0.5 * (lo + hi), road_wheel_angle_rad)


class FrameDecoder:
    """Feeds on (arbitration ID, payload, receive time) and emits MotionSamples; see the module docstring.

    ``db`` defaults to the profile's DBC. ``fast`` uses the precompiled extraction of :mod:`obu.can.fastdecode`
    (falling back to cantools for a message it cannot compile); ``fast=False`` always decodes with cantools.
    ``counters`` holds the counts named in ``COUNTER_NAMES``. Not thread-safe: feed it from one thread.

    Each message plan is compiled into one function (:func:`_handler_source`) that takes a frame from its length
    check to the values it holds or the sample it emits, in the order of the module docstring, with the profile's
    signals, ranges and factors written into it: no dict of decoded signals, no loops over the plan.
    """

    def __init__(
        self, profile: VehicleProfile, db: cantools.database.Database | None = None, *, fast: bool = True
    ) -> None:
        self.profile = profile
        self.db = load_dbc(profile) if db is None else db
        problems = check_against_dbc(profile, self.db)
        if problems:
            raise ProfileError(f"profile {profile.name}: " + "; ".join(problems))
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self._held_fields = self._make_held_fields()
        # (value, t_ns) of each held field, by index in _held_fields; written and read by the compiled handlers
        self._held: list[tuple[float, int] | None] = [None] * len(self._held_fields)
        self._freshness_ns = round(profile.limits.freshness_limit_s * 1e9)
        self._gap_ns = round(profile.limits.gap_limit_s * 1e9)
        self._jump_ns = max(round(profile.limits.jump_limit_s * 1e9), self._gap_ns)
        self._clock: list[int | None] = [None]  # the last sample's time, shared by every plan's handler
        self._time_line = [0]  # how many times the time line stepped back (the other plans forget their times)
        self._plans: dict[int, _MessagePlan] = {}
        self._handlers: dict[int, Callable[[bytes | bytearray, int], MotionSample | None]] = {}
        for name in profile.messages:
            plan = self._make_plan(name)
            self._plans[plan.frame_id] = plan
            self._handlers[plan.frame_id] = self._compile(plan, fast)

    @property
    def jump_limit_ns(self) -> int:
        """How far a frame may be from the last sample's time before it is held as a jump or a step back (ns: the
        profile's ``limits.jump_limit_s``, at least its gap limit)."""
        return self._jump_ns

    @property
    def frame_ids(self) -> frozenset[int]:
        """Arbitration IDs the profile needs (for bus-level filters)."""
        return frozenset(self._plans)

    def _make_plan(self, name: str) -> _MessagePlan:
        profile = self.profile
        spec = profile.messages[name]
        message = self.db.get_message_by_name(name)
        sources: list[_SourcePlan] = []
        wanted: list[str] = []
        for fname, src in profile.signals.present().items():
            if src.message != name:
                continue
            lo, hi = src.valid_range if src.valid_range is not None else (-_INF, _INF)
            dbc_ranges = []
            if src.use_dbc_range:
                for sig_name in src.signals:
                    sig = message.get_signal_by_name(sig_name)
                    if sig.minimum is not None and sig.maximum is not None and sig.minimum < sig.maximum:
                        # half a bit of slack: -0.7 decodes as 7 * -0.1 = -0.7000000000000001
                        slack = 0.5 * abs(float(sig.scale))
                        dbc_ranges.append((sig_name, float(sig.minimum) - slack, float(sig.maximum) + slack))
            sources.append(
                _SourcePlan(
                    field=fname,
                    sample_field=SAMPLE_FIELDS[fname],
                    signals=tuple(src.signals),
                    factor=profile.si_factor(fname),
                    lo=lo,
                    hi=hi,
                    dbc_ranges=tuple(dbc_ranges),
                    faults=tuple(src.fault_signals),
                    road_wheel=fname == "road_wheel_angle",
                    finite=finite_sum(message, src.signals),
                )
            )
            wanted += [*src.signals, *src.fault_signals]
        if spec.counter_signal:
            wanted.append(spec.counter_signal)
        wanted += list(spec.match)
        trigger = name == profile.trigger_message
        needed = frozenset(SAMPLE_FIELDS[f] for f in SPEED_SOURCE_FIELDS[profile.speed_source]) if trigger else None
        return _MessagePlan(
            name=name,
            frame_id=message.frame_id,
            length=message.length,
            checksum=spec.checksum,
            counter_signal=spec.counter_signal,
            counter_modulo=spec.counter_modulo,
            match=tuple(spec.match.items()),
            sources=tuple(sources),
            trigger=trigger,
            needed=needed or frozenset(),
            wanted=tuple(dict.fromkeys(wanted)),
        )

    def _compile(self, plan: _MessagePlan, fast: bool) -> Callable[[bytes | bytearray, int], MotionSample | None]:
        message = self.db.get_message_by_name(plan.name)
        var = {sig: f"s{i}" for i, sig in enumerate(plan.wanted)}
        extraction: list[str] | None = None
        env: dict[str, Any] = {}
        if fast:
            try:
                extraction, env = extraction_source(message, plan.wanted, [var[s] for s in plan.wanted],
                                                    signed_zero=False)  # the handler's uses ignore a zero's sign
            except UnsupportedSignal:
                extraction = None
        if extraction is None:
            env = {"_cantools_decode": message.decode, "_names": plan.wanted}
        env.update(
            counters=self.counters, held=self._held, isfinite=math.isfinite, MotionSample=MotionSample,
            _new=object.__new__, SampleTwin=_TWIN,
            sample_clock=self._clock, time_line=self._time_line,
            road_to_steering=steering_wheel_from_road_wheel, geometry=self.profile.geometry,
        )
        src = _handler_source(plan, extraction, var, self._held_fields, self._freshness_ns, self._gap_ns, env,
                              self._jump_ns)
        exec(compile(src, f"<FrameDecoder {plan.name}>", "exec"), env)  # source built from numbers and our names
        handler: Callable[[bytes | bytearray, int], MotionSample | None] = env["make"]()
        return handler

    def _make_held_fields(self) -> tuple[_HeldField, ...]:
        trigger = self.profile.trigger_message
        out = []
        for fname, src in self.profile.signals.present().items():
            if src.message == trigger:
                continue
            flag = 0
            if fname in ("steering_wheel_angle", "road_wheel_angle"):
                flag = FLAG_STALE_STEERING
            elif fname == "yaw_rate":
                flag = FLAG_STALE_YAW_RATE
            out.append(_HeldField(SAMPLE_FIELDS[fname], flag))
        return tuple(out)

    def feed(self, arbitration_id: int, data: bytes | bytearray, t_ns: int) -> MotionSample | None:
        """Process one frame received at ``t_ns`` (ns, the OBU time base); return a sample if it completed one."""
        counters = self.counters
        counters["frames_seen"] += 1
        handler = self._handlers.get(arbitration_id)
        if handler is None:
            counters["frames_skipped"] += 1
            return None
        return handler(data, t_ns)


def _handler_source(
    plan: _MessagePlan,
    extraction: list[str] | None,
    var: dict[str, str],
    held_fields: tuple[_HeldField, ...],
    freshness_ns: int,
    gap_ns: int,
    env: dict[str, Any],
    jump_ns: int | None = None,
) -> str:
    """Python source of ``make()``, which returns the handler of one message plan: ``handler(data, t_ns)``.

    Numbers other than integers (scales, ranges, factors) are put in ``env`` and read by name, so the handler
    computes with exactly the values the plan holds. ``extraction`` is :func:`extraction_source`'s statements, or
    None to decode with cantools (``_cantools_decode`` and ``_names`` in ``env``). The state the plan kept (its last
    time and rolling counter; for the speed message the last sample's time) lives in ``make``'s closure.
    """
    state = "last_sample_t" if plan.trigger else "last_t"
    extra = ", jump_t, back_t, stepped" if plan.trigger else ", line"
    out = ["def make():", f"    {state} = None", "    last_counter = None", "    jump_t = back_t = None",
           "    stepped = False", "    line = 0", "",
           "    def handler(data, t_ns):", f"        nonlocal {state}, last_counter{extra}"]

    def emit(line: str, depth: int = 2) -> None:
        out.append("    " * depth + line)

    def const(name: str, value: object) -> str:
        env[name] = value
        return name

    emit(f"if len(data) != {plan.length}:")
    emit("counters['wrong_length'] += 1", 3)
    emit("return None", 3)
    if plan.checksum != "none":
        if plan.checksum != "toyota":  # unreachable: the profile only names known kinds
            raise ProfileError(f"message {plan.name}: no compiled checksum {plan.checksum!r}")
        fid = plan.frame_id
        base = (fid & 0xFF) + ((fid >> 8) & 0xFF) + ((fid >> 16) & 0xFF) + ((fid >> 24) & 0xFF) + plan.length
        # the same test as checksum.checksum_ok("toyota", ...) for a payload of plan.length bytes
        emit(f"if data[-1] != ({base} + sum(data[:-1])) & 255:" if plan.length >= 2 else "if True:")
        emit("counters['checksum_errors'] += 1", 3)
        emit("return None", 3)
    emit("try:")
    if extraction is not None:
        for line in extraction:
            emit(line, 3)
    else:
        emit("values = _cantools_decode(bytes(data), decode_choices=False, scaling=True)", 3)
    emit("except Exception:")
    emit("counters['decode_errors'] += 1", 3)
    emit("return None", 3)
    if extraction is None:
        for i, sig in enumerate(plan.wanted):
            emit(f"{var[sig]} = values[_names[{i}]]")
    for k, (sig, wanted) in enumerate(plan.match):
        emit(f"if {var[sig]} != {const(f'match{k}', wanted)}:")
        emit("counters['frames_skipped'] += 1", 3)
        emit("return None", 3)
    if jump_ns is not None and plan.trigger:  # a step back in time: a new time line once the next frame confirms it
        emit("if last_sample_t is not None and t_ns < last_sample_t:")
        emit(f"if last_sample_t - t_ns <= {jump_ns}:", 3)
        emit("counters['out_of_order'] += 1", 4)
        emit("return None", 4)
        emit(f"if back_t is None or t_ns < back_t or t_ns - back_t > {jump_ns}:", 3)
        emit("if back_t is not None:", 4)
        emit("counters['time_outliers'] += 1", 5)
        emit("back_t = t_ns", 4)
        emit("return None", 4)
        emit("counters['time_steps_back'] += 1", 3)
        emit("if jump_t is not None:", 3)  # a frame held as a jump ahead on the old line: an outlier after all
        emit("counters['time_outliers'] += 1", 4)
        emit("back_t = jump_t = last_sample_t = sample_clock[0] = None", 3)
        emit("stepped = True", 3)
        emit("time_line[0] += 1", 3)
        emit("for i in range(len(held)):", 3)
        emit("held[i] = None", 4)
        emit("elif back_t is not None:")
        emit("counters['time_outliers'] += 1", 3)
        emit("back_t = None", 3)
    else:
        if jump_ns is not None:  # the speed message's handler set a new time line: the old last time is forgotten
            emit("if line != time_line[0]:")
            emit("line = time_line[0]", 3)
            emit(f"{state} = None", 3)
        emit(f"if {state} is not None and t_ns < {state}:")
        if jump_ns is not None:  # far behind a last time that is itself far ahead of the samples (or before any
            # sample): that last time was the stray one (a clock set back before the first sample), not this frame
            emit("clock_t = sample_clock[0]", 3)
            emit(f"if {state} - t_ns <= {jump_ns} or (clock_t is not None and {state} - clock_t <= {jump_ns}):", 3)
            emit("counters['out_of_order'] += 1", 4)
            emit("return None", 4)
        else:
            emit("counters['out_of_order'] += 1", 3)
            emit("return None", 3)
    if jump_ns is not None and plan.trigger:  # a jump ahead: believed once the next speed frame confirms it
        emit("if jump_t is not None:")
        emit("if t_ns >= jump_t:", 3)
        emit("counters['time_jumps'] += 1", 4)
        emit("jump_t = None", 4)
        emit("else:", 3)
        emit("counters['time_outliers'] += 1", 4)
        emit("jump_t = None", 4)
        emit(f"if t_ns - last_sample_t > {jump_ns}:", 4)
        emit("jump_t = t_ns", 5)
        emit("return None", 5)
        emit(f"elif last_sample_t is not None and t_ns - last_sample_t > {jump_ns}:")
        emit("jump_t = t_ns", 3)
        emit("return None", 3)
    elif jump_ns is not None:  # another message far ahead of the last sample: a lone outlier until shown otherwise
        emit("clock_t = sample_clock[0]")
        emit(f"if clock_t is not None and t_ns - clock_t > {jump_ns}:")
        emit("counters['time_outliers'] += 1", 3)
        emit("return None", 3)
    # values: sum, finite (else a decode error), faults, ranges; g{k} is None when source k's value is bad
    any_faults = any(src.faults for src in plan.sources)
    any_ranges = any(src.lo != -_INF or src.hi != _INF or src.dbc_ranges for src in plan.sources)
    if any_faults:
        emit("faulted = False")
    if any_ranges:
        emit("out_of_range = False")
    for k, src in enumerate(plan.sources):
        emit(f"total = 0.0 + {' + '.join(var[s] for s in src.signals)}")
        if not src.finite:
            emit("if not isfinite(total):")
            emit("counters['decode_errors'] += 1", 3)
            emit("return None", 3)
        checks = []
        if src.lo != -_INF or src.hi != _INF:
            checks.append(f"not {const(f'lo{k}', src.lo)} <= total <= {const(f'hi{k}', src.hi)}")
        for j, (sig, lo, hi) in enumerate(src.dbc_ranges):
            checks.append(f"not {const(f'dlo{k}_{j}', lo)} <= {var[sig]} <= {const(f'dhi{k}_{j}', hi)}")
        keyword = "if"
        if src.faults:
            emit(f"if {' or '.join(var[f] for f in src.faults)}:")
            emit(f"g{k} = None", 3)
            emit("faulted = True", 3)
            keyword = "elif"
        if checks:
            emit(f"{keyword} {' or '.join(checks)}:")
            emit(f"g{k} = None", 3)
            emit("out_of_range = True", 3)
            keyword = "elif"
        value = f"total * {const(f'factor{k}', src.factor)}"
        if src.road_wheel:
            value = f"road_to_steering(geometry, {value})"
        if keyword == "if":
            emit(f"g{k} = {value}")
        else:
            emit("else:")
            emit(f"g{k} = {value}", 3)
    if any_ranges:
        emit("if out_of_range:")
        emit("counters['out_of_range'] += 1", 3)
    if any_faults:
        emit("if faulted:")
        emit("counters['fault_flagged'] += 1", 3)
    emit("counters['decoded'] += 1")
    if not plan.trigger:
        emit("last_t = t_ns")
    if plan.counter_signal is not None:
        emit(f"count = int({var[plan.counter_signal]})")
        emit(f"if last_counter is not None and count != (last_counter + 1) % {plan.counter_modulo}:")
        emit("counters['counter_errors'] += 1", 3)
        emit("last_counter = count")
    by_field = {src.sample_field: f"g{k}" for k, src in enumerate(plan.sources)}
    if not plan.trigger:
        index = {h.sample_field: i for i, h in enumerate(held_fields)}
        for k, src in enumerate(plan.sources):
            emit(f"if g{k} is not None:")
            emit(f"held[{index[src.sample_field]}] = (g{k}, t_ns)", 3)
        emit("return None")
    else:
        missing = [f for f in sorted(plan.needed) if f not in by_field]
        if missing:  # a needed field this message does not carry: never a sample
            emit("return None")
        elif plan.needed:
            emit(f"if {' or '.join(f'{by_field[f]} is None' for f in sorted(plan.needed))}:")
            emit("return None", 3)
        emit("flags = 0")
        fields = dict(by_field)
        for i, h in enumerate(held_fields):
            emit(f"h = held[{i}]")
            name = f"h{i}"
            fields[h.sample_field] = name
            if h.stale_flag:
                emit("if h is None:")
                emit(f"{name} = None", 3)
                emit(f"flags |= {h.stale_flag}", 3)
                emit("else:")
                emit(f"{name} = h[0]", 3)
                # too old, or far newer than the sample (a frame of a time line the speed frames are not on)
                stale = f"t_ns - h[1] > {freshness_ns}" + (f" or h[1] - t_ns > {jump_ns}" if jump_ns is not None
                                                          else "")
                emit(f"if {stale}:", 3)
                emit(f"flags |= {h.stale_flag}", 4)
            else:
                low = f"{-jump_ns} <= " if jump_ns is not None else ""
                emit(f"{name} = h[0] if h is not None and {low}t_ns - h[1] <= {freshness_ns} else None")
        emit(f"if last_sample_t is not None and t_ns - last_sample_t > {gap_ns}:")
        emit(f"flags |= {FLAG_GAP}", 3)
        emit("counters['gaps'] += 1", 3)
        if jump_ns is not None:
            emit("if stepped:")
            emit(f"flags |= {FLAG_TIME_STEP}", 3)
            emit("stepped = False", 3)
        emit("last_sample_t = t_ns")
        emit("sample_clock[0] = t_ns")
        emit("counters['samples'] += 1")
        fields.update(t_ns="t_ns", flags="flags")
        unknown = set(fields) - set(_SAMPLE_ATTRS)
        if unknown:  # unreachable: SAMPLE_FIELDS names MotionSample attributes
            raise ProfileError(f"message {plan.name}: no MotionSample field {sorted(unknown)}")
        emit("sample = _new(SampleTwin)")
        for a in _SAMPLE_ATTRS:
            emit(f"sample.{a} = {fields.get(a, 'None')}")
        emit("sample.__class__ = MotionSample")
        emit("return sample")
    out += ["", "    return handler", ""]
    return "\n".join(out)
