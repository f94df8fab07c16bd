"""Is this calibration mine? Calibration association (pure: no I/O, no clock; the queue that feeds it is
:mod:`obu.association_queue`).

Every OBU near a loop receives its calibration message, whichever vehicle actuated it. A candidate calibration is
**gated** on its own (:func:`gate`) and the candidates whose actuation times lie within each other's rival window
compete (:func:`decide`): exactly one plausible candidate is accepted, several plausible ones are all ambiguous
(none is applied: a crossing of a vehicle beside or behind must never calibrate this one), the others are
rejected, each with a reason the tracker counts. The rival window widens with the vehicle's own timing
uncertainty (the along-road width of its gate over its speed, see :func:`rival_window_s`) so that the crossing of a
vehicle one headway ahead or behind competes with this one's whenever the reckoned position cannot tell them apart.

Tracking (the OBU has a fix, its pose is in the map frame): a candidate is plausible when

* the reckoner has a state at the actuation time (``Reckoner.state_at``, or the current state extrapolated when the
  method keeps no history), and the vehicle was moving (``speed >= min_speed_mps``: a loop is entered by a moving
  vehicle);
* the front bumper's predicted position is inside the gate: ``nu' S^-1 nu <= gate_chi2`` with ``nu`` the
  (along, across) innovation fix - prediction in road coordinates and ``S`` the fix's sigmas plus the state's
  front-bumper covariance (2 degrees of freedom; 13.8 is 99.9 %);
* the vehicle was in the loop's lane: the probability mass of that lane's band under the predicted across-track
  Gaussian is at least ``min_lane_probability`` (a *strong* candidate), or, when the position is too uncertain
  across the road for that, the loop's lane is the most probable lane there or the across-road sigma exceeds a
  lane width so that lanes cannot be told apart at all (a *weak* candidate, accepted only when alone in the gate);
* when the message carries a speed (a speed trap), it agrees with the reckoned speed within the tolerance.

Acquiring (no fix yet: the reckoned pose is in an arbitrary odometry frame, so position says nothing) -- a
candidate is plausible only if it is the only one in its group (``acquire_window_s`` wide: a platoon at a shorter
headway cannot acquire without a better hint) and the vehicle was moving, and:

* ``acquire = "hint"`` (the daemon's default): the loop is on the configured ``start_section_id`` (and lane
  ``start_lane_id`` if set): the section of the first loop the vehicle will cross, e.g. known from where it was
  parked or from the route. Without a hint the OBU stays acquiring;
* ``acquire = "first"`` (single-vehicle replay mode): any loop; only right when the calibration stream holds this
  vehicle's crossings alone (or it is known to cross first).
* ``acquire = "pose"``: the OBU was given a start pose with its uncertainty (:meth:`obu.tracker.Tracker.set_start_pose`,
  e.g. where it was parked at the end of the last trip): the reckoned pose is then in the map frame from the start
  and crossings are gated as when tracking. Without a pose the OBU stays acquiring.

Tracking adds two rules of the road and of the odometer, for the candidates inside the position gate:

* **heading** (``wrong_heading``): a vehicle crosses a loop roughly along its lane: the reckoned heading must be
  within ``max_heading_error_rad`` plus ``sqrt(gate_chi2)`` heading sigmas of the lane's direction (a loop of the
  opposite direction, or of a crossing road, is never this vehicle's however uncertain its position);
* **odometry-time signature** (:class:`OdometryCheck`, computed by the queue from the last own fix at loop A): the
  odometer distance travelled between A's actuation time and the candidate's must match the database's driving
  distance from A to the candidate's loop (:func:`obu.association_paths.loop_paths`, over the lanes and
  connections the vehicle may take). A loop that cannot be reached from A (behind A, A's own row, another road) is
  ``not_downstream``; a reachable one whose distance differs by more than the tolerance is
  ``odometry_mismatch``. The tolerance (:func:`odometry_tolerance_m`) is the physical bound on the odometer's scale
  error times the distance, ``scale_error * D + odometry_slack_m + odometry_slack_m_per_rad * turn``, with
  ``scale_error`` the learned scale's ``odometry_scale_sigmas``-sigma bound clipped to
  ``[odometry_scale_error_min, odometry_scale_error_max]`` (an unlearned car: the physical bound on a tyre's scale
  error; a learned one: its posterior), and slack for the detectors' timing and the path-length differences of lane
  changes and turns. It rejects the crossing of a car one headway ahead or behind in the same lane, which the
  position gate, wide with the unlearned scale's prior (2 %), cannot: over the corridor's 316 m between rows the
  tolerance of an unlearned car is 3 % + 1.5 m = 11 m, so the crossing of a car 1 s (12.5 m) ahead or behind is
  rejected unless this car's own scale error already uses up more than ~1.5 m of that in the car's direction: then
  both stay ambiguous (missed, never wrong). A scale learned over one pair of loops (posterior sigma ~0.13 %:
  4 sigmas, 0.5 %, a 3.1 m tolerance), e.g. on an earlier trip, separates them. The price of a hard
  bound: a car whose true scale error exceeds ``odometry_scale_error_max`` has its own crossings after the first fix
  rejected as ``odometry_mismatch`` (and so cannot learn its scale): set the bound for the fleet's tyres.
  Beyond ``odometry_max_distance_m`` since A (or after a fix that was not a loop's, or a start pose) the signature
  is not applied.

Rival windows (:func:`rival_window_s`): two candidates can both be inside the gate only if this vehicle's reckoned
positions at their actuation times are at most the gate's along-road width apart, twice its reach ``g`` on either
side of the prediction (``g = sqrt(gate_chi2 * S_along)``, or the signature's interval when narrower); so a
candidate waits for rivals over that width in time, ``2 g / speed``, before it can be accepted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

from obu.association_paths import LoopPath
from obu.matching import front_bumper_cov, lane_band_mass
from obu.reckoning.types import LoopFix, ReckonedState, wrap_angle_rad
from obu.vehicle import VehicleGeometry
from protocol.calibration import CalibrationMessage

__all__ = [
    "AcquireMode",
    "AssociationConfig",
    "Candidate",
    "Decision",
    "GateResult",
    "OdometryCheck",
    "decide",
    "gate",
    "group_window_ns",
    "odometry_match",
    "odometry_reason",
    "odometry_scale_error",
    "odometry_tolerance_m",
    "odometry_width_m",
    "rival_window_s",
]


class Decision(StrEnum):
    """What the OBU did with a calibration message."""

    ACCEPTED = "accepted"
    REJECTED = "rejected"
    AMBIGUOUS = "ambiguous"
    PENDING = "pending"
    """Waiting: for competing messages (``decision_delay_s``) or for the samples to reach the actuation time."""


class AcquireMode(StrEnum):
    HINT = "hint"
    FIRST = "first"
    POSE = "pose"


class AssociationConfig(BaseModel):
    """Association gates and timing (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    gate_chi2: float = Field(default=13.8, gt=0.0, description="chi-square gate on (along, across), 2 dof")
    min_lane_probability: float = Field(default=0.5, ge=0.0, le=1.0)
    min_speed_mps: float = Field(default=0.5, ge=0.0, description="slower at the actuation time: not this vehicle")
    speed_tolerance_mps: float = Field(default=2.0, ge=0.0, description="vs a speed-trap speed in the message")
    speed_tolerance_rel: float = Field(default=0.2, ge=0.0)
    acquire: AcquireMode = AcquireMode.HINT
    start_section_id: str | None = None
    start_lane_id: str | None = None
    group_window_s: float = Field(default=0.5, ge=0.0, description="actuations this close compete")
    acquire_window_s: float = Field(default=2.0, ge=0.0, description="the same while acquiring (pose unknown)")
    decision_delay_s: float = Field(default=0.3, ge=0.0, description="wait this long after arrival for rivals")
    max_wait_s: float = Field(default=2.0, gt=0.0, description="longest wait for samples to reach the actuation "
                              "(then rejected samples_late)")
    max_rival_window_s: float = Field(
        default=4.0, gt=0.0, le=4.5,
        description="longest wait for rival crossings (within the reckoner's 5 s history); a vehicle whose gate "
        "would need a longer wait cannot exclude a rival and calls an in-gate crossing ambiguous",
    )
    max_extrapolation_s: float = Field(default=0.5, gt=0.0, description="state extrapolated at most this far")
    max_heading_error_rad: float = Field(
        default=0.6, gt=0.0, le=math.pi,
        description="a loop is crossed at most this far off its lane's direction (plus sqrt(gate_chi2) heading "
        "sigmas): else wrong_heading")
    odometry_check: bool = Field(default=True, description="apply the odometry-time signature since the last fix")
    odometry_scale_error_max: float = Field(
        default=0.03, gt=0.0, le=0.5,
        description="physical bound on the odometer's relative scale error (an unlearned car's tyres)")
    odometry_scale_error_min: float = Field(default=0.003, ge=0.0, le=0.5,
                                            description="the bound never goes below this, however well learned")
    odometry_scale_sigmas: float = Field(default=4.0, gt=0.0, le=100.0,
                                         description="bound from the learned scale: this many posterior sigmas")
    odometry_slack_m: float = Field(default=1.5, ge=0.0, le=100.0,
                                    description="absolute slack: detector timing, loop edges, lane-change paths")
    odometry_slack_m_per_rad: float = Field(default=1.0, ge=0.0, le=100.0,
                                            description="more slack per radian turned between the loops")
    odometry_max_distance_m: float = Field(default=2000.0, gt=0.0, le=100_000.0,
                                           description="farther since the last fix: the signature is not applied")


@dataclass(frozen=True, slots=True)
class OdometryCheck:
    """The odometry-time signature of a candidate: since the last own fix at loop ``from_loop_id`` the vehicle's
    odometer advanced ``travelled_m`` (m) by the candidate's actuation time; the database's ``paths`` to the
    candidate's loop (none: not reachable from A; see :func:`obu.association_paths.loop_paths`) and the relative
    bound ``scale_error`` on the odometer's scale error (:func:`odometry_scale_error`)."""

    from_loop_id: str
    travelled_m: float
    paths: tuple[LoopPath, ...]
    scale_error: float


@dataclass(frozen=True, slots=True)
class Candidate:
    """A calibration message with its fix and the reckoned state at its actuation time (None if unknown).

    ``lane_width_m`` is the loop lane's width; ``other_lanes_m`` the bands ``(lo, hi)`` of the section's other lanes
    at the loop, as offsets from the loop lane's centre (left +), metres. ``odometry``: the signature since the
    last own fix, None when it does not apply.
    """

    msg: CalibrationMessage
    fix: LoopFix
    predicted: ReckonedState | None
    lane_width_m: float
    other_lanes_m: tuple[tuple[float, float], ...] = ()
    odometry: OdometryCheck | None = None


@dataclass(frozen=True, slots=True)
class GateResult:
    """One candidate's own plausibility. Innovations are fix - prediction of the front bumper in road coordinates
    (along the lane, across it to the left), metres; ``chi2`` the gate statistic (NaN when not computed).

    ``in_gate``: timing, speed, the chi-square gate, the heading and the odometry pass. ``plausible``: also the
    lane: ``strong`` when the loop lane's probability reaches ``min_lane_probability``, weak when it is merely the
    most probable lane (the position is too uncertain across the road to confirm the lane: such a candidate is
    accepted only when nothing else in its group is in the gate). ``odometry_residual_m``: the odometer distance
    minus the nearest database distance of the best path, and ``odometry_tolerance_m`` that path's tolerance,
    metres (NaN when the signature was not applied, or the loop is not reachable).
    """

    plausible: bool
    reason: str
    chi2: float = math.nan
    innovation_along_m: float = math.nan
    innovation_across_m: float = math.nan
    lane_probability: float = math.nan
    in_gate: bool = False
    strong: bool = False
    odometry_residual_m: float = math.nan
    odometry_tolerance_m: float = math.nan


def _speed_reason(cand: Candidate, config: AssociationConfig) -> str | None:
    st = cand.predicted
    if st is None:
        return "no_state"
    if abs(st.speed_mps) < config.min_speed_mps:
        return "not_moving"
    if cand.msg.speed_mps is not None:
        tol = max(config.speed_tolerance_mps, config.speed_tolerance_rel * cand.msg.speed_mps)
        if abs(abs(st.speed_mps) - cand.msg.speed_mps) > tol:
            return "speed_mismatch"
    return None


def gate(cand: Candidate, geometry: VehicleGeometry, config: AssociationConfig, *, acquiring: bool) -> GateResult:
    """A candidate's own plausibility (see the module docstring for the rules)."""
    bad_speed = _speed_reason(cand, config)
    st = cand.predicted
    if bad_speed is not None or st is None:
        return GateResult(False, bad_speed or "no_state")
    if acquiring:
        if config.acquire is AcquireMode.FIRST:
            return GateResult(True, "first_crossing", in_gate=True, strong=True)
        if config.acquire is AcquireMode.POSE:  # a start pose makes the tracker gate as when tracking
            return GateResult(False, "no_start_pose")
        if config.start_section_id is None:
            return GateResult(False, "no_start_hint")
        if cand.msg.section_id != config.start_section_id:
            return GateResult(False, "not_start_section")
        if config.start_lane_id is not None and cand.msg.lane_id != config.start_lane_id:
            return GateResult(False, "not_start_lane")
        return GateResult(True, "start_hint", in_gate=True, strong=True)
    fix = cand.fix
    bx, by = st.front_bumper_xy(geometry)
    hr = fix.road_heading_rad
    c, s = math.cos(hr), math.sin(hr)
    ex, ey = fix.x_m - bx, fix.y_m - by
    along, across = c * ex + s * ey, -s * ex + c * ey
    pxx, pxy, pyy = front_bumper_cov(st, geometry)
    # state covariance in road coordinates (along, across)
    saa = c * c * pxx + 2.0 * c * s * pxy + s * s * pyy
    scc = s * s * pxx - 2.0 * c * s * pxy + c * c * pyy
    sac = -c * s * pxx + (c * c - s * s) * pxy + c * s * pyy
    a = saa + fix.sigma_along_m**2
    d = scc + fix.sigma_across_m**2
    det = a * d - sac * sac
    chi2 = (d * along * along - 2.0 * sac * along * across + a * across * across) / det if det > 0.0 else math.inf
    sigma_c = math.sqrt(max(scc, 0.0) + 1e-6)
    half = cand.lane_width_m / 2.0
    offset = -across  # the vehicle's predicted offset from the loop lane's centre
    lane_p = lane_band_mass(offset, sigma_c, -half, half)
    if chi2 > config.gate_chi2:
        return GateResult(False, "outside_gate", chi2, along, across, lane_p)
    sigma_h = math.sqrt(max(st.cov_xy_h[8], 0.0) + fix.sigma_heading_rad**2)
    heading_error = abs(wrap_angle_rad(fix.road_heading_rad - st.heading_rad))
    if heading_error > config.max_heading_error_rad + math.sqrt(config.gate_chi2) * sigma_h:
        return GateResult(False, "wrong_heading", chi2, along, across, lane_p)
    residual = tol = math.nan
    if cand.odometry is not None:
        odo_reason, residual, tol = odometry_match(cand.odometry, config)
        if odo_reason is not None:
            return GateResult(False, odo_reason, chi2, along, across, lane_p, odometry_residual_m=residual,
                              odometry_tolerance_m=tol)
    if lane_p >= config.min_lane_probability:
        return GateResult(True, "in_gate", chi2, along, across, lane_p, True, True, residual, tol)
    best_other = max((lane_band_mass(offset, sigma_c, lo, hi) for lo, hi in cand.other_lanes_m), default=0.0)
    if lane_p > best_other or sigma_c >= cand.lane_width_m:  # likeliest lane, or lanes not resolvable at all
        return GateResult(True, "in_gate_weak_lane", chi2, along, across, lane_p, True, False, residual, tol)
    return GateResult(False, "wrong_lane", chi2, along, across, lane_p, True, False, residual, tol)


def decide(results: list[GateResult]) -> list[tuple[Decision, str]]:
    """Decisions for a group of competing candidates (same order).

    Exactly one strong candidate: accepted. Several strong ones: all ambiguous. No strong one: a weak candidate is
    accepted only if it is the only one in the gate; when several are in the gate (whatever their lane), all those
    are ambiguous. The others are rejected with their own reason.
    """
    n_strong = sum(1 for r in results if r.strong)
    n_in_gate = sum(1 for r in results if r.in_gate)
    out: list[tuple[Decision, str]] = []
    for r in results:
        if n_strong == 1:
            out.append((Decision.ACCEPTED, r.reason) if r.strong else (Decision.REJECTED, r.reason))
        elif n_strong > 1:
            out.append((Decision.AMBIGUOUS, "several_candidates") if r.strong else (Decision.REJECTED, r.reason))
        elif r.in_gate and n_in_gate > 1:
            out.append((Decision.AMBIGUOUS, "several_in_gate"))
        elif r.plausible:
            out.append((Decision.ACCEPTED, r.reason))
        else:
            out.append((Decision.REJECTED, r.reason))
    return out


def odometry_scale_error(config: AssociationConfig, sigma_speed_scale: float) -> float:
    """The relative bound on the odometer's scale error: ``odometry_scale_sigmas`` posterior sigmas of the learned
    scale (``sigma_speed_scale``; 0 or NaN: unknown), within ``[odometry_scale_error_min, _max]``."""
    if not (sigma_speed_scale > 0.0 and math.isfinite(sigma_speed_scale)):
        return config.odometry_scale_error_max
    bound = config.odometry_scale_sigmas * sigma_speed_scale
    return min(max(bound, config.odometry_scale_error_min), config.odometry_scale_error_max)


def odometry_tolerance_m(config: AssociationConfig, path: LoopPath, scale_error: float) -> float:
    """How far the odometer distance may lie outside a path's distance interval, metres (module docstring)."""
    return scale_error * path.hi_m + config.odometry_slack_m + config.odometry_slack_m_per_rad * path.turn_rad


def odometry_match(check: OdometryCheck, config: AssociationConfig) -> tuple[str | None, float, float]:
    """``(reason, residual_m, tolerance_m)``: reason None when the odometer distance matches a path to the
    candidate's loop (within the path's tolerance), else ``not_downstream`` / ``odometry_mismatch``; the residual
    (odometer minus the nearest distance of the path) and the tolerance of the best path (the smallest
    residual-to-tolerance ratio), metres (NaN without a path)."""
    best: tuple[float, float, float] | None = None
    for path in check.paths:
        tol = odometry_tolerance_m(config, path, check.scale_error)
        residual = check.travelled_m - min(max(check.travelled_m, path.lo_m), path.hi_m)
        ratio = abs(residual) / tol if tol > 0.0 else (0.0 if residual == 0.0 else math.inf)
        if best is None or ratio < best[0]:
            best = (ratio, residual, tol)
    if best is None:
        return "not_downstream", math.nan, math.nan
    return (None if best[0] <= 1.0 else "odometry_mismatch"), best[1], best[2]


def odometry_reason(check: OdometryCheck, config: AssociationConfig) -> str | None:
    """None when the odometer distance matches a path to the candidate's loop, else the rejection reason."""
    return odometry_match(check, config)[0]


def odometry_width_m(check: OdometryCheck, config: AssociationConfig) -> float:
    """The width of the odometer distances the signature lets through (the widest path's), metres; 0 when the
    loop is not reachable (the candidate is rejected whatever its rivals)."""
    return max((p.hi_m - p.lo_m + 2.0 * odometry_tolerance_m(config, p, check.scale_error) for p in check.paths),
               default=0.0)


def group_window_ns(config: AssociationConfig, state: ReckonedState | None, geometry: VehicleGeometry,
                    odometry: OdometryCheck | None = None) -> int:
    """How far apart in actuation time two candidates still compete, ns: :func:`rival_window_s`, capped at
    ``max_rival_window_s``."""
    return round(min(rival_window_s(config, state, geometry, odometry), config.max_rival_window_s) * 1e9)


def rival_window_s(config: AssociationConfig, state: ReckonedState | None, geometry: VehicleGeometry,
                   odometry: OdometryCheck | None = None) -> float:
    """The uncapped rival window, seconds: ``group_window_s``, widened to the time the vehicle takes to cover the
    along-road width of its gate, ``2 sqrt(gate_chi2) sigma_along / speed`` (two crossings both inside the gate can
    be that far apart; module docstring), or the signature's width (:func:`odometry_width_m`) when narrower. A
    candidate whose loop is not reachable gets ``group_window_s`` (it is rejected anyway)."""
    base_s = config.group_window_s
    if state is not None:
        pxx, pxy, pyy = front_bumper_cov(state, geometry)
        c, s = math.cos(state.heading_rad), math.sin(state.heading_rad)
        sigma_along = math.sqrt(max(c * c * pxx + 2.0 * c * s * pxy + s * s * pyy, 0.0))
        width_m = 2.0 * math.sqrt(config.gate_chi2) * sigma_along
        if odometry is not None:
            if not odometry.paths:
                return base_s
            width_m = min(width_m, odometry_width_m(odometry, config))
        speed = abs(state.speed_mps)
        reach_s = width_m / speed if speed > 0.1 else 0.0
        base_s = max(base_s, reach_s)
    return base_s
