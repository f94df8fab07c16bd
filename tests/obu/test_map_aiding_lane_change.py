"""Map aiding around a lane change the reckoner cannot follow yet: the honest lane-keeping posterior, and a lane
change just after the first fix with a steering offset not yet learned (closed loop through the sim)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from obu.association import AcquireMode, AssociationConfig
from obu.map_aiding import MapAidConfig, lane_keeping_posterior
from obu.matching import MatchResult
from obu.profile import builtin_profile_path, load_profile
from obu.sample import MotionSample
from obu.tracker import Tracker, TrackerConfig
from protocol.detector import LoopActuation
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from sim.closed_loop import VehicleRun, run_closed_loop
from sim.driver import LaneChangeSpec
from sim.ecu import REALISTIC
from sim.route import plan_route
from sim.scenarios import Scenario
from sim.world import VehicleSpec

INDEX = RoadIndex.build(load_road_db(default_db_path()))


def _match(offset_m: float, sigma_m: float) -> MatchResult:
    """A match on e_link (three 3.5 m lanes) at s = 50 m, ``offset_m`` from the reference line."""
    lanes = INDEX.lanes_at("e_link", 50.0)
    nearest = min(lanes, key=lambda ln: abs(ln.centre_offset_m - offset_m))
    return MatchResult(t_ns=0, section_id="e_link", s_m=50.0, offset_m=offset_m, lane_id=nearest.id,
                       lateral_offset_m=offset_m - nearest.centre_offset_m, sigma_across_m=sigma_m)


def test_the_lane_keeping_posterior_resolves_a_lane_only_when_the_sigma_allows() -> None:
    centre = INDEX.lane("e_link_1").centre_offset_m
    spread = MapAidConfig().lane_keeping_sigma_m
    # near the centre with a lane-level sigma: that lane, beyond doubt
    lane, p = lane_keeping_posterior(INDEX, _match(centre + 0.5, 0.4), spread)
    assert lane == "e_link_1" and p > 0.999
    # the same estimate with 1.5 m across (after a lane change reckoned with an unlearned offset): not resolved,
    # although the matcher (whose lane evidence caps the sigma) would still name e_link_1 with confidence
    lane, p = lane_keeping_posterior(INDEX, _match(centre + 1.2, 1.5), spread)
    assert lane == "e_link_1" and 0.4 < p < 0.7
    # on the lane line: a coin toss between the two
    lane, p = lane_keeping_posterior(INDEX, _match(centre + 1.75, 0.3), spread)
    assert p == pytest.approx(0.5, abs=0.01)
    # the outer lanes bound the posterior: far beyond the leftmost lane is still the leftmost lane
    left = INDEX.lane("e_link_2").centre_offset_m
    lane, p = lane_keeping_posterior(INDEX, _match(left + 3.0, 1.0), spread)
    assert lane == "e_link_2" and p > 0.95
    assert lane_keeping_posterior(INDEX, MatchResult(t_ns=0, off_map=True), spread) == (None, 0.0)


def _lane_change_at_acquisition(seed: int, lc_s_m: float, direction: int, duration_s: float) -> VehicleRun:
    """From e_west lane 1 over the e_link loop row (s = 5 m) at 12.5 m/s, realistic sensors (a steering offset the
    reckoner has not learned: the first fix is its first calibration), a lane change on e_link at ``lc_s_m``."""
    route = plan_route(INDEX, ["e_west", "e_link", "e_drop"], start_lane_id="e_west_1", start_s_m=170.0,
                       to_lanes=["e_link_1", f"e_drop_{1 + direction}"], end_s_m=60.0)
    spec = VehicleSpec("car0", route, depart_s=0.5, initial_speed_mps=12.5, sensors=REALISTIC, seed=seed * 1000 + 3,
                       lane_changes=(LaneChangeSpec("e_link", lc_s_m, direction, duration_s),))
    runs = run_closed_loop(INDEX, Scenario("lc_at_acquisition", seed, [spec], 22.0))
    assert len(runs) == 1
    return runs[0]


@pytest.mark.parametrize(("seed", "lc_s_m", "direction", "duration_s"),
                         [(7, 15.0, +1, 5.7), (1, 20.0, -1, 5.6), (3, 15.0, -1, 5.0)])
def test_a_lane_change_the_reckoner_cannot_follow_is_uncertain_then_recovered(
        seed: int, lc_s_m: float, direction: int, duration_s: float) -> None:
    """Cases where the steering offset (1-2 sigma of its prior) bends the reckoned lane change by a lane width: the
    aiding used to resume in mid-change on the old lane, lock the car there and learn a wrong offset (lane correct
    10-70 %, 10-15 m across, wrong lanes reported as lane-level). Now the OBU says it is uncertain while it is
    (errors within 3 of its own sigmas, never a wrong lane while "tracking") and is back in the right lane once
    the change is over (the heading re-estimated, the lane resolved)."""
    run = _lane_change_at_acquisition(seed, lc_s_m, direction, duration_s)
    pos = run.positioned & np.isfinite(run.across_m)
    assert not np.any((run.lane_correct == 0.0) & (run.status == "tracking"))
    assert float(np.mean(np.abs(run.across_m[pos]) <= 3.0 * run.sigma_across_m[pos])) > 0.95
    assert float(np.mean(run.status[pos] == "lost")) < 0.1
    on_lane = pos & (run.truth_lane != "") & ~run.in_intersection
    after = on_lane & (run.truth_lane == f"e_link_{1 + direction}")
    settled = after & (np.cumsum(after) > 50)  # 5 s into the new lane
    assert settled.sum() > 20
    assert float(np.nanmean(run.lane_correct[settled])) > 0.95
    assert run.counters["aid_lane_changes"] >= 1 and run.counters["aid_heading_only"] >= 1


def _weave(directions: tuple[int, ...], duration_s: float) -> tuple[list[tuple[float, float, float | None,
                                                                           str | None]], dict[str, int]]:
    """East along Main Rd at 12 m/s, first fix at the e_link loop row (first trip: nothing learned), then lane
    changes of ``duration_s`` each (``directions``: +1 left), one straight after the other from x = 40 m: one
    S-curve into the next, the yaw rate never quiet in between, so all are one manoeuvre episode. The CAN samples
    are exact for the reckoner's own model (steering from the path's yaw rate with the profile's understeer): what
    is tested is the aider's handling of the episode, not the reckoning. Returns (t_s, true bumper y, reported y,
    reported lane) per report, and the tracker's counters."""
    profile = load_profile(builtin_profile_path("cvis_sim_car"))
    g = profile.geometry
    speed, t0_ns, x0 = 12.0, 1_700_000_000_000_000_000, -100.0
    lever = g.wheelbase_m + g.front_overhang_m
    k_us = g.understeer_gradient_s2pm or 0.0
    t_lc = (40.0 - x0) / speed

    def rear_y(t_s: float) -> float:  # the rear axle's lateral path: cosine lane changes of 3.5 m
        y = -5.25
        for k, sign in enumerate(directions):
            u = min(max((t_s - t_lc - k * duration_s) / duration_s, 0.0), 1.0)
            y += sign * 1.75 * (1.0 - math.cos(math.pi * u))
        return y

    def heading(t_s: float) -> float:
        return math.atan((rear_y(t_s + 0.01) - rear_y(t_s - 0.01)) / (0.02 * speed))

    tr = Tracker(INDEX, profile, config=TrackerConfig(association=AssociationConfig(acquire=AcquireMode.FIRST)))
    loop = INDEX.loop("lp_e_link_1")
    on_ns = t0_ns + round(((25.0 - x0) / speed + 0.005) * 1e9)
    act = LoopActuation(sender_id="det", seq=0, sent_at_ns=on_ns, rsu_id=loop.rsu_id, loop_id=loop.id,
                        on_time_ns=on_ns)
    msg = build_calibration(INDEX, act, sender_id=loop.rsu_id, seq=0, sent_at_ns=on_ns + 5_000_000)
    out: list[tuple[float, float, float | None, str | None]] = []
    sent = False
    for k in range(round((t_lc + len(directions) * duration_s + 8.0) * 50)):
        t_ns, t_s = t0_ns + k * 20_000_000, k * 0.02
        r_rps = (heading(t_s + 0.01) - heading(t_s - 0.01)) / 0.02
        delta = math.atan(r_rps * (g.wheelbase_m + k_us * speed**2) / speed)
        gamma = delta * g.steering_ratio(delta * 15.5)
        if not sent and t_ns >= msg.sent_at_ns:
            tr.on_calibration(msg, t_ns)
            sent = True
        tr.on_sample(MotionSample(t_ns=t_ns, wheel_speed_fl_mps=speed, wheel_speed_fr_mps=speed,
                                  wheel_speed_rl_mps=speed, wheel_speed_rr_mps=speed, steering_wheel_angle_rad=gamma))
        if k % 5 == 0:
            rep = tr.report(t_ns)
            out.append((t_s, rear_y(t_s) + lever * math.sin(heading(t_s)), rep.y_m, rep.lane_id))
    return out, dict(tr.counters)


def _settled(out: list[tuple[float, float, float | None, str | None]], after_s: float
             ) -> list[tuple[float, float, str | None]]:
    return [(y_true, y, lane) for t, y_true, y, lane in out if t > after_s and y is not None]


def test_a_weave_longer_than_max_manoeuvre_s_is_not_taken_for_drift() -> None:
    """v0001 of the 200-car ring run: lane changes back to back, one episode longer than max_manoeuvre_s (8 s). The
    drift timeout fired in the middle of a change: the heading, re-estimated parallel to the lane while the car
    still turned against it, was then wrong, every later check saw a "manoeuvre", and the car missed its next four
    crossings. The drift timeout now waits for the yaw rate to be quiet. Here: left, right, left, right, 3.5 s
    each (14 s), back in lane 1."""
    out, counters = _weave((1, -1, 1, -1), 3.5)
    settled = _settled(out, 140.0 / 12.0 + 14.0 + 3.0)
    assert len(settled) > 30
    assert all(lane == "e_link_1" for _, _, lane in settled)
    assert max(abs(y - y_true) for y_true, y, _ in settled) < 0.5
    assert counters["aid_drift_resumes"] == 0


@pytest.mark.xfail(strict=True, reason="known limit: the untrusted-reference episode ends at the heading peak of a "
                   "slow S-curve (yaw rate quiet for a moment, heading 'back' within the unlearned bias' bound)")
def test_two_slow_lane_changes_back_to_back_after_the_first_fix() -> None:
    """Left then straight back right, 5 s each at 12 m/s (yaw rate peaks 0.058 rad/s): at the top of the change back
    the yaw rate passes through zero slowly enough to look quiet over steady_s, and on a first trip the unlearned
    steering offset's bound (2 sigma: 0.15 rad after 100 m) cannot tell a 0.09 rad heading from lane keeping. The
    episode ends there, the heading is re-estimated parallel to the lane, and the car is lost across."""
    out, _ = _weave((1, -1), 5.0)
    settled = _settled(out, 140.0 / 12.0 + 10.0 + 3.0)
    assert all(lane == "e_link_1" for _, _, lane in settled)
