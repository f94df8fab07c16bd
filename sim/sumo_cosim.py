"""SUMO co-simulation: a SUMO scenario (``.sumocfg``) as a sim run directory, for load tests on your own network.

Traffic, signals and induction loops come from SUMO; each SUMO vehicle's trajectory becomes a car's motion through
an inverse kinematic model (:mod:`sim.sumo_cosim_motion`) and its CAN stream through the sim's ECU emulation
(:class:`sim.ecu.Ecu`, sensor errors included, seeded); the ground truth is SUMO's front-bumper trajectory. The
result is the directory ``cvis sim run`` writes (:func:`sim.demo_scenario.write_run`), so the RSU's ``sim`` source,
the OBU's log replay, :mod:`cvis.sim_run` and :func:`cvis.loadtest.run_loadtest`'s networked part read it unchanged:

* ``road_db.json`` -- the road database imported from the config's network with the config's induction loops
  (:func:`road_db.formats.sumo.import_sumo`: SUMO's edge / lane / detector IDs and coordinates; one RSU per junction
  owning the loops on the edges leaving it);
* ``can/<vehicle>.log`` -- candump logs, absolute times on the sim clock (SUMO time ``begin`` is ``t0_ns``);
* ``truth/<vehicle>.npz`` -- :data:`sim.truth.COLUMNS` on a ``rate_hz`` grid from the OBU's start (front bumper =
  SUMO's, its path smoothed over ``smooth_m``; lane = the database lane under the bumper, as the sim defines it);
* ``actuations.jsonl`` / ``actuation_truth.jsonl`` -- ``LoopActuation`` JSON Lines as on the wire, and who caused
  each. SUMO's exact loop passages (an ``instantInductionLoop`` added at every loop, :mod:`sim.sumo_cosim_sumo`) go
  through the sim's detector cards (:class:`sim.detectors.LoopDetectors`: 100 Hz scan, jitter, report on the on
  edge by default), so actuations behave as in ``cvis sim run``;
* ``crossings.jsonl`` -- each equipped vehicle's loop passages (front bumper on, rear bumper off), from which
  :func:`cvis.sim_run.start_hints` derives the start hints;
* ``summary.json`` -- ``t0_ns``, ``t_end_ns``, the vehicles (profile, sensors, sections, lane changes, sensor
  errors, frame counts, ...), counters, and a ``sumo`` block (command, step, vehicle counts);
* ``sumo/`` -- SUMO's FCD trace, loop events and log.

Vehicles: every SUMO vehicle is a car of ``profile`` with ``sensors``. A vehicle is **equipped** (an OBU: CAN log,
truth, crossings, a start hint) when its OBU can acquire from the start hint (:func:`sim.sumo_cosim_loops.equip`:
its OBU starts just after the last other crossing of its first loop lane, as if parked there; a tight platoon in
one lane, a lane change over the first loop, or no loop crossed at all leave it traffic); with ``max_vehicles``
only the first that many equippable ones (by insertion). The others are **traffic**: they still actuate loops and
are named in ``actuation_truth.jsonl``, so an OBU taking their crossing is scored wrong; ``SumoRun.traffic`` and
the summary say why each is traffic. SUMO IDs become our IDs by :func:`road_db.formats.sumo_xml.db_id`; a vehicle
whose ID is no valid ID, or whose trace is shorter than two steps, stays traffic. A teleported vehicle keeps only
the part of its trace before the teleport. Each equipped car's sensor errors are drawn from ``seed`` and its ID.
"""

from __future__ import annotations

import json
import math
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.ids import is_id
from road_db.errors import RoadDbError
from road_db.formats.json import save_road_db
from road_db.formats.sumo import import_sumo
from road_db.formats.sumo_xml import db_id, sumo_id
from road_db.index import RoadIndex
from road_db.validate import validate
from sim.detectors import DetectorConfig
from sim.driver import LaneChangeEvent
from sim.ecu import REALISTIC, SENSOR_PRESETS, Ecu, EcuModel, SensorConfig
from sim.sumo_cosim_loops import detect, equip
from sim.sumo_cosim_motion import CarGeometry, ecu_frames, reconstruct, truth_series
from sim.sumo_cosim_sumo import (
    SumoCosimError,
    build_example,
    collect_detectors,
    read_config,
    run_sumo,
    write_instant_loops,
)
from sim.sumo_cosim_traces import Trace, read_fcd, read_instant
from sim.truth import TruthSeries
from sim.world import DEFAULT_T0_NS, WorldStep

__all__ = ["SumoCosimError", "SumoRun", "build_example", "write_sumo_run"]

MAX_FCD_STEP_S = 0.25
"""Coarser FCD cannot carry a car's motion (a lane change is a few seconds)."""


@dataclass(frozen=True)
class SumoRun:
    """A written co-simulation run: the run directory, the road database it imported, ``summary.json``'s content,
    the equipped vehicles, and the database's validation problems (as text; empty when it validates)."""

    run_dir: Path
    road_db: Path
    summary: dict[str, Any]
    vehicle_ids: tuple[str, ...]
    problems: tuple[str, ...] = ()
    traffic: dict[str, str] = field(default_factory=dict)
    """The vehicles without an OBU, and why (:func:`sim.sumo_cosim_loops.equip`)."""


def _sensors(value: str | SensorConfig) -> SensorConfig:
    if isinstance(value, SensorConfig):
        return value
    if value in SENSOR_PRESETS:
        return SENSOR_PRESETS[value]
    raise SumoCosimError(f"sensors: unknown preset {value!r}; known: {', '.join(SENSOR_PRESETS)}")


def write_sumo_run(sumocfg: str | Path, out_dir: str | Path, *, duration_s: float | None = None,
                   rate_hz: float = 50.0, seed: int = 0, profile: str = "cvis_sim_car",
                   max_vehicles: int | None = None, sensors: str | SensorConfig = REALISTIC, step_s: float = 0.1,
                   smooth_m: float = 2.0, lane_change_s: float | None = 3.0, detectors: DetectorConfig | None = None,
                   t0_ns: int = DEFAULT_T0_NS, timeout_s: float = 600.0) -> SumoRun:
    """Run SUMO on ``sumocfg`` and write a sim run directory at ``out_dir`` (module docstring). Relative paths are
    relative to the current working directory (SUMO itself runs in the config's directory: every path handed to it
    is absolute); ``SumoRun.run_dir`` is absolute.

    ``duration_s``: SUMO seconds from the config's ``begin`` (None: the config's ``end``); ``rate_hz``: the grid of
    the motion and the truth (the CAN messages keep the profile's rates unless ``sensors.rate_hz`` overrides them);
    ``seed``: SUMO's ``--seed`` and the sensor errors; ``step_s``: SUMO's step length; ``smooth_m``: the
    trajectory smoothing (:mod:`sim.sumo_cosim_motion`); ``lane_change_s``: SUMO's lane-change duration unless the
    config sets one (None: SUMO's own); ``detectors``: the detector cards (default :class:`DetectorConfig`).
    Raises :class:`SumoCosimError` (a ``ValueError``) naming the file or option at fault, or when SUMO is missing.
    """
    from obu.profile import find_profile
    from sim.dynamics import VehicleParams
    from sim.output import ActuationSink, CanLogSink, write_truth

    wall0 = time.monotonic()
    if duration_s is not None and not 0.0 < duration_s <= 86_400.0:
        raise SumoCosimError(f"duration_s must be in (0, 86400] s, got {duration_s}")
    if not 1.0 <= rate_hz <= 1000.0:
        raise SumoCosimError(f"rate_hz must be in [1, 1000], got {rate_hz}")
    if not 0.001 <= step_s <= MAX_FCD_STEP_S:
        raise SumoCosimError(f"step_s must be in [0.001, {MAX_FCD_STEP_S}] s, got {step_s}")
    if max_vehicles is not None and max_vehicles < 1:
        raise SumoCosimError(f"max_vehicles must be >= 1, got {max_vehicles}")
    sensor_cfg = _sensors(sensors)
    try:
        vehicle_profile = find_profile(profile)
    except (OSError, ValueError) as exc:
        raise SumoCosimError(f"profile {profile!r}: {exc}") from None
    root = Path(out_dir).resolve()  # against the caller's working directory: SUMO runs in the config's directory
    work = root / "sumo"
    work.mkdir(parents=True, exist_ok=True)
    for sub, pattern in (("can", "*.log"), ("truth", "*.npz")):  # a previous run's vehicles
        for old in (root / sub).glob(pattern):
            old.unlink()
    config = read_config(sumocfg)
    det_file, det_elems = collect_detectors(config, work / "detectors.add.xml")
    if det_file is None:
        raise SumoCosimError(f"{config.path}: no inductionLoop, e1Detector or instantInductionLoop in its additional "
                             "files: the RSUs calibrate at loops, the road database needs some")
    try:
        db = import_sumo(config.net_file, det_file)
    except RoadDbError as exc:
        raise SumoCosimError(f"importing {config.net_file} with the loops of {det_file}: {exc}") from None
    problems = tuple(str(p) for p in validate(db))
    db_path = root / "road_db.json"
    save_road_db(db, db_path)
    index = RoadIndex.build(db)
    end_s = config.begin_s + duration_s if duration_s is not None else config.end_s
    if end_s is None:
        raise SumoCosimError(f"{config.path}: no <end> time: give a duration")
    instant_add = work / "cvis_loops.add.xml"
    write_instant_loops(det_elems, instant_add, work / "loops.out.xml")
    outputs = run_sumo(config, work, instant_add, work / "loops.out.xml", step_s=step_s, seed=seed, end_s=end_s,
                       lane_change_s=lane_change_s, timeout_s=timeout_s)
    fcd = read_fcd(outputs.fcd)
    if fcd.step_s > MAX_FCD_STEP_S + 1e-9:
        raise SumoCosimError(f"{outputs.fcd}: FCD every {fcd.step_s:g} s; cvis needs <= {MAX_FCD_STEP_S} s "
                             "(does the config set device.fcd.period?)")
    begin_s = config.begin_s

    def sim_ns(t_s: float) -> int:
        return t0_ns + round((t_s - begin_s) * 1e9)

    ids = {sid: db_id(sid) for sid in fcd.traces}
    t_end_ns = sim_ns(fcd.last_t_s)
    loop_of = {sumo_id(lp.id): lp.id for lp in db.loops}
    events = read_instant(outputs.instant)
    detected = detect(index, events, loop_of, lambda s: ids.get(s, db_id(s)), sim_ns, t_end_ns,
                      detectors or DetectorConfig(), seed)
    traffic: dict[str, str] = {}
    candidates: dict[str, int] = {}
    for sid, tr in fcd.traces.items():
        if len(tr) < 2:
            traffic[ids[sid]] = "in the network for less than two steps"
        elif not is_id(ids[sid]):
            traffic[ids[sid]] = "its ID is no valid ID"
        else:
            candidates[ids[sid]] = sim_ns(float(tr.t_s[0]))
    equipping = equip(index, candidates, detected, limit=max_vehicles,
                      heading_off_rad=_heading_off(index, fcd.traces, {ids[s]: s for s in fcd.traces}, sim_ns))
    traffic.update(equipping.traffic)
    by_vid = {ids[sid]: sid for sid in fcd.traces}
    model = EcuModel(vehicle_profile)
    geom = vehicle_profile.geometry
    params = VehicleParams.for_geometry(geom)
    car = CarGeometry(geom.wheelbase_m, params.b_m, geom.front_overhang_m, geom.understeer_gradient_s2pm or 0.0)
    section_of = {sumo_id(s.id): s.id for s in db.sections}
    vehicles: list[dict[str, Any]] = []
    for vid, start_ns in equipping.start_ns.items():
        tr = fcd.traces[by_vid[vid]]
        whole = reconstruct(tr.t_s, tr.x_m, tr.y_m, float(tr.angle_deg[0]), t0_ns=t0_ns, begin_s=begin_s,
                            step_s=fcd.step_s, rate_hz=rate_hz, smooth_m=smooth_m, car=car)
        motion = whole.since(start_ns)
        truth = truth_series(index, vid, motion, tr.lane, row0_ns=int(whole.t_ns[0]), step_s=fcd.step_s, car=car,
                             section_of=section_of)
        ecu = Ecu(model, vid, sensor_cfg, seed=seed * 1_000_003 + zlib.crc32(vid.encode()),
                  t_start_ns=int(motion.t_ns[0]), track_m=geom.track_m, a_m=params.a_m, b_m=params.b_m)
        frames = ecu_frames(ecu, motion, params.b_m)
        sink = CanLogSink(root / "can", suffix=".log")
        try:
            sink.write(WorldStep(int(motion.t_ns[0]), int(motion.t_ns[-1]), frames=frames))
        finally:
            sink.close()
        truth.sensor_errors = ecu.errors()
        truth.lane_changes = _lane_changes(truth, lane_change_s or 0.0)
        write_truth(truth, root / "truth", ("npz",))
        vehicles.append({
            "vehicle_id": vid, "sumo_id": tr.sumo_id, "profile": vehicle_profile.name, "sensors": sensor_cfg.name,
            "sections": _sections(truth), "lane_changes": [asdict(lc) for lc in truth.lane_changes],
            "sensor_errors": ecu.errors(), "frames_sent": ecu.frames_sent, "frames_dropped": ecu.frames_dropped,
            "arrived": not tr.truncated and float(tr.t_s[-1]) < fcd.last_t_s - 0.5 * fcd.step_s,
            "obu_start_s": (start_ns - t0_ns) / 1e9, "entered_s": (int(whole.t_ns[0]) - t0_ns) / 1e9,
            "teleported": tr.truncated, "max_deviation_m": round(motion.max_deviation_m, 4),
            "steer_clipped": motion.steer_clipped,
        })
    act_sink = ActuationSink(root / "actuations.jsonl", root / "actuation_truth.jsonl")
    try:
        act_sink.write(WorldStep(t0_ns, t_end_ns, events=detected.events))
    finally:
        act_sink.close()
    crossings = [c for c in detected.crossings
                 if c.vehicle_id in equipping.start_ns and c.entry_t_ns >= equipping.start_ns[c.vehicle_id]]
    with (root / "crossings.jsonl").open("w", encoding="utf-8") as f:
        for c in crossings:
            f.write(json.dumps({"loop_id": c.loop_id, "vehicle_id": c.vehicle_id, "entry_t_ns": c.entry_t_ns,
                                "exit_t_ns": c.exit_t_ns}) + "\n")
    reasons: dict[str, int] = {}
    for why in traffic.values():
        reasons[why] = reasons.get(why, 0) + 1
    summary: dict[str, Any] = {
        "t0_ns": t0_ns, "t_end_ns": t_end_ns, "vehicles": vehicles, "crossings": len(crossings),
        "actuations": len(detected.events), "actuations_missed_by_scan": detected.missed_by_scan,
        "scenario": "sumo", "seed": seed,
        "options": {"rate_hz": rate_hz, "profile": vehicle_profile.name, "sensors": sensor_cfg.name,
                    "max_vehicles": max_vehicles, "step_s": step_s, "smooth_m": smooth_m,
                    "lane_change_s": lane_change_s},
        "duration_s": (t_end_ns - t0_ns) / 1e9, "road_db": str(db_path), "road_db_problems": list(problems),
        "sumo": {"config": str(config.path), "net": str(config.net_file), "begin_s": begin_s, "end_s": end_s,
                 "step_s": fcd.step_s, "command": list(outputs.command), "wall_s": round(outputs.wall_s, 3),
                 "fcd_rows": fcd.rows, "vehicles": len(fcd.traces), "equipped": len(vehicles),
                 "traffic": len(traffic), "traffic_reasons": reasons,
                 "teleported": sum(1 for t in fcd.traces.values() if t.truncated), "loop_events": len(events),
                 "loop_events_unknown": detected.unknown_events},
        "wall_s": round(time.monotonic() - wall0, 3),
    }
    (root / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return SumoRun(root, db_path, summary, tuple(equipping.start_ns), problems, dict(traffic))


def _heading_off(index: RoadIndex, traces: dict[str, Trace], sumo_of: dict[str, str],
                 sim_ns: Callable[[float], int]) -> Callable[[str, int], float]:
    """``(vehicle, t_ns) ->`` the largest angle between SUMO's body heading and its lane's in the rows within
    0.5 s of ``t_ns`` (rad; 0 inside a junction)."""
    def off(vid: str, t_ns: int) -> float:
        tr = traces[sumo_of[vid]]
        rows = np.flatnonzero(np.abs(np.array([sim_ns(float(t)) for t in tr.t_s]) - t_ns) <= 500_000_000)
        worst = 0.0
        for k in rows.tolist():
            sid = db_id(tr.lane[k].rsplit("_", 1)[0])
            if tr.lane[k].startswith(":") or sid not in index.section_ids:
                continue
            lane_heading = index.pose_at(sid, min(max(float(tr.pos_m[k]), 0.0), index.section_length_m(sid)))
            psi = math.radians(90.0 - float(tr.angle_deg[k]))
            worst = max(worst, abs((psi - lane_heading.heading_rad + math.pi) % (2.0 * math.pi) - math.pi))
        return worst
    return off


def _sections(truth: TruthSeries) -> list[str]:
    out: list[str] = []
    for s in truth.section_id.tolist():
        if s and (not out or out[-1] != s):
            out.append(s)
    return out


def _lane_changes(truth: TruthSeries, duration_s: float) -> list[LaneChangeEvent]:
    """The lane changes of a truth: the front bumper crossing from one lane into another of the same section."""
    out: list[LaneChangeEvent] = []
    sec, lane = truth.section_id.tolist(), truth.lane_id.tolist()
    for j in range(1, len(lane)):
        if sec[j] and sec[j] == sec[j - 1] and lane[j] and lane[j - 1] and lane[j] != lane[j - 1]:
            out.append(LaneChangeEvent(sec[j], lane[j - 1], lane[j], int(truth.t_ns[j]), duration_s, False,
                                       float(truth.s_m[j])))
    return out
