"""Map aiding around a lane change the reckoner cannot follow yet: the honest lane-keeping posterior, and a lane
change just after the first fix with a steering offset not yet learned (closed loop through the sim)."""

from __future__ import annotations

import numpy as np
import pytest

from obu.map_aiding import MapAidConfig, lane_keeping_posterior
from obu.matching import MatchResult
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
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
