"""FrameDecoder on the real RAV4 log and on frames encoded with the sim car's DBC: values, rates, flags, and every
kind of bad frame counted and dropped while the good data around it survives."""

from __future__ import annotations

import itertools
import math
import statistics
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from obu.can.checksum import apply_checksum
from obu.can.decoder import FrameDecoder, steering_wheel_from_road_wheel
from obu.profile import ProfileError, builtin_profile_path, load_dbc, load_profile
from obu.sample import FLAG_GAP, FLAG_STALE_STEERING, FLAG_STALE_YAW_RATE, FLAG_TIME_STEP, MotionSample

DATA = Path(__file__).parents[2] / ".." / "shared" / "data" / "comma2k19-rav4-i280"
RAV4_LOG = DATA / "can0.log"
needs_rav4 = pytest.mark.skipif(
    not RAV4_LOG.is_file(), reason=f"real RAV4 log absent: {RAV4_LOG} (shared/ must sit beside the repo)"
)

SIM = load_profile(builtin_profile_path("cvis_sim_car"))
OBD = load_profile(builtin_profile_path("cvis_sim_car_obd"))
SIM_DB = load_dbc(SIM)
KMH = 1 / 3.6
MS = 1_000_000  # ns per ms
_COUNTERS: dict[str, int] = {}


def frame(name: str, **values: float) -> tuple[int, bytes]:
    """A sim-car frame encoded with cantools, unset signals 0, rolling counter advanced, checksum applied."""
    message = SIM_DB.get_message_by_name(name)
    full: dict[str, float] = {s.name: 0 for s in message.signals}
    if "COUNTER" in full and "COUNTER" not in values:
        _COUNTERS[name] = (_COUNTERS.get(name, -1) + 1) % 16
        full["COUNTER"] = _COUNTERS[name]
    full.update(values)
    data = message.encode(full, scaling=True)
    if "CHECKSUM" in full:
        data = apply_checksum("toyota", message.frame_id, data)
    return message.frame_id, data


def wheels(kmh: float, **override: float) -> tuple[int, bytes]:
    values = {f"WHEEL_SPEED_{w}": kmh for w in ("FL", "FR", "RL", "RR")}
    values.update(override)
    return frame("WHEEL_SPEEDS", **values)


def feed_all(decoder: FrameDecoder, frames: list[tuple[int, tuple[int, bytes]]]) -> list[MotionSample]:
    out = []
    for t_ns, (fid, data) in frames:
        s = decoder.feed(fid, data, t_ns)
        if s is not None:
            out.append(s)
    return out


def problems(decoder: FrameDecoder) -> dict[str, int]:
    keep = ("frames_seen", "frames_skipped", "decoded", "samples")
    return {k: v for k, v in decoder.counters.items() if k not in keep and v}


# -- the real drive -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rav4_frames() -> list[tuple[int, bytes, int]]:
    with can.LogReader(RAV4_LOG) as reader:
        return [(m.arbitration_id, bytes(m.data), round(m.timestamp * 1e9)) for m in reader]


def _decode(frames: list[tuple[int, bytes, int]], *, fast: bool) -> tuple[list[MotionSample], FrameDecoder]:
    dec = FrameDecoder(load_profile(builtin_profile_path("toyota_rav4_2017")), fast=fast)
    out = [s for fid, data, t in frames if (s := dec.feed(fid, data, t)) is not None]
    return out, dec


@needs_rav4
def test_rav4_log_decodes_into_samples(rav4_frames: list[tuple[int, bytes, int]]) -> None:
    samples, dec = _decode(rav4_frames, fast=True)
    c = dec.counters
    assert len(samples) == 4974 == c["samples"]
    assert c["frames_seen"] == 53_800
    assert c["decoded"] == 3 * 4974 + 2487  # WHEEL_SPEEDS, STEER_ANGLE_SENSOR, KINEMATICS, SPEED
    assert c["frames_skipped"] == 53_800 - c["decoded"]
    assert 0.6 < c["frames_skipped"] / c["frames_seen"] < 0.7
    assert problems(dec) == {}
    duration_s = (samples[-1].t_ns - samples[0].t_ns) / 1e9
    assert 82.0 < (len(samples) - 1) / duration_s < 84.0
    assert all(b.t_ns > a.t_ns for a, b in itertools.pairwise(samples))
    assert sum(1 for s in samples if s.flags) <= 2  # the first sample(s), before steering and yaw arrive
    rear = [0.5 * (s.wheel_speed_rl_mps + s.wheel_speed_rr_mps) for s in samples]  # type: ignore[operator]
    assert 7.5 < min(rear) < 8.5 and 19.5 < max(rear) < 20.5
    steering_deg = [math.degrees(s.steering_wheel_angle_rad) for s in samples if s.steering_wheel_angle_rad is not None]
    assert statistics.median(steering_deg) == pytest.approx(-0.2, abs=0.05)
    assert -4.7 < min(steering_deg) < -4.4 and 2.4 < max(steering_deg) < 2.6
    assert sum(s.vehicle_speed_mps is not None for s in samples) >= 4970
    # the reference speed the profile names
    profile = dec.profile
    assert profile.speed_mps(samples[1000]) == pytest.approx(rear[1000])


@needs_rav4
def test_rav4_fast_path_equals_cantools_path(rav4_frames: list[tuple[int, bytes, int]]) -> None:
    fast, _ = _decode(rav4_frames, fast=True)
    slow, _ = _decode(rav4_frames, fast=False)
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow, strict=True):
        assert a.t_ns == b.t_ns and a.flags == b.flags
        for name in ("wheel_speed_fl_mps", "wheel_speed_rr_mps", "steering_wheel_angle_rad", "yaw_rate_rps"):
            va, vb = getattr(a, name), getattr(b, name)
            assert va == pytest.approx(vb, rel=1e-12, abs=1e-15), name


@needs_rav4
def test_rav4_yaw_rate_sign_matches_ground_truth_heading(rav4_frames: list[tuple[int, bytes, int]]) -> None:
    """Positive YAW_RATE must be a left turn: compare with the heading rate of the ground-truth velocities."""
    samples, _ = _decode(rav4_frames, fast=True)
    gt = np.genfromtxt(DATA / "ground_truth.csv", delimiter=",", names=True)
    heading = np.unwrap(np.arctan2(gt["v_north_mps"], gt["v_east_mps"]))  # ENU: counter-clockwise from east
    gt_rate = np.convolve(np.gradient(heading, gt["t_s"]), np.ones(20) / 20, mode="same")
    t = np.array([s.t_ns / 1e9 for s in samples if s.yaw_rate_rps is not None])
    yaw = np.array([s.yaw_rate_rps for s in samples if s.yaw_rate_rps is not None])
    yaw_1s = np.interp(gt["t_s"], t, np.convolve(yaw, np.ones(83) / 83, mode="same"))
    corr = np.corrcoef(yaw_1s[40:-40], gt_rate[40:-40])[0, 1]
    assert corr > 0.7
    steer = np.array([s.steering_wheel_angle_rad for s in samples if s.steering_wheel_angle_rad is not None])
    t_steer = np.array([s.t_ns / 1e9 for s in samples if s.steering_wheel_angle_rad is not None])
    steer_1s = np.interp(gt["t_s"], t_steer, np.convolve(steer, np.ones(83) / 83, mode="same"))
    assert np.corrcoef(steer_1s[40:-40], gt_rate[40:-40])[0, 1] > 0.6  # steering positive left, too


# -- the sim car ----------------------------------------------------------------------------------------------------


def _sim_second(
    steer_deg: float = 12.3, yaw_dps: float = -4.56, kmh: float = 54.32
) -> list[tuple[int, tuple[int, bytes]]]:
    """1 s of the sim car's bus at the DBC rates: 50 Hz wheel speeds, steering, yaw; 25 Hz vehicle speed."""
    frames: list[tuple[int, tuple[int, bytes]]] = []
    for i in range(50):
        t = 1_000 * MS + i * 20 * MS
        frames.append((t, frame("STEERING", STEER_ANGLE=steer_deg)))
        frames.append((t + 1 * MS, frame("YAW_RATE", YAW_RATE=yaw_dps)))
        if i % 2 == 0:
            frames.append((t + 2 * MS, frame("VEHICLE_SPEED", VEHICLE_SPEED=kmh + 0.5)))
        frames.append((t + 3 * MS, wheels(kmh, WHEEL_SPEED_FL=kmh + 1.0)))
    return frames


def test_sim_dbc_round_trip_through_the_profile() -> None:
    dec = FrameDecoder(SIM)
    samples = feed_all(dec, _sim_second())
    assert len(samples) == 50
    assert problems(dec) == {}
    s = samples[10]
    assert s.steering_wheel_angle_rad == pytest.approx(math.radians(12.3), abs=math.radians(0.05))
    assert s.yaw_rate_rps == pytest.approx(math.radians(-4.56), abs=math.radians(0.005))
    assert s.wheel_speed_fl_mps == pytest.approx(55.32 * KMH, abs=0.005 * KMH)
    assert s.wheel_speed_rr_mps == pytest.approx(54.32 * KMH, abs=0.005 * KMH)
    assert s.vehicle_speed_mps == pytest.approx(54.82 * KMH, abs=0.005 * KMH)
    assert s.flags == 0
    assert SIM.speed_mps(s) == pytest.approx(54.32 * KMH, abs=0.005 * KMH)
    assert [x.t_ns for x in samples] == [1_003 * MS + i * 20 * MS for i in range(50)]


def test_sim_signs_follow_iso8855() -> None:
    dec = FrameDecoder(SIM)
    samples = feed_all(dec, _sim_second(steer_deg=-123.4, yaw_dps=7.0))
    assert samples[-1].steering_wheel_angle_rad == pytest.approx(math.radians(-123.4), abs=1e-9)
    assert samples[-1].yaw_rate_rps == pytest.approx(math.radians(7.0), abs=1e-9)


def test_bad_frames_are_counted_and_dropped_and_good_data_survives() -> None:
    dec = FrameDecoder(SIM)
    good = _sim_second()
    fid_w, data_w = wheels(50.0)
    fid_s, data_s = frame("STEERING", STEER_ANGLE=-300.0)
    bad_checksum = bytes([*data_s[:-1], (data_s[-1] + 1) % 256])
    bad = [
        (1_100 * MS, (fid_w, data_w[:7])),  # wrong length
        (1_150 * MS, (fid_s, data_s + b"\x00")),  # wrong length
        (1_200 * MS, (fid_w, b"\xff" * 8)),  # garbage: 655.35 km/h, outside the valid range
        (1_250 * MS, (fid_s, bad_checksum)),  # garbage steering: checksum fails
        (1_300 * MS, (fid_s, b"\x00" * 8)),  # garbage: checksum fails
        (1_350 * MS, (0x7FF, b"\x01\x02")),  # an ID the profile does not use
    ]
    frames = sorted(good + bad, key=lambda f: f[0])
    frames.insert(40, (500 * MS, (fid_w, data_w)))  # out of order: older than the last sample
    frames.insert(60, (501 * MS, (fid_s, data_s)))  # out of order: older than the held steering
    samples = feed_all(dec, frames)
    c = dec.counters
    assert c["wrong_length"] == 2
    assert c["out_of_range"] == 1
    assert c["checksum_errors"] == 2
    assert c["out_of_order"] == 2
    assert c["frames_skipped"] == 1
    assert c["decode_errors"] == 0 and c["fault_flagged"] == 0
    assert c["frames_seen"] == len(frames)
    assert len(samples) == 50 == c["samples"]  # every good wheel frame still made its sample
    for s in samples:
        assert s.steering_wheel_angle_rad == pytest.approx(math.radians(12.3), abs=1e-3)  # never -300 deg
        assert s.wheel_speed_rl_mps == pytest.approx(54.32 * KMH, abs=1e-3)
        assert s.flags == 0


def test_one_bad_wheel_keeps_the_others() -> None:
    dec = FrameDecoder(SIM)  # speed_source rear_mean: the front wheels are not needed for a sample
    s = dec.feed(*wheels(36.0, WHEEL_SPEED_FL=655.35), t_ns=1_000 * MS)
    assert s is not None and s.wheel_speed_fl_mps is None and s.wheel_speed_fr_mps == pytest.approx(10.0)
    assert dec.counters["out_of_range"] == 1
    assert dec.feed(*wheels(36.0, WHEEL_SPEED_RR=655.35), t_ns=1_020 * MS) is None  # a needed wheel is bad
    assert dec.counters["out_of_range"] == 2 and dec.counters["samples"] == 1


def test_fault_flagged_steering_is_dropped_and_goes_stale() -> None:
    dec = FrameDecoder(SIM)
    dec.feed(*frame("STEERING", STEER_ANGLE=30.0), t_ns=1_000 * MS)
    dec.feed(*frame("YAW_RATE", YAW_RATE=1.0), t_ns=1_000 * MS)
    for i in range(1, 10):  # the sensor reports a fault from 1.02 s on
        dec.feed(*frame("STEERING", STEER_ANGLE=-99.0, STEER_FAULT=1), t_ns=1_000 * MS + i * 20 * MS)
    assert dec.counters["fault_flagged"] == 9
    fresh = dec.feed(*wheels(20.0), t_ns=1_090 * MS)
    assert fresh is not None and fresh.flags == 0  # both held values 90 ms old: fresh (limit 100 ms)
    stale = dec.feed(*wheels(20.0), t_ns=1_150 * MS)
    assert stale is not None
    assert stale.steering_wheel_angle_rad == pytest.approx(math.radians(30.0))  # held, never the faulty -99
    assert stale.flags == FLAG_STALE_STEERING | FLAG_STALE_YAW_RATE


def test_stale_flags_before_any_steering_or_yaw() -> None:
    dec = FrameDecoder(SIM)
    s = dec.feed(*wheels(20.0), t_ns=5 * MS)
    assert s is not None
    assert s.steering_wheel_angle_rad is None and s.yaw_rate_rps is None and s.vehicle_speed_mps is None
    assert s.flags == FLAG_STALE_STEERING | FLAG_STALE_YAW_RATE


def test_gap_is_flagged() -> None:
    dec = FrameDecoder(SIM)
    times = [0, 20, 40, 200, 220]  # ms; 160 ms > the 100 ms gap limit
    samples = [dec.feed(*wheels(20.0), t_ns=t * MS) for t in times]
    assert [bool(s.flags & FLAG_GAP) for s in samples if s is not None] == [False, False, False, True, False]
    assert dec.counters["gaps"] == 1


HOUR_NS = 3600 * 10**9


def test_a_lone_frame_stamped_an_hour_ahead_is_dropped_and_the_time_line_goes_on() -> None:
    dec = FrameDecoder(SIM)
    before = [dec.feed(*wheels(20.0), t_ns=t * MS) for t in (0, 20, 40)]
    assert dec.feed(*wheels(20.0), t_ns=40 * MS + HOUR_NS) is None  # held: the next frame decides
    after = [dec.feed(*wheels(20.0), t_ns=t * MS) for t in (60, 80, 100)]
    assert all(s is not None for s in before + after)  # without the hold: all three dropped as out of order
    assert [s.t_ns for s in after if s is not None] == [60 * MS, 80 * MS, 100 * MS]
    assert dec.counters["time_outliers"] == 1 and dec.counters["out_of_order"] == 0
    assert dec.counters["time_jumps"] == 0 and dec.counters["gaps"] == 0


def test_a_real_jump_ahead_is_taken_on_the_next_frame_as_a_gap() -> None:
    dec = FrameDecoder(SIM)  # jump_limit_s 2 s (default); an outage of 5 s, then the frames go on
    assert dec.feed(*wheels(20.0), t_ns=0) is not None
    assert dec.feed(*wheels(20.0), t_ns=5_000 * MS) is None  # held
    resumed = dec.feed(*wheels(20.0), t_ns=5_020 * MS)
    assert resumed is not None and resumed.t_ns == 5_020 * MS and resumed.flags & FLAG_GAP
    assert dec.feed(*wheels(20.0), t_ns=5_040 * MS) is not None
    assert dec.counters["time_jumps"] == 1 and dec.counters["time_outliers"] == 0 and dec.counters["gaps"] == 1


def test_a_clock_set_back_starts_a_new_time_line_on_the_next_frame() -> None:
    dec = FrameDecoder(SIM)  # jump_limit_s 2 s; the receive clock is set back by an hour at t = 1 h + 40 ms
    t0 = HOUR_NS
    dec.feed(*frame("STEERING", STEER_ANGLE=10.0), t_ns=t0 + 5 * MS)
    assert all(dec.feed(*wheels(20.0), t_ns=t0 + t * MS) is not None for t in (0, 20, 40))
    assert dec.feed(*wheels(20.0), t_ns=60 * MS) is None  # held: the next frame decides
    dec.feed(*frame("STEERING", STEER_ANGLE=-5.0), t_ns=70 * MS)  # still the old line's: out of order
    first = dec.feed(*wheels(20.0), t_ns=80 * MS)
    assert first is not None and first.t_ns == 80 * MS and first.flags & FLAG_TIME_STEP
    assert first.steering_wheel_angle_rad is None  # nothing held from the old line is used on the new one
    assert first.flags & FLAG_STALE_STEERING and not first.flags & FLAG_GAP
    dec.feed(*frame("STEERING", STEER_ANGLE=-6.0), t_ns=90 * MS)  # the new line's: taken
    after = dec.feed(*wheels(20.0), t_ns=100 * MS)
    assert after is not None and after.flags == FLAG_STALE_YAW_RATE  # no time step again, steering fresh
    assert after.steering_wheel_angle_rad == pytest.approx(math.radians(-6.0), abs=1e-3)
    c = dec.counters
    assert c["time_steps_back"] == 1 and c["time_outliers"] == 0 and c["out_of_order"] == 1


def test_a_lone_frame_stamped_an_hour_back_is_dropped_and_the_time_line_goes_on() -> None:
    dec = FrameDecoder(SIM)
    assert all(dec.feed(*wheels(20.0), t_ns=HOUR_NS + t * MS) is not None for t in (0, 20, 40))
    assert dec.feed(*wheels(20.0), t_ns=50 * MS) is None  # held
    after = [dec.feed(*wheels(20.0), t_ns=HOUR_NS + t * MS) for t in (60, 80)]
    assert all(s is not None and not s.flags & FLAG_TIME_STEP for s in after)
    # two far-back frames that disagree with each other (the second more than the jump limit after the first)
    assert dec.feed(*wheels(20.0), t_ns=50 * MS) is None
    assert dec.feed(*wheels(20.0), t_ns=50 * MS + 3_000 * MS) is None  # held in its turn
    assert dec.feed(*wheels(20.0), t_ns=HOUR_NS + 100 * MS) is not None
    assert dec.counters["time_outliers"] == 3 and dec.counters["time_steps_back"] == 0
    assert dec.counters["out_of_order"] == 0


def test_a_clock_set_back_before_the_first_speed_frame_leaves_no_stray_value_behind() -> None:
    dec = FrameDecoder(SIM)  # one steering frame at boot on a clock an hour ahead, then the clock is set back
    dec.feed(*frame("STEERING", STEER_ANGLE=10.0), t_ns=HOUR_NS)
    first = dec.feed(*wheels(20.0), t_ns=0)
    assert first is not None and first.flags & FLAG_STALE_STEERING  # the hour-ahead value is not fresh
    for k in range(1, 50):
        dec.feed(*frame("STEERING", STEER_ANGLE=-5.0), t_ns=k * 20 * MS - 5 * MS)
        s = dec.feed(*wheels(20.0), t_ns=k * 20 * MS)
        assert s is not None and not s.flags & FLAG_STALE_STEERING, k
        assert s.steering_wheel_angle_rad == pytest.approx(math.radians(-5.0), abs=1e-3)
    assert dec.counters["out_of_order"] == 0


def test_a_jump_ahead_held_when_the_clock_is_set_back_counts_as_an_outlier() -> None:
    dec = FrameDecoder(SIM)
    assert dec.feed(*wheels(20.0), t_ns=HOUR_NS) is not None
    assert dec.feed(*wheels(20.0), t_ns=2 * HOUR_NS) is None  # held: a jump ahead?
    assert dec.feed(*wheels(20.0), t_ns=0) is None  # no: the clock was set back (held in its turn)
    s = dec.feed(*wheels(20.0), t_ns=20 * MS)
    assert s is not None and s.flags & FLAG_TIME_STEP
    c = dec.counters
    assert c["time_steps_back"] == 1 and c["time_outliers"] == 1 and c["time_jumps"] == 0
    # every frame accounted for: the samples, the outlier, and the frame the next one confirmed (held, not emitted)
    assert c["frames_seen"] == c["samples"] + c["time_outliers"] + 1


def test_a_small_step_back_drops_frames_until_the_clock_passes_its_old_time() -> None:
    dec = FrameDecoder(SIM)  # 1 s back: within the 2 s jump limit, no new time line
    assert dec.feed(*wheels(20.0), t_ns=2_000 * MS) is not None
    assert [dec.feed(*wheels(20.0), t_ns=t * MS) for t in (1_000, 1_020)] == [None, None]
    assert dec.feed(*wheels(20.0), t_ns=2_020 * MS) is not None
    assert dec.counters["out_of_order"] == 2 and dec.counters["time_steps_back"] == 0


def test_a_steering_frame_stamped_far_ahead_does_not_hold_back_the_later_ones() -> None:
    dec = FrameDecoder(SIM)
    dec.feed(*frame("STEERING", STEER_ANGLE=10.0), t_ns=0)
    assert dec.feed(*wheels(20.0), t_ns=10 * MS) is not None
    dec.feed(*frame("STEERING", STEER_ANGLE=99.0), t_ns=15 * MS + HOUR_NS)  # dropped: not held as the newest
    dec.feed(*frame("STEERING", STEER_ANGLE=12.0), t_ns=20 * MS)
    s = dec.feed(*wheels(20.0), t_ns=30 * MS)
    assert s is not None and not s.flags & FLAG_STALE_STEERING
    assert s.steering_wheel_angle_rad == pytest.approx(math.radians(12.0), abs=1e-3)
    assert dec.counters["time_outliers"] == 1 and dec.counters["out_of_order"] == 0


def test_equal_timestamps_are_kept_older_dropped() -> None:
    dec = FrameDecoder(SIM)
    assert dec.feed(*wheels(20.0), t_ns=100 * MS) is not None
    assert dec.feed(*wheels(21.0), t_ns=100 * MS) is not None
    assert dec.feed(*wheels(22.0), t_ns=100 * MS - 1) is None
    assert dec.counters["out_of_order"] == 1


def test_rolling_counter_jumps_are_counted_frames_kept() -> None:
    dec = FrameDecoder(SIM)
    for i, count in enumerate([3, 4, 5, 9, 10, 10]):
        dec.feed(*frame("STEERING", STEER_ANGLE=float(i), COUNTER=count), t_ns=i * 20 * MS)
    assert dec.counters["counter_errors"] == 2  # 5 -> 9 (lost frames), 10 -> 10 (repeated)
    assert dec.counters["decoded"] == 6
    s = dec.feed(*wheels(20.0), t_ns=101 * MS)
    assert s is not None and s.steering_wheel_angle_rad == pytest.approx(math.radians(5.0))


def test_obd_profile_speed_only_5hz_no_steering() -> None:
    dec = FrameDecoder(OBD)
    samples = []
    for i in range(10):
        t = i * 200 * MS
        s = dec.feed(*frame("OBD_RESPONSE", LENGTH=3, SERVICE=0x41, PID=0x0D, VEHICLE_SPEED=40 + i), t_ns=t)
        samples.append(s)
        rpm = dec.feed(*frame("OBD_RESPONSE", LENGTH=4, SERVICE=0x41, PID=0x0C, VEHICLE_SPEED=0x1A), t_ns=t + MS)
        assert rpm is None
        assert dec.feed(*wheels(99.0), t_ns=t + 2 * MS) is None  # not in the OBD profile: skipped
    assert all(s is not None for s in samples)
    speeds = [s.vehicle_speed_mps for s in samples if s is not None]
    assert speeds == pytest.approx([(40 + i) / 3.6 for i in range(10)])
    assert all(s.steering_wheel_angle_rad is None and s.yaw_rate_rps is None and s.flags == 0 for s in samples if s)
    assert dec.counters["frames_skipped"] == 20 and dec.counters["samples"] == 10
    assert OBD.speed_mps(samples[3]) == pytest.approx(43 / 3.6)  # type: ignore[arg-type]


def test_road_wheel_angle_profile_is_converted_to_steering_wheel(tmp_path: Path) -> None:
    text = builtin_profile_path("cvis_sim_car").read_text()
    text = text.replace('dbc_path = "cvis_sim_car.dbc"', f'dbc_path = "{SIM.dbc_path.as_posix()}"')
    text = text.replace("[signals.steering_wheel_angle]", "[signals.road_wheel_angle]")
    path = tmp_path / "road_wheel.toml"
    path.write_text(text)
    profile = load_profile(path)
    dec = FrameDecoder(profile)
    dec.feed(*frame("STEERING", STEER_ANGLE=-20.0), t_ns=0)  # here: a road-wheel angle of -20 deg
    s = dec.feed(*wheels(20.0), t_ns=MS)
    assert s is not None and s.steering_wheel_angle_rad is not None
    assert s.steering_wheel_angle_rad < -math.radians(20.0 * 14.0)
    assert profile.geometry.road_wheel_angle_rad(s.steering_wheel_angle_rad) == pytest.approx(math.radians(-20.0))


def test_steering_wheel_from_road_wheel_inverts_the_ratio_table() -> None:
    g = SIM.geometry
    for gamma_deg in (-480.0, -90.0, -0.3, 0.0, 5.0, 250.0, 700.0):
        gamma = math.radians(gamma_deg)
        assert steering_wheel_from_road_wheel(g, g.road_wheel_angle_rad(gamma)) == pytest.approx(gamma, abs=1e-9)


def test_non_finite_value_is_a_decode_error(tmp_path: Path) -> None:
    dbc = SIM.dbc_path.read_text()
    dbc = dbc.replace(
        ' SG_ STEER_ANGLE : 0|16@1- (0.1,0) [-780|780] "deg" OBU\n SG_ STEER_RATE : 16|16@1- (1,0) '
        '[-2000|2000] "deg/s" OBU\n',
        ' SG_ STEER_ANGLE : 0|32@1- (1,0) [-780|780] "deg" OBU\n',
    )
    dbc = dbc.replace("BA_DEF_ BO_ ", "SIG_VALTYPE_ 272 STEER_ANGLE : 1;\nBA_DEF_ BO_ ")
    (tmp_path / "float.dbc").write_text(dbc)
    text = builtin_profile_path("cvis_sim_car").read_text().replace('"cvis_sim_car.dbc"', '"float.dbc"')
    (tmp_path / "p.toml").write_text(text)
    dec = FrameDecoder(load_profile(tmp_path / "p.toml"))
    nan = apply_checksum("toyota", 0x110, b"\x00\x00\xc0\x7f" + bytes(4))  # float32 NaN, little-endian
    ok = apply_checksum("toyota", 0x110, b"\x00\x00\x20\x41" + bytes(4))  # 10.0
    assert dec.feed(0x110, nan, 0) is None and dec.counters["decode_errors"] == 1
    dec.feed(0x110, ok, MS)
    s = dec.feed(*wheels(20.0), t_ns=2 * MS)
    assert s is not None and s.steering_wheel_angle_rad == pytest.approx(math.radians(10.0))


def test_database_without_the_profiles_messages_is_refused() -> None:
    other = cantools.database.load_file(
        builtin_profile_path("toyota_rav4_2017").parent / "toyota_2017.dbc", strict=False
    )
    with pytest.raises(ProfileError, match=r"profile cvis_sim_car: messages.STEERING: no message 'STEERING'"):
        FrameDecoder(SIM, other)


def test_frame_ids_cover_exactly_the_profiles_messages() -> None:
    assert FrameDecoder(SIM).frame_ids == {0x100, 0x110, 0x120, 0x130}
    assert FrameDecoder(OBD).frame_ids == {0x7E8}
