"""Simulate a world once, replay it into OBU cores of several methods and calibration modes (pure, no I/O).

The simulated world does not depend on the OBUs (they only listen: CAN frames and calibration messages flow one
way), so one trial's world can be recorded once, as :class:`WorldTape`, and replayed into the trackers of every
method (``paper``, ``ours``) and calibration mode (``loop``, ``virtual``) of the paper's experiments
(:mod:`sim.paper_trials`): the same :class:`sim.closed_loop.VehicleRun` s as :func:`sim.closed_loop.run_closed_loop`
with ``association="own"`` (a test checks that they are identical), for one world simulation instead of one per
run (the world is ~2/3 of a closed-loop run's time).

:func:`record_world` steps the world report period by report period exactly like the closed loop and keeps, per
step: the departures, each loop event's calibration message for the vehicle that caused it (``sender_id`` = the
RSU, ``seq`` per RSU, delivered ``latency_s`` after the on time) with the virtual calibration fix at that moment
(:func:`sim.virtual_calibration.virtual_fix`), the CAN frames by vehicle, and the active vehicles; at the end the
ground truth. :func:`replay_closed_loop` feeds that into fresh trackers with the closed loop's own delivery,
reporting and scoring functions.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from obu.profile import VehicleProfile
from obu.reckoning.types import LearnedParams, LoopFix
from obu.tracker import TrackerConfig
from protocol.calibration import CalibrationMessage
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from sim.closed_loop import (
    Calibration,
    StartHint,
    VehicleRun,
    VirtualFixSigmas,
    _deliver,
    _new_vehicle,
    _score,
    _Vehicle,
    _VirtualFix,
)
from sim.detectors import ActuationTruth
from sim.ecu import EcuModel
from sim.scenarios import Scenario
from sim.truth import TruthSeries
from sim.virtual_calibration import virtual_fix
from sim.world import World, WorldConfig

__all__ = ["TapeStep", "WorldTape", "record_world", "replay_closed_loop"]


@dataclass(frozen=True, slots=True)
class TapeStep:
    """One report period of a recorded world: ``deliveries`` are (vehicle ID, delivery time ns, message, virtual
    fix), ``frames`` (bus time ns, arbitration ID, data) by vehicle."""

    t_ns: int
    departed: tuple[str, ...]
    deliveries: tuple[tuple[str, int, CalibrationMessage, LoopFix], ...]
    frames: dict[str, list[tuple[int, int, bytes]]]
    active: frozenset[str]


@dataclass(slots=True)
class WorldTape:
    """A recorded world (see the module docstring); ``world`` is the world after the run (specs, truth)."""

    scenario: Scenario
    world: World
    steps: list[TapeStep] = field(default_factory=list)
    truth_of: dict[tuple[str, int], ActuationTruth] = field(default_factory=dict)
    truths: dict[str, TruthSeries] = field(default_factory=dict)


def record_world(index: RoadIndex, scenario: Scenario, *, profiles: Mapping[str, VehicleProfile],
                 world_config: WorldConfig | None = None, rate_hz: float = 10.0, latency_s: float = 0.005,
                 virtual_sigmas: VirtualFixSigmas | None = None, models: Mapping[str, EcuModel] | None = None
                 ) -> WorldTape:
    """Simulate ``scenario`` once, stepping as :func:`sim.closed_loop.run_closed_loop` does at ``rate_hz``."""
    if not rate_hz > 0.0:
        raise ValueError(f"record_world: rate_hz must be > 0, got {rate_hz}")
    if not latency_s >= 0.0:
        raise ValueError(f"record_world: latency_s must be >= 0, got {latency_s}")
    mdl = dict(models) if models is not None else {n: EcuModel(p) for n, p in profiles.items()}
    world = World(index, mdl, world_config or WorldConfig(), scenario.vehicles)
    tape = WorldTape(scenario, world)
    v_sig = virtual_sigmas if virtual_sigmas is not None else VirtualFixSigmas()
    period_ns = max(round(1e9 / rate_hz), world.config.physics_dt_ns)
    latency_ns = round(latency_s * 1e9)
    t_end = world.config.t0_ns + round(scenario.duration_s * 1e9)
    rsu_seq: dict[str, int] = {}
    departed: set[str] = set()
    max_extra_ns = world.config.truth_period_ns + world.config.physics_dt_ns
    while world.t_ns < t_end:
        step = world.advance_to(min(world.t_ns + period_ns, t_end))
        if step.t_ns == step.t_from_ns:
            break
        departed.update(step.departed)
        deliveries = []
        for ev in step.events:
            act = ev.actuation
            seq = rsu_seq.get(act.rsu_id, 0)
            rsu_seq[act.rsu_id] = seq + 1
            msg = build_calibration(index, act, sender_id=act.rsu_id, seq=seq, sent_at_ns=act.on_time_ns + latency_ns)
            tape.truth_of[(msg.loop_id, msg.actuate_time_ns)] = ev.truth
            vid = ev.truth.vehicle_id
            if vid in departed:
                fix = virtual_fix(world.truth(vid), msg.actuate_time_ns, v_sig, max_extrapolation_ns=max_extra_ns)
                deliveries.append((vid, act.on_time_ns + latency_ns, msg, fix))
        frames: dict[str, list[tuple[int, int, bytes]]] = {}
        for fr in step.frames:
            frames.setdefault(fr.vehicle_id, []).append((fr.t_ns, fr.arbitration_id, fr.data))
        tape.steps.append(TapeStep(step.t_ns, tuple(step.departed), tuple(deliveries), frames,
                                   frozenset(world.active_ids)))
    tape.truths = {vid: world.truth(vid) for vid in world.vehicle_ids()}
    return tape


def _plain(_veh: _Vehicle, fn: Callable[..., Any], *args: Any) -> Any:
    """The closed loop's ``timed`` without a timer."""
    return fn(*args)


def replay_closed_loop(index: RoadIndex, tape: WorldTape, *, method: str = "ours",
                       profiles: Mapping[str, VehicleProfile], calibration: Calibration = "loop",
                       tracker_config: TrackerConfig | None = None,
                       params_by_vehicle: Mapping[str, LearnedParams] | None = None) -> list[VehicleRun]:
    """The closed-loop runs of ``tape``'s world for one method and calibration mode (``association="own"``): the
    same as :func:`sim.closed_loop.run_closed_loop` on the tape's scenario and world configuration."""
    if method not in ("ours", "paper"):
        raise ValueError(f"replay_closed_loop: method must be 'ours' or 'paper', got {method!r}")
    if calibration not in ("loop", "virtual"):
        raise ValueError(f"replay_closed_loop: calibration must be 'loop' or 'virtual', got {calibration!r}")
    base = tracker_config if tracker_config is not None else TrackerConfig()
    params = dict(params_by_vehicle or {})
    hint = StartHint()
    world = tape.world
    vehicles: dict[str, _Vehicle] = {}
    order = 0
    for st in tape.steps:
        for vid in st.departed:
            spec = world.spec(vid)
            vehicles[vid] = _new_vehicle(index, world, vid, profiles[spec.profile], method, base, params.get(vid),
                                         "own", hint, tape.scenario.seed)
        for vid, at_ns, msg, fix in st.deliveries:
            if vid in vehicles:
                item: CalibrationMessage | _VirtualFix = _VirtualFix(msg, fix) if calibration == "virtual" else msg
                heapq.heappush(vehicles[vid].inbox, (at_ns, order, item))
                order += 1
        for vid, veh in vehicles.items():
            tr = veh.tracker
            for t_f, arb, data in st.frames.get(vid, ()):
                _deliver(veh, t_f, inclusive=False, timed=_plain)
                sample = veh.decoder.feed(arb, data, t_f)
                if sample is not None:
                    tr.on_sample(sample)
            _deliver(veh, st.t_ns, inclusive=True, timed=_plain)
            if vid in st.active and tr.counters["samples"] > 0:
                veh.reports.append(tr.report(st.t_ns))
            veh.outcomes.extend(tr.drain_outcomes())
    runs = []
    for vid, veh in vehicles.items():
        veh.tracker.flush(world.t_ns)
        veh.outcomes.extend(veh.tracker.drain_outcomes())
        spec = world.spec(vid)
        runs.append(_score(index, tape.truths[vid], veh, method, spec.sensors.name, tape.truth_of, False,
                           spec.route.legs))
    return runs
