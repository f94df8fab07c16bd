"""The driver model: follows a :class:`~sim.route.Route` through the lanes of a road database (pure, no clock).

Each driver update (default 50 Hz, time passed in) does three things:

* **localise** -- project the front-axle centre onto the current leg's line (``s``, lateral offset), moving to the
  next leg once past its end;
* **steer** -- a Stanley lane keeper on the front axle with curvature feedforward (``atan(L kappa) + K v^2 kappa``,
  previewed by ``preview_s`` to cover the steering lag) and a heading term on the front axle's course angle.
  The lateral target is the lane centre (section legs) or the connection path (turns); during a lane change it
  moves on a minimum-jerk profile over the change's duration (3 to 6 s), with its slope and curvature fed forward;
* **speed** -- IDM+ (Schakel et al. 2010: ``a = a_max * min(1 - (v/v0)^4, 1 - (s*/s)^2)``) towards the route's
  speed profile (limit x desired factor, curve speed from a lateral acceleration limit, with an approach
  deceleration), behind the leader and before the stop line of a red signal (``road_db.index.is_green``).

Human imperfection (:mod:`sim.driver_style`, :attr:`DriverParams.style`, default realistic): the lateral target
wanders in the lane (OU, SDLP ~0.2 m), the driver perceives its own offset with a small OU error (steering
micro-corrections), and the desired speed wanders around the profile (OU, ~0.4 m/s). ``style=PERFECT_STYLE`` is the
ideal driver (lane centre within millimetres, exact profile speed). The noise is seeded: the ``seed`` argument of
:class:`Driver`, else :attr:`DriverParams.seed`, else a hash of the route, the parameters and the lane changes.

Lane changes: planned (voluntary) ones from the vehicle's spec at a given ``s`` on a section, and mandatory ones to
reach the lane of the next connection (a turn lane, or out of a dropped lane before it ends). A change starts only
towards a lane that exists for the whole manoeuvre and when the gap check accepts it (an urgent one -- too little
room left -- accepts any physical gap: the check at speed 0).

Signals use the plan's clock ``t_s = (t_ns - signal_origin_ns) / 1e9`` (default origin 0: epoch seconds).
Frames: the database's local frame; body x forward, y left.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass

from road_db.index import RoadIndex, is_green
from sim.driver_style import REALISTIC_STYLE, DriverStyle, StyleNoise
from sim.dynamics import PSI, VX, VY, R, X, Y
from sim.route import Leg, Route, adjacent_lane, lane_end_s_m

GapCheck = Callable[[str, float, float, float], bool]
"""``(lane_id, s_front_m, s_rear_m, speed_mps) -> ok``: is there room in that lane for a lane change."""


@dataclass(frozen=True, slots=True)
class DriverParams:
    """Driving style. Speeds m/s, accelerations m/s^2, times s, gains as named."""

    desired_speed_factor: float = 1.0
    """Desired speed = factor x posted limit (before curve limits)."""
    max_speed_mps: float | None = None
    accel_mps2: float = 1.5
    """IDM maximum acceleration ``a``."""
    decel_mps2: float = 2.0
    """IDM comfortable deceleration ``b`` (also used for the speed profile's approach to curves)."""
    time_headway_s: float = 1.2
    min_gap_m: float = 2.0
    lat_accel_max_mps2: float = 2.0
    stop_decel_max_mps2: float = 4.0
    """At a red signal, stop only if this deceleration suffices (else go on, as on amber)."""
    stop_margin_m: float = 1.0
    """Front bumper stops this far before the stop line."""
    stanley_gain: float = 2.5
    stanley_soft_mps: float = 1.0
    heading_gain: float = 1.0
    preview_s: float = 0.12
    understeer_ff: float | None = None
    """The driver's feel for the car's understeer gradient (rad/(m/s^2)); None = the car's true value."""
    lane_change_duration_s: float = 5.0
    """Duration of mandatory lane changes."""
    lane_change_min_start_m: float = 15.0
    """No lane change in the first metres of a section (the loops right after intersections)."""
    style: DriverStyle = REALISTIC_STYLE
    """Human imperfection (lateral wander, perception noise, speed wander); ``PERFECT_STYLE`` for none."""
    seed: int | None = None
    """Seed of the style's random processes (None: see :class:`Driver`)."""


@dataclass(frozen=True, slots=True)
class LaneChangeSpec:
    """A planned lane change on ``section_id``: start once the front axle passes ``s_m``; ``direction`` +1 = left."""

    section_id: str
    s_m: float
    direction: int
    duration_s: float = 5.0

    def __post_init__(self) -> None:
        if self.direction not in (-1, 1):
            raise ValueError(f"LaneChangeSpec.direction: must be +1 (left) or -1 (right), got {self.direction}")
        if not 1.0 <= self.duration_s <= 20.0:
            raise ValueError(f"LaneChangeSpec.duration_s: must be in [1, 20] s, got {self.duration_s}")


@dataclass(frozen=True, slots=True)
class LaneChangeEvent:
    """A lane change as driven: lateral motion from ``t_start_ns`` to ``t_end_ns`` (None while in progress)."""

    section_id: str
    from_lane: str
    to_lane: str
    t_start_ns: int
    duration_s: float
    mandatory: bool
    s_start_m: float

    @property
    def t_end_ns(self) -> int:
        return self.t_start_ns + round(self.duration_s * 1e9)


@dataclass(frozen=True, slots=True)
class LegEvent:
    """The front axle entered leg ``leg_index`` (``key``: section id or connection key) at ``t_ns``."""

    t_ns: int
    leg_index: int
    key: str


@dataclass(slots=True)
class _ActiveChange:
    event: LaneChangeEvent
    from_offset_m: float
    to_offset_m: float


@dataclass(slots=True)
class Localisation:
    """Where the driver believes (knows) the front axle is: leg, arc length on its line, offset (left +)."""

    leg_index: int
    s_m: float
    offset_m: float
    route_s_m: float


@dataclass(slots=True)
class Leader:
    """The nearest obstacle ahead: bumper-to-bumper gap and its speed."""

    gap_m: float
    speed_mps: float


class Driver:
    """One simulated driver. Stateful but deterministic: everything comes in as arguments."""

    def __init__(self, index: RoadIndex, route: Route, params: DriverParams, *, wheelbase_m: float,
                 a_m: float, front_overhang_m: float, length_m: float, true_understeer: float,
                 lane_changes: tuple[LaneChangeSpec, ...] = (), signal_origin_ns: int = 0, width_m: float = 1.8,
                 seed: int | None = None) -> None:
        """``width_m`` is the car's body width (the lateral wander keeps the body in its lane); ``seed`` seeds the
        style's noise (None: :attr:`DriverParams.seed`, else a CRC-32 of the route, the parameters and the lane
        changes, so that different trials differ but a run is reproducible)."""
        self.index = index
        self.route = route
        self.params = params
        self.wheelbase_m = wheelbase_m
        self.a_m = a_m
        self.front_overhang_m = front_overhang_m
        self.length_m = length_m
        self.signal_origin_ns = signal_origin_ns
        self.k_ff = true_understeer if params.understeer_ff is None else params.understeer_ff
        self._planned = sorted(lane_changes, key=lambda c: (c.section_id, c.s_m))
        for lc in self._planned:
            if lc.section_id not in route.leg_by_key:
                raise ValueError(f"lane change on section {lc.section_id!r}: not on the route")
        self._done_planned: set[int] = set()
        profile = route.speed_profile(params.desired_speed_factor, params.lat_accel_max_mps2, params.decel_mps2,
                                      params.max_speed_mps)
        self._profile: list[float] = profile.tolist()
        first = route.legs[0]
        self.loc = Localisation(0, first.s_start_m, 0.0, 0.0)
        self.lane_id: str | None = first.entry_lane_id
        self._change: _ActiveChange | None = None
        self.lane_changes: list[LaneChangeEvent] = []
        self.legs_entered: list[LegEvent] = []
        self.finished = False
        self._signal_decision: dict[int, bool] = {}  # leg index -> stop (True) / go (False) at its red signal
        self._last_t_ns: int | None = None
        self.width_m = width_m
        if seed is None:
            seed = params.seed
        if seed is None:
            key = repr((route.section_ids, first.entry_lane_id, params, tuple(lane_changes)))
            seed = zlib.crc32(key.encode())
        self.noise = StyleNoise(params.style, seed)
        self._lane_width_m = index.lane(first.entry_lane_id).width_m if first.entry_lane_id is not None else 3.5

    # -- queries ---------------------------------------------------------------------------------------------------
    @property
    def leg(self) -> Leg:
        return self.route.legs[self.loc.leg_index]

    @property
    def changing_lanes(self) -> bool:
        return self._change is not None

    def occupied_lanes(self) -> tuple[str, ...]:
        """Lane keys this vehicle occupies for car following: its lane (and the target during a lane change), or
        the connection key inside an intersection."""
        leg = self.leg
        if leg.kind == "connection":
            return (leg.key,)
        if self._change is not None:
            return (self._change.event.from_lane, self._change.event.to_lane)
        return (self.lane_id,) if self.lane_id is not None else ()

    def lanes_ahead(self, leg_index: int) -> tuple[str, ...]:
        """Lane keys to look for a leader in on a later leg of the route."""
        leg = self.route.legs[leg_index]
        if leg.kind == "connection":
            return (leg.key,)
        return (leg.entry_lane_id,) if leg.entry_lane_id is not None else ()

    def front_bumper_route_s(self) -> float:
        return self.loc.route_s_m + self.front_overhang_m

    # -- localisation ----------------------------------------------------------------------------------------------
    def localise(self, state_row: list[float], t_ns: int) -> Localisation:
        """Project the front axle onto the route; advance legs. Sets :attr:`finished` past the route's end."""
        psi = state_row[PSI]
        xf = state_row[X] + self.a_m * math.cos(psi)
        yf = state_row[Y] + self.a_m * math.sin(psi)
        loc = self.loc
        dt_s = 0.0 if self._last_t_ns is None else (t_ns - self._last_t_ns) * 1e-9
        self._last_t_ns = t_ns
        leg = self.route.legs[loc.leg_index]
        s, off = leg.line.refine(xf, yf, loc.s_m + state_row[VX] * dt_s)
        while s > leg.s_end_m:
            if leg.index + 1 >= len(self.route.legs):
                self.finished = True
                break
            over = s - leg.s_end_m
            leg = self.route.legs[leg.index + 1]
            s, off = leg.line.refine(xf, yf, leg.s_start_m + over)
            self._enter_leg(leg, t_ns)
        loc.leg_index = leg.index
        loc.s_m = s
        loc.offset_m = off
        loc.route_s_m = leg.route_s(s)
        return loc

    def _enter_leg(self, leg: Leg, t_ns: int) -> None:
        self.legs_entered.append(LegEvent(t_ns, leg.index, leg.key))
        if self._change is not None:
            self.lane_id = self._change.event.to_lane
            self._change = None
        self.lane_id = leg.entry_lane_id if leg.kind == "section" else None

    # -- lateral ---------------------------------------------------------------------------------------------------
    def _lateral_target(self, t_ns: int, speed_mps: float) -> tuple[float, float, float]:
        """Target offset from the leg line, its slope d(offset)/ds and its curvature contribution (1/m); the
        style's wander is added (its slope is not fed forward: the driver does not anticipate its own drift)."""
        wander = self.noise.lateral_offset_m(self._lane_width_m, self.width_m)
        d, slope, kappa = self._nominal_target(t_ns, speed_mps)
        return d + wander, slope, kappa

    def _nominal_target(self, t_ns: int, speed_mps: float) -> tuple[float, float, float]:
        leg = self.leg
        if leg.kind == "connection" or self.lane_id is None:
            return 0.0, 0.0, 0.0
        ch = self._change
        if ch is None:
            lane = self.index.lane(self.lane_id)
            self._lane_width_m = lane.width_m
            return lane.centre_offset_m, 0.0, 0.0
        dur = ch.event.duration_s
        u = (t_ns - ch.event.t_start_ns) * 1e-9 / dur
        if u >= 1.0:
            self.lane_id = ch.event.to_lane
            self._change = None
            return ch.to_offset_m, 0.0, 0.0
        u = max(u, 0.0)
        delta = ch.to_offset_m - ch.from_offset_m
        d = ch.from_offset_m + delta * u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
        d_dot = delta / dur * 30.0 * u * u * (1.0 - u) * (1.0 - u)
        up = min(u + self.params.preview_s / dur, 1.0)
        d_ddot = delta / (dur * dur) * (60.0 * up - 180.0 * up * up + 120.0 * up * up * up)
        v = max(speed_mps, 2.0)
        return d, d_dot / v, d_ddot / (v * v)

    def _steer(self, state_row: list[float], t_ns: int) -> float:
        p = self.params
        leg = self.leg
        loc = self.loc
        vx = state_row[VX]
        target, slope, kappa_lc = self._lateral_target(t_ns, vx)
        s_prev = loc.s_m + vx * p.preview_s
        kappa_road = leg.line.curvature_at(min(s_prev, leg.line.length_m))
        if s_prev > leg.s_end_m and leg.index + 1 < len(self.route.legs):
            nxt = self.route.legs[leg.index + 1]
            kappa_road = nxt.line.curvature_at(nxt.s_start_m + s_prev - leg.s_end_m)
        denom = 1.0 - kappa_road * target
        kappa = kappa_road / denom if denom > 0.2 else kappa_road
        kappa += kappa_lc
        path_heading = leg.line.heading_at(loc.s_m) + math.atan(slope)
        course = state_row[PSI] + math.atan2(state_row[VY] + self.a_m * state_row[R], max(vx, 0.1))
        heading_err = (path_heading - course + math.pi) % (2.0 * math.pi) - math.pi
        err = target - (loc.offset_m + self.noise.perception.value)
        ff = math.atan(self.wheelbase_m * kappa) + self.k_ff * vx * vx * kappa
        return ff + p.heading_gain * heading_err + math.atan(p.stanley_gain * err / (vx + p.stanley_soft_mps))

    # -- lane changes ----------------------------------------------------------------------------------------------
    def _maybe_change_lane(self, t_ns: int, speed_mps: float, gap_ok: GapCheck | None) -> None:
        leg = self.leg
        if leg.kind != "section" or self._change is not None or self.lane_id is None or leg.section_id is None:
            return
        p = self.params
        s = self.loc.s_m
        if s < p.lane_change_min_start_m:
            return
        direction = 0
        duration = p.lane_change_duration_s
        mandatory = False
        planned_idx = None
        for k, lc in enumerate(self._planned):
            if k in self._done_planned or lc.section_id != leg.section_id or lc.s_m > s:
                continue
            planned_idx, direction, duration = k, lc.direction, lc.duration_s
            break
        idx_now = self.index.lane(self.lane_id).index
        exit_lane = leg.exit_lane_id
        if direction == 0 and exit_lane is not None and exit_lane != self.lane_id:
            exit_idx = self.index.lane(exit_lane).index
            direction = 1 if exit_idx > idx_now else -1
            mandatory = True
            later = [lc for k, lc in enumerate(self._planned) if k not in self._done_planned
                     and lc.section_id == leg.section_id and lc.s_m > s]
            if later and leg.s_end_m - later[0].s_m > speed_mps * later[0].duration_s + 30.0:
                return  # a planned change comes first; the mandatory one follows it
        if direction == 0:
            return
        lane_len = max(speed_mps, 3.0) * duration + 10.0
        target = adjacent_lane(self.index, self.lane_id, direction, s)
        if target is None or lane_end_s_m(self.index, target.id) < min(s + lane_len, leg.s_end_m):
            if planned_idx is not None and s > self._planned[planned_idx].s_m + 100.0:
                self._done_planned.add(planned_idx)  # give up on an impossible planned change
            return
        end_s = leg.stop_line_s_m if leg.stop_line_s_m is not None else leg.s_end_m
        end_s = min(end_s, lane_end_s_m(self.index, self.lane_id))
        room = end_s - s
        if not mandatory and (room < lane_len + 20.0 or speed_mps < 3.0):
            return
        urgent = mandatory and room < lane_len + 15.0
        if speed_mps < 1.0 and not urgent:
            return
        rear_s = s - self.a_m - (self.length_m - self.front_overhang_m - self.a_m)
        # an urgent change squeezes into any physical gap (the check at speed 0: ~2 m ahead, 2 m + 2 s behind), but
        # never into a car alongside
        check_speed = 0.0 if urgent else speed_mps
        if gap_ok is not None and not gap_ok(target.id, s + self.front_overhang_m, rear_s, check_speed):
            return
        if planned_idx is not None:
            self._done_planned.add(planned_idx)
        event = LaneChangeEvent(leg.section_id, self.lane_id, target.id, t_ns, duration, mandatory, s)
        self.lane_changes.append(event)
        self._change = _ActiveChange(event, self.index.lane(self.lane_id).centre_offset_m, target.centre_offset_m)

    # -- longitudinal ----------------------------------------------------------------------------------------------
    def _idm(self, v: float, v0: float, gap_m: float, v_lead: float) -> float:
        p = self.params
        s_star = p.min_gap_m + max(0.0, v * p.time_headway_s + v * (v - v_lead) / (2.0 * math.sqrt(p.accel_mps2 *
                                                                                               p.decel_mps2)))
        free = 1.0 - (v / v0) ** 4
        inter = 1.0 - (s_star / max(gap_m, 0.1)) ** 2
        acc = p.accel_mps2 * min(free, inter)
        if v < 0.3 and gap_m - p.min_gap_m < 0.5:
            acc = min(acc, -1.5)  # hold the brake when stopped close behind an obstacle
        if gap_m < 0.3:
            acc = -8.0
        return acc

    def _signal_obstacle(self, t_ns: int, v: float) -> Leader | None:
        """A virtual stopped leader at the stop line of the next red signal this driver decides to stop for."""
        route = self.route
        front_s = self.front_bumper_route_s()
        for k in range(self.loc.leg_index, len(route.legs)):
            leg = route.legs[k]
            if leg.route_s0_m - front_s > 250.0:
                return None
            if leg.signal is None or leg.stop_line_s_m is None:
                continue
            dist = leg.route_s(leg.stop_line_s_m) - front_s
            if dist < -0.5:
                continue
            inter_id, group = leg.signal
            plan = self.index.intersection(inter_id).signal_plan
            if plan is None or is_green(plan, group, (t_ns - self.signal_origin_ns) * 1e-9):
                self._signal_decision.pop(k, None)
                return None
            decision = self._signal_decision.get(k)
            if decision is None:
                room_m = max(dist - self.params.stop_margin_m, 0.01)
                decision = v * v / (2.0 * room_m) <= self.params.stop_decel_max_mps2
                self._signal_decision[k] = decision
            if not decision:
                return None
            return Leader(dist - self.params.stop_margin_m + self.params.min_gap_m, 0.0)
        return None

    def _lane_end_obstacle(self) -> Leader | None:
        """Stop before the end of a dropped lane when the forced merge has not happened yet -- and before the end of
        the section (its stop line) while still out of the lane the route leaves it by: a mandatory change that a
        car alongside keeps blocking is made behind it once this driver has slowed down, instead of the car
        following its connection from the wrong lane, across the other's path."""
        leg = self.leg
        if leg.kind != "section" or self.lane_id is None or self._change is not None:
            return None
        end = lane_end_s_m(self.index, self.lane_id)
        if end >= leg.s_end_m - 1e-6:
            exit_lane = leg.exit_lane_id
            if exit_lane is None or exit_lane == self.lane_id:
                return None
            direction = 1 if self.index.lane(exit_lane).index > self.index.lane(self.lane_id).index else -1
            if adjacent_lane(self.index, self.lane_id, direction, self.loc.s_m) is None:
                return None  # no way to the exit lane from here: nothing to wait for
            end = leg.stop_line_s_m if leg.stop_line_s_m is not None else leg.s_end_m
        return Leader(end - (self.loc.s_m + self.front_overhang_m) - 3.0 + self.params.min_gap_m, 0.0)

    def target_speed_mps(self) -> float:
        k = int(self.front_bumper_route_s() / 1.0)
        prof = self._profile
        return float(prof[min(max(k, 0), len(prof) - 1)])

    def control(self, state_row: list[float], t_ns: int, leader: Leader | None,
                gap_ok: GapCheck | None = None) -> tuple[float, float]:
        """``(accel_cmd_mps2, delta_cmd_rad)`` for the current state (call :meth:`localise` first)."""
        v = state_row[VX]
        self.noise.advance_to(t_ns)
        self._maybe_change_lane(t_ns, v, gap_ok)
        delta = self._steer(state_row, t_ns)
        v0 = max(self.target_speed_mps() + self.noise.speed.value, 0.5)
        acc = self.params.accel_mps2 * (1.0 - (v / v0) ** 4)
        for obstacle in (leader, self._signal_obstacle(t_ns, v), self._lane_end_obstacle()):
            if obstacle is not None:
                acc = min(acc, self._idm(v, v0, obstacle.gap_m, obstacle.speed_mps))
        return max(acc, -8.0), delta

