"""Closed-loop evaluation: the simulated world drives real OBU cores, scored against the ground truth (pure).

:func:`run_closed_loop` builds a :class:`sim.world.World` for a scenario and steps it report period by report
period. Each vehicle's CAN frames go through its own :class:`obu.can.decoder.FrameDecoder` into its own
:class:`obu.tracker.Tracker`; each detector event becomes the calibration message its RSU broadcasts
(:func:`rsu.calibration.build_calibration`, ``sender_id`` = the RSU, ``seq`` per RSU, sent ``latency_s`` after the
reported on time, delivered then). ``clock_skew_s`` puts the RSUs' clock that far ahead of the vehicles' CAN clock
(negative: behind): every message's times (``actuate_time_ns``, ``off_time_ns``, ``sent_at_ns``) are shifted by it,
while delivery stays physical (the real on time plus ``latency_s``). Delivery (``association``):

* ``"own"``: a message reaches only the vehicle whose body caused the actuation (per the sim's
  :class:`sim.detectors.ActuationTruth`): it measures reckoning alone, association cannot fail. The trackers
  acquire on their first crossing (:attr:`obu.association.AcquireMode.FIRST`).
* ``"all"``: every message reaches every vehicle's tracker (a realistic broadcast); the trackers must reject the
  crossings of others. Acquisition then needs a hint: method ``ours`` is given its **departure pose** from the sim
  (:meth:`obu.tracker.Tracker.set_start_pose`) with the sigmas of :class:`StartHint` (default 2 m along, 0.5 m
  across, 0.02 rad: a position remembered from the end of the last trip, e.g. a parking bay, or a coarse
  localisation; the lane is known), the hint being the true departure pose plus an error drawn with those sigmas
  (seeded by the scenario seed and the vehicle ID). The paper's method cannot use a pose: it gets the departure
  section and lane as the start hint (:attr:`~obu.association.AcquireMode.HINT`).

What a calibration tells the vehicle (``calibration``):

* ``"loop"``: the real thing. The RSU's :class:`~protocol.calibration.CalibrationMessage` goes through the
  tracker's checks and association, and its fix (:func:`obu.fixes.build_fix`) says "the front bumper was on the
  loop's entry edge, at the lane centre, parallel to the lane": the along-road position is known to the detector's
  timing, but neither where in the lane the car was (a driver wanders ~0.1-0.2 m) nor its heading (a car still
  turning out of an intersection crosses the loop at an angle).
* ``"virtual"`` (``association="own"`` only): a driving simulator's virtual calibration point, as in the paper's
  driving-simulator trials (section 4.2, "virtual calibration points were set at outbound lanes of each
  intersection"). It fires where and when the loop would (the same detector event and timing: ``t_ns`` = the
  message's ``actuate_time_ns``, delivered ``latency_s`` after it), but its :class:`~obu.reckoning.types.LoopFix`
  is the sim's **exact pose** at that time: the true front bumper centre and body heading (quadratic interpolation
  of the 20 ms truth snapshots, extrapolated by at most one snapshot period past the last one: errors well below a
  millimetre), with the sigmas of :class:`VirtualFixSigmas` (the simulator's own resolution). It reaches the
  tracker through :meth:`obu.tracker.Tracker.on_own_fix` (no association; the loop's section, zone start and lane
  seed the map matcher as a crossing does). For the paper's method the dynamic frame is then placed at the actual
  pose and its step 3 (x = v * t_latency, y = 0, omega = 0) applies there. This measures reckoning from an exact
  calibration, which is what the paper's Table 5 measures (its Figures 13/14 start reckoned and actual
  trajectories at the same point); ``"loop"`` measures what a real loop gives.

At every report time (a grid of ``1 / rate_hz`` from the world start) each active vehicle's tracker reports, and
the report's front bumper is compared with the truth's front bumper at that time (the truth is snapshotted every
20 ms; a report period that is a multiple of it hits snapshots exactly, otherwise positions are interpolated and
the lane is taken from the snapshot at or before). Error components, metres (report minus truth):

* ``along_m`` / ``across_m``: along and across (left +) the **true lane direction** at the truth point (the
  section's reference line, or the connection path inside an intersection, at the truth's arc length);
* ``x_m`` / ``y_m``: the paper's Table 5 components: ``x`` along the true **vehicle heading**, ``y`` perpendicular
  to it (left +). The paper labels its y "lane heading"; along the lane heading itself is ``along_m``.

Lane correctness counts only reports that carry a position and samples whose truth has a lane (not inside an
intersection box); two lanes joined by a continuation (a connection without a path: one physical lane across a
section boundary) count as the same lane. Association outcomes per (vehicle, message): the vehicle's own crossing
is ``correct`` (accepted), ``missed`` (rejected) or ``ambiguous``; another vehicle's crossing is ``wrong`` when
accepted, else ``rejected`` (as it should be). No files, no clock: the optional ``timer`` (e.g.
``time.perf_counter``) is only used to measure the tracker's cost per sample.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import numpy as np
import numpy.typing as npt

from obu.association import AcquireMode, Decision
from obu.can.decoder import FrameDecoder
from obu.profile import VehicleProfile, builtin_profile_path, load_profile
from obu.reckoning.types import LearnedParams, LoopFix
from obu.tracker import CalibrationOutcome, Tracker, TrackerConfig
from protocol.calibration import CalibrationMessage
from protocol.position import PositionReport
from road_db.index import RoadIndex
from rsu.calibration import build_calibration
from sim.detectors import ActuationTruth
from sim.ecu import EcuModel
from sim.scenarios import Scenario
from sim.truth import TruthSeries
from sim.virtual_calibration import VirtualFixSigmas, virtual_fix
from sim.world import World, WorldConfig

__all__ = ["AssociationRecord", "Calibration", "StartHint", "VehicleRun", "VirtualFixSigmas", "run_closed_loop",
           "summarise", "virtual_fix"]

FloatArray = npt.NDArray[np.float64]
_T = TypeVar("_T")
Association = Literal["own", "all"]
Calibration = Literal["loop", "virtual"]
OUTCOMES = ("correct", "missed", "ambiguous", "wrong", "rejected")
DISTANCE_BINS_M = (0.0, 50.0, 100.0, 200.0, 300.0, math.inf)


@dataclass(frozen=True, slots=True)
class StartHint:
    """1-sigma uncertainty of the departure pose given to method ``ours`` with ``association="all"``."""

    sigma_along_m: float = 2.0
    sigma_across_m: float = 0.5
    sigma_heading_rad: float = 0.02


@dataclass(frozen=True, slots=True)
class _VirtualFix:
    """A virtual calibration point: the loop event's message (where, when) and the exact-pose fix."""

    msg: CalibrationMessage
    fix: LoopFix


@dataclass(frozen=True, slots=True)
class AssociationRecord:
    """What one vehicle's tracker did with one calibration message (see the module docstring)."""

    loop_id: str
    actuate_time_ns: int
    caused_by: str
    own: bool
    decision: str
    reason: str
    outcome: str


@dataclass(slots=True)
class VehicleRun:
    """One vehicle's closed-loop run: one row per report (arrays), association records, counters.

    Errors are report minus truth at the front bumper, metres (NaN where the report has no position); ``sigma_*``
    the report's own 1-sigma; ``since_cal_m`` / ``since_cal_s`` the distance and time since the last applied
    calibration (NaN before one); ``lane_correct`` is 1.0 / 0.0, NaN where not counted (no position or no truth
    lane); ``status`` the report's status string.
    """

    vehicle_id: str
    method: str
    sensors: str
    t_ns: npt.NDArray[np.int64]
    along_m: FloatArray
    across_m: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    sigma_along_m: FloatArray
    sigma_across_m: FloatArray
    since_cal_m: FloatArray
    since_cal_s: FloatArray
    lane_correct: FloatArray
    report_lane: npt.NDArray[np.str_]
    truth_lane: npt.NDArray[np.str_]
    status: npt.NDArray[np.str_]
    in_intersection: npt.NDArray[np.bool_]
    association: list[AssociationRecord] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    learned: LearnedParams | None = None
    sensor_errors: dict[str, float] = field(default_factory=dict)
    samples: int = 0
    tracker_s: float = math.nan

    @property
    def positioned(self) -> npt.NDArray[np.bool_]:
        """Reports that carry a position (the tracker was calibrated)."""
        return np.asarray(np.isfinite(self.along_m))

    @property
    def cost_us_per_sample(self) -> float:
        """Tracker time (samples, calibrations and reports) per motion sample, microseconds (NaN if not timed)."""
        return self.tracker_s / self.samples * 1e6 if self.samples else math.nan

    def outcome_counts(self) -> dict[str, int]:
        out = dict.fromkeys(OUTCOMES, 0)
        for rec in self.association:
            out[rec.outcome] += 1
        return out


@dataclass(slots=True)
class _Vehicle:
    vehicle_id: str
    tracker: Tracker
    decoder: FrameDecoder
    inbox: list[tuple[int, int, CalibrationMessage | _VirtualFix]] = field(default_factory=list)
    reports: list[PositionReport] = field(default_factory=list)
    outcomes: list[CalibrationOutcome] = field(default_factory=list)
    elapsed_s: float = 0.0


def _default_profiles(scenario: Scenario) -> dict[str, VehicleProfile]:
    return {name: load_profile(builtin_profile_path(name)) for name in {v.profile for v in scenario.vehicles}}


def run_closed_loop(
    index: RoadIndex,
    scenario: Scenario,
    *,
    method: str = "ours",
    rate_hz: float = 10.0,
    tracker_config: TrackerConfig | None = None,
    params_by_vehicle: Mapping[str, LearnedParams] | None = None,
    association: Association = "own",
    latency_s: float = 0.005,
    profiles: Mapping[str, VehicleProfile] | None = None,
    world_config: WorldConfig | None = None,
    duration_s: float | None = None,
    start_hint: StartHint | None = None,
    timer: Callable[[], float] | None = None,
    calibration: Calibration = "loop",
    virtual_sigmas: VirtualFixSigmas | None = None,
    clock_skew_s: float = 0.0,
) -> list[VehicleRun]:
    """Run ``scenario`` closed loop (see the module docstring); one :class:`VehicleRun` per departed vehicle.

    ``calibration`` is ``"loop"`` (the RSUs' calibration messages) or ``"virtual"`` (the sim's exact pose at each
    loop event, with ``virtual_sigmas``; needs ``association="own"``).

    ``tracker_config`` is every tracker's base configuration (its association acquisition settings are replaced
    per the ``association`` mode); ``params_by_vehicle`` optional learned parameters per vehicle ID (e.g. from a
    previous trip); ``profiles`` the vehicle profiles by name (default: the built-in ones the scenario names).
    """
    if method not in ("ours", "paper"):
        raise ValueError(f"run_closed_loop: method must be 'ours' or 'paper', got {method!r}")
    if association not in ("own", "all"):
        raise ValueError(f"run_closed_loop: association must be 'own' or 'all', got {association!r}")
    if calibration not in ("loop", "virtual"):
        raise ValueError(f"run_closed_loop: calibration must be 'loop' or 'virtual', got {calibration!r}")
    if calibration == "virtual" and association != "own":
        raise ValueError("run_closed_loop: calibration='virtual' needs association='own' (a virtual calibration "
                         f"point belongs to the vehicle that reached it), got association={association!r}")
    if not rate_hz > 0.0:
        raise ValueError(f"run_closed_loop: rate_hz must be > 0, got {rate_hz}")
    if not latency_s >= 0.0:
        raise ValueError(f"run_closed_loop: latency_s must be >= 0, got {latency_s}")
    if not math.isfinite(clock_skew_s) or (clock_skew_s != 0.0 and calibration == "virtual"):
        raise ValueError(f"run_closed_loop: clock_skew_s must be finite and needs calibration='loop', got "
                         f"{clock_skew_s} with calibration={calibration!r}")
    profs = dict(profiles) if profiles is not None else _default_profiles(scenario)
    missing = {v.profile for v in scenario.vehicles} - set(profs)
    if missing:
        raise ValueError(f"run_closed_loop: no profile for {sorted(missing)} (have {sorted(profs)})")
    hint = start_hint if start_hint is not None else StartHint()
    v_sig = virtual_sigmas if virtual_sigmas is not None else VirtualFixSigmas()
    world = World(index, {n: EcuModel(p) for n, p in profs.items()}, world_config or WorldConfig(),
                  scenario.vehicles)
    base = tracker_config if tracker_config is not None else TrackerConfig()
    params = dict(params_by_vehicle or {})
    vehicles: dict[str, _Vehicle] = {}
    truth_of: dict[tuple[str, int], ActuationTruth] = {}
    rsu_seq: dict[str, int] = {}
    period_ns = max(round(1e9 / rate_hz), world.config.physics_dt_ns)
    latency_ns = round(latency_s * 1e9)
    skew_ns = round(clock_skew_s * 1e9)
    total_s = scenario.duration_s if duration_s is None else duration_s
    t_end = world.config.t0_ns + round(total_s * 1e9)
    order = 0
    clock = timer

    def timed(veh: _Vehicle, fn: Callable[..., _T], *args: Any) -> _T:
        if clock is None:
            return fn(*args)
        t0 = clock()
        out = fn(*args)
        veh.elapsed_s += clock() - t0
        return out

    while world.t_ns < t_end:
        step = world.advance_to(min(world.t_ns + period_ns, t_end))
        if step.t_ns == step.t_from_ns:
            break
        for vid in step.departed:
            spec = world.spec(vid)
            vehicles[vid] = _new_vehicle(index, world, vid, profs[spec.profile], method, base, params.get(vid),
                                         association, hint, scenario.seed)
        for ev in step.events:
            act = ev.actuation
            seq = rsu_seq.get(act.rsu_id, 0)
            rsu_seq[act.rsu_id] = seq + 1
            rsu_act = act if not skew_ns else act.model_copy(update={  # the event as the RSU's clock stamps it
                "on_time_ns": act.on_time_ns + skew_ns,
                "off_time_ns": None if act.off_time_ns is None else act.off_time_ns + skew_ns})
            msg = build_calibration(index, rsu_act, sender_id=act.rsu_id, seq=seq,
                                    sent_at_ns=rsu_act.on_time_ns + latency_ns)
            truth_of[(msg.loop_id, msg.actuate_time_ns)] = ev.truth
            targets = vehicles.values() if association == "all" else (
                [vehicles[ev.truth.vehicle_id]] if ev.truth.vehicle_id in vehicles else [])
            item: CalibrationMessage | _VirtualFix = msg
            if calibration == "virtual" and ev.truth.vehicle_id in vehicles:
                item = _VirtualFix(msg, virtual_fix(world.truth(ev.truth.vehicle_id), msg.actuate_time_ns, v_sig,
                                                    max_extrapolation_ns=world.config.truth_period_ns
                                                    + world.config.physics_dt_ns))
            for veh in targets:
                heapq.heappush(veh.inbox, (act.on_time_ns + latency_ns, order, item))  # physical delivery
                order += 1
        by_vehicle: dict[str, list[tuple[int, int, bytes]]] = {}
        for fr in step.frames:
            by_vehicle.setdefault(fr.vehicle_id, []).append((fr.t_ns, fr.arbitration_id, fr.data))
        active = set(world.active_ids)
        for vid, veh in vehicles.items():
            tr = veh.tracker
            for t_f, arb, data in by_vehicle.get(vid, ()):
                _deliver(veh, t_f, inclusive=False, timed=timed)
                sample = veh.decoder.feed(arb, data, t_f)
                if sample is not None:
                    timed(veh, tr.on_sample, sample)
            _deliver(veh, step.t_ns, inclusive=True, timed=timed)
            if vid in active and tr.counters["samples"] > 0:
                veh.reports.append(timed(veh, tr.report, step.t_ns))
            veh.outcomes.extend(tr.drain_outcomes())
    runs = []
    for vid, veh in vehicles.items():
        veh.tracker.flush(world.t_ns)
        veh.outcomes.extend(veh.tracker.drain_outcomes())
        spec = world.spec(vid)
        runs.append(_score(index, world.truth(vid), veh, method, spec.sensors.name, truth_of,
                           clock is not None, spec.route.legs))
    return runs


def _new_vehicle(index: RoadIndex, world: World, vid: str, profile: VehicleProfile, method: str,
                 base: TrackerConfig, params: LearnedParams | None, association: Association,
                 hint: StartHint, seed: int) -> _Vehicle:
    spec = world.spec(vid)
    leg = spec.route.legs[0]
    assoc = base.association
    if association == "own":
        assoc = assoc.model_copy(update={"acquire": AcquireMode.FIRST})
    elif method == "ours":
        assoc = assoc.model_copy(update={"acquire": AcquireMode.POSE})
    else:
        assoc = assoc.model_copy(update={"acquire": AcquireMode.HINT, "start_section_id": leg.section_id,
                                         "start_lane_id": leg.entry_lane_id})
    update: dict[str, object] = {"association": assoc}
    if method == "paper":  # no integrity monitoring in the paper: never lost by our covariance envelope of its
        update.update(lost_sigma_across_m=1e9, lost_sigma_along_m=1e9)  # method (a lost report claims no lane)
    cfg = base.model_copy(update=update)
    tracker = Tracker(index, profile, method=method, vehicle_id=vid, config=cfg, params=params)
    if association == "all" and method == "ours":
        lane_id = leg.entry_lane_id
        offset = index.lane(lane_id).centre_offset_m if lane_id is not None else 0.0
        x, y, th = leg.line.pose_at(leg.s_start_m, offset)  # the front axle starts here (sim.world)
        # the hint is the truth plus an error drawn with the stated sigmas (an exact hint would flatter the result)
        rng = random.Random(zlib.crc32(f"{seed}:{vid}".encode()))
        e_al, e_ac = rng.gauss(0.0, hint.sigma_along_m), rng.gauss(0.0, hint.sigma_across_m)
        th_hint = th + rng.gauss(0.0, hint.sigma_heading_rad)
        wheelbase = profile.geometry.wheelbase_m
        x += e_al * math.cos(th) - e_ac * math.sin(th)
        y += e_al * math.sin(th) + e_ac * math.cos(th)
        tracker.set_start_pose(world.t_ns, x - wheelbase * math.cos(th_hint), y - wheelbase * math.sin(th_hint),
                               th_hint,
                               sigma_along_m=hint.sigma_along_m, sigma_across_m=hint.sigma_across_m,
                               sigma_heading_rad=hint.sigma_heading_rad)
    return _Vehicle(vid, tracker, FrameDecoder(profile))


def _deliver(veh: _Vehicle, until_ns: int, *, inclusive: bool, timed: Callable[..., Any]) -> None:
    box = veh.inbox
    tr = veh.tracker
    while box and (box[0][0] < until_ns or (inclusive and box[0][0] == until_ns)):
        at, _, item = heapq.heappop(box)
        if isinstance(item, _VirtualFix):
            msg = item.msg
            timed(veh, lambda fix=item.fix, t=at, m=msg: tr.on_own_fix(
                fix, t, section_id=m.section_id, s_m=m.zone.start_s_m, lane_id=m.lane_id, source_id="virtual",
                loop_id=m.loop_id))
        else:
            timed(veh, tr.on_calibration, item, at)


def _lane_headings(truth: TruthSeries, legs: Sequence[Any]) -> FloatArray:
    """True lane direction at each truth row: the heading of the route leg's line at the truth's arc length."""
    out = np.array(truth.heading_rad, dtype=np.float64, copy=True)
    if not len(truth):
        return out
    s0 = np.array([leg.route_s0_m for leg in legs])
    rs = np.asarray(truth.route_s_m, dtype=np.float64)
    ok = np.isfinite(rs) & np.isfinite(truth.s_m)
    k = np.clip(np.searchsorted(s0, rs, side="right") - 1, 0, len(legs) - 1)
    for j in np.unique(k[ok]):
        sel = np.flatnonzero(ok & (k == j))
        line = legs[int(j)].line
        out[sel] = line.headings_at(np.clip(truth.s_m[sel], 0.0, line.length_m))
    return out


def _continuations(index: RoadIndex) -> set[tuple[str, str]]:
    """Pairs of lane IDs that are one physical lane across a section boundary (a connection with no path)."""
    out: set[tuple[str, str]] = set()
    for inter in index.db.intersections:
        for conn in inter.connections:
            if index.connection_polyline(conn) is None:
                out.add((conn.from_lane, conn.to_lane))
                out.add((conn.to_lane, conn.from_lane))
    return out


def _classify(outcome: CalibrationOutcome, vid: str, truth_of: Mapping[tuple[str, int], ActuationTruth]
              ) -> AssociationRecord:
    tru = truth_of.get((outcome.loop_id, outcome.actuate_time_ns))
    caused = tru.vehicle_id if tru is not None else ""
    own = caused == vid
    dec = outcome.decision
    if own:
        kind = {Decision.ACCEPTED: "correct", Decision.AMBIGUOUS: "ambiguous"}.get(dec, "missed")
    else:
        kind = "wrong" if dec is Decision.ACCEPTED else "rejected"
    return AssociationRecord(outcome.loop_id, outcome.actuate_time_ns, caused, own, dec.value, outcome.reason, kind)


def _score(index: RoadIndex, truth: TruthSeries, veh: _Vehicle, method: str, sensors: str,
           truth_of: Mapping[tuple[str, int], ActuationTruth], timed: bool, legs: Sequence[Any]) -> VehicleRun:
    reps = [r for r in veh.reports if len(truth) and truth.t_ns[0] <= r.t_ns <= truth.t_ns[-1]]
    same_lane = _continuations(index)
    n = len(reps)
    t = np.array([r.t_ns for r in reps], dtype=np.int64)
    nan = np.full(n, np.nan)
    rx = np.array([np.nan if r.x_m is None else r.x_m for r in reps], dtype=np.float64)
    ry = np.array([np.nan if r.y_m is None else r.y_m for r in reps], dtype=np.float64)
    sig_a = np.array([np.nan if r.sigma_along_m is None else r.sigma_along_m for r in reps], dtype=np.float64)
    sig_c = np.array([np.nan if r.sigma_across_m is None else r.sigma_across_m for r in reps], dtype=np.float64)
    since_m = np.array([np.nan if r.provenance is None else r.provenance.distance_since_m for r in reps])
    since_s = np.array([np.nan if r.provenance is None else r.provenance.time_since_s for r in reps])
    rep_lane = np.array([r.lane_id or "" for r in reps], dtype="<U64")
    status = np.array([r.status.value for r in reps], dtype="<U16")
    if n:
        fx, fy = truth.at(t, "front_x_m"), truth.at(t, "front_y_m")
        j = np.clip(np.searchsorted(truth.t_ns, t, side="right") - 1, 0, len(truth) - 1)
        lane_h = _lane_headings(truth, legs)[j]
        veh_h = truth.heading_rad[j]
        tru_lane = truth.lane_id[j].astype("<U64")
        inter = truth.in_intersection[j]
        ex, ey = rx - fx, ry - fy
        along = np.cos(lane_h) * ex + np.sin(lane_h) * ey
        across = -np.sin(lane_h) * ex + np.cos(lane_h) * ey
        x_e = np.cos(veh_h) * ex + np.sin(veh_h) * ey
        y_e = -np.sin(veh_h) * ex + np.cos(veh_h) * ey
        counted = np.isfinite(rx) & (tru_lane != "")
        same = np.array([a == b or (a, b) in same_lane for a, b in zip(rep_lane.tolist(), tru_lane.tolist(),
                                                                       strict=True)], dtype=np.float64)
        lane_ok = np.where(counted, same, np.nan)
    else:
        along = across = x_e = y_e = lane_ok = nan
        tru_lane = np.zeros(0, dtype="<U64")
        inter = np.zeros(0, dtype=bool)
    return VehicleRun(
        vehicle_id=veh.vehicle_id, method=method, sensors=sensors, t_ns=t, along_m=along, across_m=across,
        x_m=x_e, y_m=y_e, sigma_along_m=sig_a, sigma_across_m=sig_c, since_cal_m=since_m, since_cal_s=since_s,
        lane_correct=lane_ok, report_lane=rep_lane, truth_lane=tru_lane, status=status,
        in_intersection=np.asarray(inter, dtype=bool),
        association=[_classify(o, veh.vehicle_id, truth_of) for o in veh.outcomes],
        counters=dict(veh.tracker.counters), learned=veh.tracker.learned(), sensor_errors=dict(truth.sensor_errors),
        samples=veh.tracker.counters["samples"], tracker_s=veh.elapsed_s if timed else math.nan,
    )


# -- summary -------------------------------------------------------------------------------------------------------
def _stats(values: FloatArray) -> dict[str, float]:
    v = np.abs(values[np.isfinite(values)])
    if not len(v):
        return {"n": 0, "mean": math.nan, "p50": math.nan, "p95": math.nan, "max": math.nan, "bias": math.nan}
    signed = values[np.isfinite(values)]
    return {"n": len(v), "mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max()), "bias": float(signed.mean())}


def _coverage(err: FloatArray, sigma: FloatArray) -> dict[str, float]:
    ok = np.isfinite(err) & np.isfinite(sigma) & (sigma > 0.0)
    if not ok.any():
        return {"within_1sigma": math.nan, "within_2sigma": math.nan}
    r = np.abs(err[ok]) / sigma[ok]
    return {"within_1sigma": float(np.mean(r <= 1.0)), "within_2sigma": float(np.mean(r <= 2.0))}


def _block(along: FloatArray, across: FloatArray, x: FloatArray, y: FloatArray, lane: FloatArray,
           sig_a: FloatArray, sig_c: FloatArray) -> dict[str, Any]:
    counted = lane[np.isfinite(lane)]
    return {
        "samples": int(np.isfinite(along).sum()),
        "along": _stats(along), "across": _stats(across), "x": _stats(x), "y": _stats(y),
        "lane_correct_pct": float(100.0 * counted.mean()) if len(counted) else math.nan,
        "lane_samples": len(counted),
        "coverage_along": _coverage(along, sig_a), "coverage_across": _coverage(across, sig_c),
    }


def summarise(runs: Sequence[VehicleRun], bins_m: Sequence[float] = DISTANCE_BINS_M) -> dict[str, Any]:
    """Pooled figures over runs: error statistics (absolute values: mean, p50, p95, max; signed ``bias``) of each
    component, lane-correct %, covariance coverage (fraction of errors within 1 and 2 of the report's own sigma),
    the same by distance-since-calibration bins, status shares, association outcome counts, tracker cost."""
    def cat(name: str) -> FloatArray:
        arrays = [np.asarray(getattr(r, name), dtype=np.float64) for r in runs]
        return np.concatenate(arrays) if arrays else np.zeros(0)

    along, across, x, y = cat("along_m"), cat("across_m"), cat("x_m"), cat("y_m")
    lane, sig_a, sig_c, since = cat("lane_correct"), cat("sigma_along_m"), cat("sigma_across_m"), cat("since_cal_m")
    out = _block(along, across, x, y, lane, sig_a, sig_c)
    by_bin = []
    for lo, hi in itertools.pairwise(bins_m):
        sel = np.isfinite(since) & (since >= lo) & (since < hi)
        blk = _block(along[sel], across[sel], x[sel], y[sel], lane[sel], sig_a[sel], sig_c[sel])
        blk["from_m"], blk["to_m"] = lo, hi
        by_bin.append(blk)
    out["by_distance_since_calibration"] = by_bin
    statuses = np.concatenate([r.status for r in runs]) if runs else np.zeros(0, dtype="<U16")
    positioned = np.isfinite(along)
    out["status_pct"] = {s: float(100.0 * np.mean(statuses[positioned] == s)) if positioned.any() else math.nan
                         for s in ("tracking", "degraded", "lost")}
    counts = dict.fromkeys(OUTCOMES, 0)
    for r in runs:
        for k, v in r.outcome_counts().items():
            counts[k] += v
    out["association"] = counts
    costs = [r.cost_us_per_sample for r in runs if math.isfinite(r.cost_us_per_sample)]
    out["cost_us_per_sample"] = float(np.mean(costs)) if costs else math.nan
    out["vehicles"] = len(runs)
    out["reports"] = int(sum(len(r.t_ns) for r in runs))
    return out
