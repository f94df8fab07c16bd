"""Association quality at scale, offline and network-free: the load scenario's traffic through one OBU core each.

For each configuration (vehicles, simulated seconds, headway, seed): :func:`sim.load_scenario.load_scenario` is
simulated into a temporary sim run directory (:func:`sim.demo_scenario.write_run`, as ``cvis loadtest`` does), every
actuation becomes its calibration message with the RSU core (:func:`rsu.replay.build_messages`, sent 5 ms after the
actuation), and one :class:`obu.tracker.Tracker` per vehicle (the daemon's configuration: start hint of its first
loop row, method ``ours``, no learned parameters: a car on its first trip) replays its CAN log together with
the calibration messages its daemon would hear (:func:`obu.replay.run_replay`, delivered ``LATENCY_MS`` after
sending, only those of the sections :mod:`obu.subscriptions` subscribes to, following the reports as the daemon
does: on a large map every message of every RSU would flood the OBU's queue). All times are on the sim clock.

Each vehicle's accepted crossings are scored against the truth (``actuation_truth.jsonl``) with
:func:`cvis.scoring.score_association`: **correct** (its own crossing accepted), **wrong** (another car's), **missed**
(own crossing not accepted; broken down by the tracker's decision and reason for that message, ``ambiguous.*`` or
``rejected.*``); and what became of the candidates inside the position gate (chi-square) that were not accepted,
by reason (the work of the heading and odometry rules, and the ambiguities). Actuations in the last
``END_MARGIN_S`` of the run are left out (their rivals' window may not have closed). Printed: the totals, the
missed % and the miss reasons, per configuration and pooled.

Run: ``python -m bench association`` (the default sizes), or
``python -m bench.bench_association --vehicles 100 --duration 300 --seeds 1 2 --keep /tmp/simcache`` (``--keep``
keeps the simulated runs in that folder and reuses them, to compare association changes on the same traffic;
``--vehicles 0``: the six-car demo scenario of the end-to-end test, whose platoon crosses its second row at 1 s;
``--returning``: cars that learned their parameters on an earlier trip (a first pass hearing only their own
crossings); ``--set FIELD=VALUE``: an :class:`obu.association.AssociationConfig` field).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cvis.scoring import AcceptedCrossing, score_association
from cvis.sim_run import SimRun, load_actuations, start_hints
from obu.association import AcquireMode, AssociationConfig
from obu.can.source import iter_log_samples
from obu.profile import find_profile
from obu.reckoning.types import LearnedParams
from obu.replay import run_replay
from obu.subscriptions import initial_sections, sections_to_subscribe
from obu.tracker import Tracker, TrackerConfig
from protocol.calibration import CalibrationMessage
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from rsu.detector_files import read_actuations_jsonl
from rsu.replay import build_messages

DEFAULT_SIZES: tuple[tuple[tuple[int, float, float, int], ...], ...] = (
    ((50, 180.0, 1.0, 1), (50, 180.0, 1.0, 2)),
    tuple((0, 45.0, 1.0, seed) for seed in range(10)),
)
"""(vehicles, simulated seconds, headway s, seed) run by ``python -m bench association``, in groups pooled apart:
the load scenario at 50 cars, and the demo scenario (its 1 s platoon) over ten seeds."""
LATENCY_MS = 5.0
"""Network delivery delay added to the RSU's send time (the RSU sends 5 ms after the actuation)."""
END_MARGIN_S = 4.0
"""Actuations this close to the end of the run are not scored (the longest rival window: they may be undecided)."""


@dataclass
class Score:
    """Association totals of one or more runs (crossings are the vehicles' own actuations)."""

    crossings: int = 0
    correct: int = 0
    missed: int = 0
    wrong: int = 0
    vehicles: int = 0
    miss_reasons: Counter[str] = field(default_factory=Counter)
    wrong_items: list[str] = field(default_factory=list)
    reject_reasons: Counter[str] = field(default_factory=Counter)
    missed_items: list[str] = field(default_factory=list)
    own_odometry: list[float] = field(default_factory=list)
    """|odometry residual| / tolerance of the vehicles' own crossings checked against the signature."""
    other_odometry: list[float] = field(default_factory=list)
    """The same for other vehicles' crossings inside the position gate."""

    def add(self, other: Score) -> None:
        self.crossings += other.crossings
        self.correct += other.correct
        self.missed += other.missed
        self.wrong += other.wrong
        self.vehicles += other.vehicles
        self.miss_reasons.update(other.miss_reasons)
        self.wrong_items += other.wrong_items
        self.reject_reasons.update(other.reject_reasons)
        self.missed_items += other.missed_items
        self.own_odometry += other.own_odometry
        self.other_odometry += other.other_odometry

    @property
    def missed_pct(self) -> float:
        return 100.0 * self.missed / self.crossings if self.crossings else float("nan")

    def lines(self, label: str, verbose: bool = False) -> list[str]:
        out = [f"{label}: {self.vehicles} vehicles, crossings {self.crossings}: correct {self.correct}, "
               f"missed {self.missed} ({self.missed_pct:.2f} %), wrong {self.wrong}"]
        if self.miss_reasons:
            out.append("  missed by reason: " + ", ".join(f"{k} {v}" for k, v in self.miss_reasons.most_common()))
        if self.own_odometry:
            own = sorted(self.own_odometry)
            out.append(f"  odometry |residual| / tolerance, own crossings: median {own[len(own) // 2]:.2f}, max "
                       f"{own[-1]:.2f} (n {len(own)}); others' inside the position gate: min "
                       + (f"{min(self.other_odometry):.2f} (n {len(self.other_odometry)})" if self.other_odometry
                          else "- (n 0)"))
        if self.reject_reasons:
            out.append("  inside the position gate, not accepted: "
                       + ", ".join(f"{k} {v}" for k, v in self.reject_reasons.most_common()))
        out += [f"  WRONG {w}" for w in self.wrong_items]
        if verbose:
            out += [f"  missed {m}" for m in self.missed_items]
        return out


def simulate(index: RoadIndex, run_dir: Path, vehicles: int, duration_s: float, headway_s: float, seed: int) -> float:
    """Simulate the load scenario (``vehicles`` 0: the demo scenario of the end-to-end test, six cars with a 1 s
    platoon) into ``run_dir`` unless a run is there already; the wall seconds it took."""
    from sim.demo_scenario import write_demo_run, write_run
    from sim.load_scenario import load_scenario

    if (run_dir / "summary.json").is_file():
        return 0.0
    t0 = time.perf_counter()
    if vehicles == 0:
        write_demo_run(index, run_dir, seed)
    else:
        scenario = load_scenario(index, seed, vehicles=vehicles, duration_s=duration_s, headway_s=headway_s)
        write_run(index, scenario, run_dir)
    return time.perf_counter() - t0


def calibration_messages(index: RoadIndex, run_dir: Path) -> list[CalibrationMessage]:
    acts, problems = read_actuations_jsonl(run_dir / "actuations.jsonl")
    if problems:
        raise ValueError(f"{run_dir}/actuations.jsonl: {problems[0]}")
    return build_messages(index, acts)


class _Subscriptions:
    """The sections an OBU daemon listens to (:mod:`obu.subscriptions`, default settings), following its reports:
    the start hint's section and those downstream at first, then the matched section's (and the one just left)."""

    def __init__(self, index: RoadIndex, start_section_id: str | None) -> None:
        self.index = index
        self.current: str | None = None
        self.sections = initial_sections(index, start_section_id)

    def follow(self, section_id: str | None) -> None:
        if section_id is None or section_id == self.current:
            return
        self.sections = sections_to_subscribe(self.index, section_id, previous=self.current)
        self.current = section_id

    def hears(self, msg: CalibrationMessage) -> bool:
        return self.sections is None or msg.section_id in self.sections


def _replay(index: RoadIndex, run_dir: Path, vid: str, config: TrackerConfig, msgs: Sequence[CalibrationMessage],
            params: LearnedParams | None) -> Tracker:
    """One OBU core over its CAN log, hearing the messages of the sections its daemon would subscribe to."""
    profile = find_profile("cvis_sim_car")
    tracker = Tracker(index, profile, vehicle_id=vid, config=config, params=params)
    samples = iter_log_samples(profile, run_dir / "can" / f"{vid}.log")
    subs = _Subscriptions(index, config.association.start_section_id)
    for rep in run_replay(tracker, samples, msgs, rate_hz=10.0, latency_ns=round(LATENCY_MS * 1e6),
                          hears=subs.hears):
        subs.follow(rep.section_id)
    return tracker


def score_run(index: RoadIndex, run_dir: Path, config: TrackerConfig | None = None, *,
              returning: bool = False) -> Score:
    """Every vehicle's OBU core over its CAN log and the calibration messages of the sections it subscribes to (as
    its daemon would); scored against the truth.

    ``returning``: each vehicle first drives the run once hearing only its own crossings' messages (an earlier
    trip on which it calibrated: its state file), and is scored on a second drive that starts from the parameters
    it learned."""
    msgs = calibration_messages(index, run_dir)
    hints = start_hints(run_dir, index)
    actuations = load_actuations(run_dir)
    sim_run = SimRun.load(run_dir)
    end_ns = sim_run.t0_ns + round(sim_run.duration_s * 1e9)
    base = config if config is not None else TrackerConfig()
    accepted: dict[str, list[AcceptedCrossing]] = {}
    decided: dict[tuple[str, str, int], str] = {}
    rejects: Counter[str] = Counter()
    caused_by = {(a.loop_id, a.on_time_ns): a.vehicle_ids for a in actuations}
    own_odo: list[float] = []
    other_odo: list[float] = []
    for vid, hint in sorted(hints.items()):
        assoc = base.association.model_copy(update={"acquire": AcquireMode.HINT, "start_section_id": hint.section_id,
                                                     "start_lane_id": hint.lane_id})
        cfg = base.model_copy(update={"association": assoc})
        params = None
        if returning:
            own = [m for m in msgs if vid in caused_by.get((m.loop_id, m.actuate_time_ns), ())]
            params = _replay(index, run_dir, vid, cfg, own, None).learned()
        tracker = _replay(index, run_dir, vid, cfg, msgs, params)
        mine: list[AcceptedCrossing] = []
        for out in tracker.drain_outcomes():
            decided[(vid, out.loop_id, out.actuate_time_ns)] = f"{out.decision.value}.{out.reason}"
            if out.decision.value == "accepted":
                mine.append(AcceptedCrossing(out.rsu_id, out.loop_id, out.actuate_time_ns))
            elif out.gate is not None and not math.isnan(out.gate.chi2) and out.gate.chi2 <= base.association.gate_chi2:
                rejects[f"{out.decision.value}.{out.reason}"] += 1  # inside the position gate, decided otherwise
            g = out.gate
            residual = getattr(g, "odometry_residual_m", math.nan)  # (an association without the signature: none)
            if g is not None and math.isfinite(residual) and g.chi2 <= base.association.gate_chi2:
                ratio = abs(residual) / g.odometry_tolerance_m
                mine_too = vid in caused_by.get((out.loop_id, out.actuate_time_ns), ())
                (own_odo if mine_too else other_odo).append(ratio)
        accepted[vid] = mine
    scores = score_association(sorted(hints), accepted, actuations, 0, t0_ns=sim_run.t0_ns,
                               decided_before_ns=end_ns - round(END_MARGIN_S * 1e9))
    total = Score(vehicles=len(hints), reject_reasons=rejects, own_odometry=own_odo, other_odometry=other_odo)
    on_time = {(a.loop_id, a.on_time_ns) for a in actuations}
    for vid, s in scores.items():
        total.crossings += len(s.correct) + len(s.missed)
        total.correct += len(s.correct)
        total.missed += len(s.missed)
        total.wrong += len(s.wrong)
        total.wrong_items += [f"{vid} took {loop} at {t:.2f} s of {who}" for loop, t, who in s.wrong]
        for loop_id, t_s in s.missed:
            t_abs = sim_run.t0_ns + round(t_s * 1e9)
            t_ns = next((t for lp, t in on_time if lp == loop_id and abs(t - t_abs) < 2_000_000), None)
            reason = decided.get((vid, loop_id, t_ns), "never_decided") if t_ns is not None else "no_message"
            total.miss_reasons[reason] += 1
            total.missed_items.append(f"{vid} {loop_id} at {t_s:.2f} s: {reason}")
    return total


def run(sizes: Sequence[tuple[int, float, float, int]], keep: Path | None = None,
        config: TrackerConfig | None = None, verbose: bool = False, returning: bool = False,
        road_db: Path | None = None) -> Score:
    db_path = Path(road_db) if road_db is not None else Path(default_db_path())
    index = RoadIndex.build(load_road_db(db_path))
    where = "" if road_db is None else f"{db_path.stem}_"
    pooled = Score()
    with tempfile.TemporaryDirectory(prefix="cvis-bench-assoc-") as tmp:
        root = keep if keep is not None else Path(tmp)
        for vehicles, duration_s, headway_s, seed in sizes:
            name = f"demo_s{seed}" if vehicles == 0 else \
                f"{where}load_n{vehicles}_d{duration_s:g}_h{headway_s:g}_s{seed}"
            run_dir = root / name
            sim_s = simulate(index, run_dir, vehicles, duration_s, headway_s, seed)
            t0 = time.perf_counter()
            score = score_run(index, run_dir, config, returning=returning)
            what = "demo scenario" if vehicles == 0 else \
                f"{where.rstrip('_') or 'corridor'} N={vehicles} {duration_s:g} s headway {headway_s:g} s"
            label = (f"{what} seed {seed}"
                     f"{' returning cars' if returning else ''} (sim {sim_s:.0f} s, "
                     f"association {time.perf_counter() - t0:.0f} s wall)")
            print("\n".join(score.lines(label, verbose)), flush=True)
            pooled.add(score)
    if len(sizes) > 1:
        print("\n".join(pooled.lines("pooled")), flush=True)
    return pooled


def main(argv: Sequence[str] | None = None) -> None:
    if argv is None:
        for group in DEFAULT_SIZES:
            run(group)
        return
    p = argparse.ArgumentParser(prog="python -m bench.bench_association", description=__doc__.split("\n")[0])
    p.add_argument("--vehicles", type=int, nargs="+", default=[50], help="0: the demo scenario (six cars)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default: 3.6 s per vehicle)")
    p.add_argument("--headway", type=float, default=1.0)
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--road-db", type=Path, default=None,
                   help="road database (default: the bundled corridor; e.g. road_db/data/ring.json)")
    p.add_argument("--keep", type=Path, default=None, help="keep / reuse the simulated runs in this folder")
    p.add_argument("--verbose", action="store_true", help="list every missed crossing")
    p.add_argument("--returning", action="store_true", help="cars that learned their parameters on an earlier trip")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="an AssociationConfig field, e.g. odometry_scale_error_max=0.02 (repeatable)")
    a = p.parse_args(argv)
    updates: dict[str, str] = {}
    for item in a.set:
        name, sep, value = item.partition("=")
        if not sep:
            p.error(f"--set {item!r}: give FIELD=VALUE")
        updates[name] = value
    assoc = AssociationConfig.model_validate({**AssociationConfig().model_dump(), **updates})
    config = TrackerConfig(association=assoc)
    sizes = [(n, a.duration if a.duration is not None else max(60.0, 3.6 * n), a.headway, s)
             for n in a.vehicles for s in a.seeds]
    if a.keep is not None:
        a.keep.mkdir(parents=True, exist_ok=True)
    if a.road_db is not None and not a.road_db.is_file():
        p.error(f"--road-db: no such file {a.road_db}")
    run(sizes, a.keep, config, verbose=a.verbose, returning=a.returning, road_db=a.road_db)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
