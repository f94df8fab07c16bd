"""Scenarios: seeds -> vehicles with routes, departure times, lanes, desired speeds and lane changes (pure).

Named scenarios (:data:`SCENARIOS`) are written for the bundled corridor (``road_db/data/corridor.json``) and its
signal plans (cycle 80 s, I1 ``main`` green 0-36 s, ``main_left`` 39-49 s; I2 offset 22 s) with the world starting
at :data:`sim.world.DEFAULT_T0_NS` (phase 0):

* ``lane_change`` -- one car along Main Rd eastbound (``e_link`` -> ``e_drop`` to 90 m) with one planned
  lane change on ``e_link`` (left or right by seed, 4-6 s), through I2 on green;
* ``turn`` -- one car turning left (``e_west_2`` -> ``n1_out_1``, arc 20 m) or right (``e_west_0`` ->
  ``s1_out_0``, arc 11.25 m) at I1, by seed (or ``turn="left"/"right"``);
* ``corridor`` -- one car through the whole corridor with red-signal stops and random lane changes;
* ``platoon`` -- ``vehicles`` cars (default 4) in one lane at ``headway_s`` (default 1 s, front to front; with
  speed wander the followers keep it by IDM car following: they would like to go 15 % faster);
* ``side_by_side`` -- cars in the adjacent lanes of ``e_west`` crossing the ``e_link`` loop row within 0.2 s
  (by default without speed wander, :data:`ABREAST_STYLE`);
* ``traffic`` -- ``vehicles`` cars on random routes with random lanes, speeds and lane changes, including platoons
  and side-by-side pairs, departing over ``duration_s`` (for load tests).

Every scenario takes ``(index, seed, **options)`` and returns a :class:`Scenario`; ``sensors`` and ``profile``
options set every car's sensor model and vehicle profile; ``driver_style`` (``"realistic"``, the default: a human's
lane wander and speed wander, :mod:`sim.driver_style`; ``"perfect"``: the ideal controller; or a
:class:`~sim.driver_style.DriverStyle`) every driver's imperfection, seeded per car like its ECU.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from road_db.index import RoadIndex
from sim.driver import DriverParams, LaneChangeSpec
from sim.driver_style import DRIVER_STYLES, REALISTIC_STYLE, DriverStyle
from sim.ecu import REALISTIC, SENSOR_PRESETS, SensorConfig
from sim.route import adjacent_lane, build_route, plan_route, random_route
from sim.world import VehicleSpec


@dataclass(frozen=True, slots=True)
class Scenario:
    """A named, seeded set of vehicles and a suggested duration (seconds of simulated time)."""

    name: str
    seed: int
    vehicles: list[VehicleSpec]
    duration_s: float
    description: str = ""
    options: dict[str, Any] = field(default_factory=dict)


def _sensors(options: dict[str, Any]) -> SensorConfig:
    value = options.get("sensors", REALISTIC)
    if isinstance(value, str):
        try:
            return SENSOR_PRESETS[value]
        except KeyError:
            raise ValueError(f"sensors: unknown preset {value!r}; known: {', '.join(SENSOR_PRESETS)}") from None
    if not isinstance(value, SensorConfig):
        raise ValueError(f"sensors: expected a SensorConfig or a preset name, got {type(value).__name__}")
    return value


#: ``side_by_side`` drivers keep pace with each other (that is what makes them side by side): lateral wander and
#: perception noise as usual, no independent speed wander (else their loop crossings drift apart by ~0.3 s).
ABREAST_STYLE = replace(REALISTIC_STYLE, speed_sigma_mps=0.0)


def _style(options: dict[str, Any], default: DriverStyle = REALISTIC_STYLE) -> DriverStyle:
    value = options.get("driver_style", default)
    if isinstance(value, str):
        try:
            return DRIVER_STYLES[value]
        except KeyError:
            raise ValueError(f"driver_style: unknown preset {value!r}; known: {', '.join(DRIVER_STYLES)}") from None
    if not isinstance(value, DriverStyle):
        raise ValueError(f"driver_style: expected a DriverStyle or a preset name, got {type(value).__name__}")
    return value


def _driver(options: dict[str, Any], seed: int, k: int, style: DriverStyle = REALISTIC_STYLE,
            **params: Any) -> DriverParams:
    """Driver parameters of car ``k`` with the scenario's style (``style`` unless the ``driver_style`` option says
    otherwise), seeded per car (independent of its ECU stream)."""
    return DriverParams(style=_style(options, style), seed=(seed * 1000 + k) * 7919 + 3, **params)


def _base(options: dict[str, Any], seed: int, k: int) -> dict[str, Any]:
    return {"profile": str(options.get("profile", "cvis_sim_car")), "sensors": _sensors(options),
            "seed": seed * 1000 + k}


_COMMON = {"sensors", "profile", "driver_style"}


def _check_options(name: str, options: dict[str, Any], allowed: set[str]) -> None:
    unknown = set(options) - allowed - _COMMON
    if unknown:
        raise ValueError(f"scenario {name!r}: unknown option(s) {sorted(unknown)}; allowed: "
                         f"{sorted(allowed | _COMMON)}")


def lane_change(index: RoadIndex, seed: int, **options: Any) -> Scenario:
    _check_options("lane_change", options, {"direction", "duration_s"})
    rng = random.Random(seed)
    direction = int(options.get("direction", rng.choice((-1, 1))))
    start_lane = "e_link_1"
    end_idx = 1 + direction
    lc_dur = float(options.get("duration_s", rng.uniform(4.0, 6.0)))
    route = plan_route(index, ["e_link", "e_drop"], start_lane_id=start_lane, to_lanes=[f"e_drop_{end_idx}"],
                       end_s_m=90.0)
    lc = LaneChangeSpec("e_link", rng.uniform(60.0, 120.0), direction, lc_dur)
    spec = VehicleSpec("car0", route, depart_s=6.0, lane_changes=(lc,),
                       driver=_driver(options, seed, 0, desired_speed_factor=rng.uniform(0.85, 1.0)),
                       **_base(options, seed, 0))
    return Scenario("lane_change", seed, [spec], 36.0, "one lane change on e_link, through I2 on green",
                    {"direction": direction, "lane_change_s": lc.s_m, "duration_s": lc_dur})


def turn(index: RoadIndex, seed: int, **options: Any) -> Scenario:
    _check_options("turn", options, {"turn"})
    rng = random.Random(seed)
    kind = str(options.get("turn", rng.choice(("left", "right"))))
    if kind == "left":
        route = plan_route(index, ["e_west", "n1_out"], start_lane_id="e_west_2", start_s_m=120.0)
        depart = 22.0  # reaches the stop line at red, waits for main_left (green from 39 s)
    elif kind == "right":
        route = plan_route(index, ["e_west", "s1_out"], start_lane_id="e_west_0", start_s_m=120.0)
        depart = 2.0
    else:
        raise ValueError(f"scenario 'turn': turn must be 'left' or 'right', got {kind!r}")
    spec = VehicleSpec("car0", route, depart_s=depart, initial_speed_mps=10.0, driver=_driver(options, seed, 0),
                       **_base(options, seed, 0))
    return Scenario("turn", seed, [spec], depart + 30.0, f"a {kind} turn through I1", {"turn": kind})


def corridor(index: RoadIndex, seed: int, **options: Any) -> Scenario:
    _check_options("corridor", options, {"lane_changes"})
    rng = random.Random(seed)
    n_lc = int(options.get("lane_changes", 2))
    lanes = [rng.choice((0, 1, 2))]
    changes = []
    for k, (sid, lo, hi) in enumerate((("e_west", 40.0, 90.0), ("e_link", 40.0, 120.0))):
        here = lanes[-1]
        if k < n_lc:
            direction = rng.choice([d for d in (-1, 1) if 0 <= here + d <= 2])
            changes.append(LaneChangeSpec(sid, rng.uniform(lo, hi), direction, rng.uniform(4.0, 6.0)))
            here += direction
        lanes.append(here)
    route = plan_route(index, ["e_west", "e_link", "e_drop", "e_curve"], start_lane_id=f"e_west_{lanes[0]}",
                       to_lanes=[f"e_link_{lanes[1]}", f"e_drop_{lanes[2]}", None])
    spec = VehicleSpec("car0", route, depart_s=rng.uniform(27.0, 33.0), lane_changes=tuple(changes),
                       driver=_driver(options, seed, 0, desired_speed_factor=rng.uniform(0.85, 1.0)),
                       **_base(options, seed, 0))
    return Scenario("corridor", seed, [spec], 160.0, "the whole corridor eastbound, a stop at the red of I1",
                    {"lanes": lanes})


#: A platoon follower would drive this much faster than its leader on a free road: with drivers whose desired speed
#: wanders (each on its own), only car following keeps a platoon together, so the followers must want more (IDM+
#: then holds the gap at ``s* = s0 + v T``: the time gap is the same as for equal desired speeds).
FOLLOWER_SPEED_RATIO = 1.15


def platoon(index: RoadIndex, seed: int, **options: Any) -> Scenario:
    _check_options("platoon", options, {"vehicles", "headway_s", "lane"})
    rng = random.Random(seed)
    n = int(options.get("vehicles", 4))
    headway = float(options.get("headway_s", 1.0))
    if n < 1 or not 0.5 <= headway <= 10.0:
        raise ValueError(f"scenario 'platoon': need vehicles >= 1 and headway_s in [0.5, 10], got {n}, {headway}")
    lane = int(options.get("lane", 1))
    route = plan_route(index, ["e_link", "e_drop", "e_curve"], start_lane_id=f"e_link_{lane}",
                       to_lanes=[f"e_drop_{lane}", None], end_s_m=40.0)
    speed = 12.5
    length = 4.586
    gap_time = max(0.5, headway - (length + 2.0) / speed)
    wander = _style(options).speed_sigma_mps > 0.0
    specs = []
    for k in range(n):
        factor = FOLLOWER_SPEED_RATIO if k and wander else 1.0
        drv = _driver(options, seed, k, desired_speed_factor=factor * speed / 16.67,
                      time_headway_s=gap_time if k else 1.2)
        specs.append(VehicleSpec(f"car{k}", route, depart_s=4.0 + k * headway, initial_speed_mps=speed, driver=drv,
                                 **_base(options, seed, k)))
    _ = rng
    return Scenario("platoon", seed, specs, 4.0 + n * headway + 32.0,
                    f"{n} cars in e_link lane {lane} at {headway} s headway", {"headway_s": headway})


def side_by_side(index: RoadIndex, seed: int, **options: Any) -> Scenario:
    _check_options("side_by_side", options, {"vehicles", "spread_s"})
    rng = random.Random(seed)
    n = int(options.get("vehicles", 2))
    spread = float(options.get("spread_s", 0.08))
    if not 2 <= n <= 3:
        raise ValueError(f"scenario 'side_by_side': vehicles must be 2 or 3, got {n}")
    lanes = rng.sample([0, 1, 2], n) if n == 2 and seed % 2 else [0, 1, 2][:n]
    lanes = sorted(lanes)
    if n == 2 and lanes[1] - lanes[0] != 1:
        lanes = [lanes[0], lanes[0] + 1]
    specs = []
    for k, lane in enumerate(lanes):
        route = plan_route(index, ["e_west", "e_link"], start_lane_id=f"e_west_{lane}", start_s_m=130.0,
                           to_lanes=[f"e_link_{lane}"], end_s_m=60.0)
        specs.append(VehicleSpec(f"car{k}", route, depart_s=2.0 + rng.uniform(0.0, spread), initial_speed_mps=12.0,
                                 driver=_driver(options, seed, k, ABREAST_STYLE, desired_speed_factor=12.0 / 16.67),
                                 **_base(options, seed, k)))
    return Scenario("side_by_side", seed, specs, 16.0, f"{n} cars side by side in e_west lanes {lanes}",
                    {"lanes": lanes})


def traffic(index: RoadIndex, seed: int, **options: Any) -> Scenario:
    _check_options("traffic", options, {"vehicles", "duration_s", "headway_s", "lane_change_rate"})
    rng = random.Random(seed)
    n = int(options.get("vehicles", 20))
    duration = float(options.get("duration_s", 60.0))
    headway = float(options.get("headway_s", 1.0))
    lc_rate = float(options.get("lane_change_rate", 0.5))
    if n < 1 or duration <= 0.0:
        raise ValueError(f"scenario 'traffic': need vehicles >= 1 and duration_s > 0, got {n}, {duration}")
    specs: list[VehicleSpec] = []
    k = 0
    spawn_window = max(duration * 0.6, 1.0)
    while k < n:
        group = rng.choice(("single", "single", "platoon", "side_by_side"))
        t_dep = rng.uniform(0.0, spawn_window)
        route = random_route(index, rng)
        first = route.legs[0]
        speed_factor = rng.uniform(0.8, 1.0)
        if group == "side_by_side" and first.section_id is not None and first.entry_lane_id is not None:
            other = adjacent_lane(index, first.entry_lane_id, rng.choice((-1, 1)), 0.0)
            if other is not None and k + 1 < n:
                ids = route.section_ids
                conns = list(route.connections)
                for lane_id, dt in ((first.entry_lane_id, 0.0), (other.id, rng.uniform(0.0, 0.15))):
                    r2 = build_route(index, ids, conns, lane_id)
                    specs.append(_traffic_spec(index, r2, f"v{k:04d}", t_dep + dt, speed_factor, rng, lc_rate,
                                               options, seed, k))
                    k += 1
                continue
        count = min(rng.randint(2, 4), n - k) if group == "platoon" else 1
        for j in range(count):
            specs.append(_traffic_spec(index, route, f"v{k:04d}", t_dep + j * headway, speed_factor, rng, lc_rate,
                                       options, seed, k, follower=j > 0, headway_s=headway))
            k += 1
    return Scenario("traffic", seed, specs, duration, f"{n} cars on random routes", {"vehicles": n})


def _traffic_spec(index: RoadIndex, route: Any, vid: str, depart_s: float, speed_factor: float, rng: random.Random,
                  lc_rate: float, options: dict[str, Any], seed: int, k: int, *, follower: bool = False,
                  headway_s: float = 1.0) -> VehicleSpec:
    changes = []
    for leg in route.legs:
        if leg.kind != "section" or leg.length_m < 150.0 or rng.random() > lc_rate or leg.entry_lane_id is None:
            continue
        s_at = rng.uniform(30.0, max(31.0, leg.length_m - 120.0))
        dirs = [d for d in (-1, 1) if adjacent_lane(index, leg.entry_lane_id, d, s_at) is not None]
        if dirs:
            changes.append(LaneChangeSpec(leg.key, s_at, rng.choice(dirs), rng.uniform(4.0, 6.0)))
            break
    speed = speed_factor * route.legs[0].speed_limit_mps
    gap_time = max(0.5, headway_s - 6.6 / max(speed, 1.0)) if follower else 1.2
    drv = _driver(options, seed, k, desired_speed_factor=speed_factor, time_headway_s=gap_time)
    return VehicleSpec(vid, route, depart_s=depart_s, initial_speed_mps=speed, driver=drv,
                       lane_changes=tuple(changes), **_base(options, seed, k))


ScenarioFn = Callable[..., Scenario]
SCENARIOS: dict[str, ScenarioFn] = {
    "lane_change": lane_change,
    "turn": turn,
    "corridor": corridor,
    "platoon": platoon,
    "side_by_side": side_by_side,
    "traffic": traffic,
}


def build_scenario(name: str, index: RoadIndex, seed: int = 0, **options: Any) -> Scenario:
    """The named scenario for a seed (``ValueError`` for an unknown name or option)."""
    try:
        fn = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None
    try:
        return fn(index, seed, **options)
    except (TypeError, ValueError) as exc:  # e.g. int("abc") of an option: say which options were given
        given = ", ".join(f"{k}={v!r}" for k, v in options.items() if k not in ("sensors", "profile"))
        if not given or str(exc).startswith(f"scenario {name!r}"):
            raise
        raise ValueError(f"scenario {name!r} with option(s) {given}: {exc}") from None


def with_sensors(scenario: Scenario, sensors: SensorConfig) -> Scenario:
    """The same scenario with every vehicle's sensor model replaced."""
    return replace(scenario, vehicles=[replace(v, sensors=sensors) for v in scenario.vehicles])
