"""``cvis eval real``: the real-drive evaluation, reading a drive directory (thin I/O around
:mod:`obu.reckoning.realdrive`, which does the pure work).

A drive directory holds (as ``../shared/data/comma2k19-rav4-i280/`` does):

* ``can0.log`` -- the CAN frames (any format ``can.LogReader`` reads), decoded with the vehicle profile
  (default ``toyota_rav4_2017``);
* ``ground_truth.csv`` -- the truth pose, header ``t_s,east_m,north_m,...`` with ``v_east_mps,v_north_mps``
  (seconds on the CAN log's clock; local east-north frame, metres; velocities m/s).

Virtual loops every ``spacing_m`` metres of the truth path, errors along and across the truth path direction
(along > 0: the reckoning is ahead, cross > 0: to its left), statistics of the absolute errors from the first
applied fix on (``along``/``cross``) and from the second one on (``*_converged``: one inter-loop distance learned):
see :mod:`obu.reckoning.realdrive`.

Goal (issue 3): at 250 m loop spacing, cross-track p95 < 0.5 m and along-track p95 < 1 m (from the first fix).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from obu.can.source import read_log_samples
from obu.profile import VehicleProfile, find_profile
from obu.reckoning.realdrive import (
    METHODS,
    DriveResult,
    ErrorStats,
    Trace,
    Truth,
    place_virtual_loops,
    run_reckoner,
    track_errors,
)
from obu.reckoning.realdrive import evaluate as evaluate_drive
from obu.reckoning.types import ReckonerConfig, YawSource
from obu.sample import MotionSample

__all__ = [
    "DEFAULT_PROFILE",
    "GOAL_SPACING_M",
    "Drive",
    "DriveDataError",
    "RealGoal",
    "goal_checks",
    "load_drive",
    "result_to_dict",
    "run_real",
    "trace_for_plot",
]

DEFAULT_PROFILE = "toyota_rav4_2017"
CAN_FILE = "can0.log"
TRUTH_FILE = "ground_truth.csv"
TRUTH_COLUMNS = ("t_s", "east_m", "north_m", "v_east_mps", "v_north_mps")
GOAL_SPACING_M = 250.0
GOAL_CROSS_P95_M = 0.5
GOAL_ALONG_P95_M = 1.0


class DriveDataError(ValueError):
    """The drive directory is missing, incomplete or unreadable (the message names the file and the problem)."""


@dataclass(frozen=True, slots=True)
class Drive:
    """A real drive loaded from its directory: decoded samples, ground truth and the vehicle profile."""

    path: Path
    profile: VehicleProfile
    samples: list[MotionSample]
    truth: Truth

    @property
    def length_m(self) -> float:
        return float(self.truth.arclength_m()[-1])

    @property
    def duration_s(self) -> float:
        return float(self.truth.t_ns[-1] - self.truth.t_ns[0]) * 1e-9


MIN_TRUTH_COVER = 0.8
MAX_TRUTH_VALUE = 1e10
"""The share of the CAN log's time span the ground truth must cover to be evaluated."""


def _read_truth(path: Path) -> Truth:
    if not path.is_file():
        raise DriveDataError(f"{path}: no such file (the drive's ground truth)")
    try:
        with path.open(encoding="utf-8") as f:
            header = [h.strip() for h in f.readline().split(",")]
    except (OSError, UnicodeDecodeError) as exc:
        raise DriveDataError(f"{path}: cannot read the ground truth: {exc}") from None
    missing = [c for c in TRUTH_COLUMNS if c not in header]
    if missing:
        raise DriveDataError(f"{path}: header lacks column(s) {', '.join(missing)} (has {', '.join(header)})")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (ValueError, UnicodeDecodeError) as exc:
        raise DriveDataError(f"{path}: not a numeric CSV: {exc}") from None
    if data.shape[0] < 2 or data.shape[1] != len(header):
        raise DriveDataError(f"{path}: need >= 2 rows of {len(header)} columns, got shape {data.shape}")
    if not np.all(np.isfinite(data)):
        raise DriveDataError(f"{path}: non-finite values in the ground truth")
    if np.abs(data).max() > MAX_TRUTH_VALUE:
        raise DriveDataError(f"{path}: a value beyond {MAX_TRUTH_VALUE:g} (times s, positions m and speeds m/s in "
                             "a local frame are far smaller)")
    col = {name: data[:, header.index(name)] for name in TRUTH_COLUMNS}
    try:
        return Truth.from_seconds(col["t_s"], col["east_m"], col["north_m"], col["v_east_mps"], col["v_north_mps"])
    except ValueError as exc:
        raise DriveDataError(f"{path}: {exc}") from None


def load_drive(path: str | Path, profile: str | Path = DEFAULT_PROFILE) -> Drive:
    """Read a drive directory (see the module docstring); :class:`DriveDataError` says what is wrong where."""
    root = Path(path)
    if not root.is_dir():
        raise DriveDataError(f"{root}: no such drive directory")
    can_path = root / CAN_FILE
    if not can_path.is_file():
        raise DriveDataError(f"{can_path}: no such file (the drive's CAN log)")
    truth = _read_truth(root / TRUTH_FILE)
    prof = find_profile(profile)
    try:
        samples = read_log_samples(prof, can_path)
    except (ValueError, OSError) as exc:
        raise DriveDataError(f"{can_path}: unreadable CAN log: {exc}") from None
    if len(samples) < 2:
        raise DriveDataError(f"{can_path}: decoded {len(samples)} motion samples with profile {prof.name!r}")
    t0, t1 = samples[0].t_ns, samples[-1].t_ns
    if t1 < truth.t_ns[0] or t0 > truth.t_ns[-1]:
        raise DriveDataError(f"{root}: the CAN log ({t0 * 1e-9:.1f}-{t1 * 1e-9:.1f} s) and the ground truth "
                             f"({truth.t_ns[0] * 1e-9:.1f}-{truth.t_ns[-1] * 1e-9:.1f} s) do not overlap in time")
    overlap_ns = min(t1, int(truth.t_ns[-1])) - max(t0, int(truth.t_ns[0]))
    if overlap_ns < MIN_TRUTH_COVER * (t1 - t0):  # a truncated truth would score a few metres as a whole drive
        raise DriveDataError(f"{root}: the ground truth covers {overlap_ns * 1e-9:.1f} s of the CAN log's "
                             f"{(t1 - t0) * 1e-9:.1f} s (at least {MIN_TRUTH_COVER:.0%} needed)")
    return Drive(root, prof, samples, truth)


def reckoner_config(yaw_source: str | YawSource = YawSource.STEERING) -> ReckonerConfig:
    return ReckonerConfig(yaw_source=YawSource(yaw_source))


def run_real(drive: Drive, spacings_m: Sequence[float] = (100.0, 250.0, 500.0),
             methods: Sequence[str] = METHODS, yaw_source: str | YawSource = YawSource.STEERING) -> list[DriveResult]:
    """Every (spacing, method) row: :func:`obu.reckoning.realdrive.evaluate` on the drive."""
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"method {m!r}: expected one of {', '.join(METHODS)}")
    return evaluate_drive(drive.samples, drive.truth, drive.profile.geometry, spacings_m, methods,
                          config=reckoner_config(yaw_source))


def _stats(s: ErrorStats) -> dict[str, float | None]:
    return {k: (None if math.isnan(v) else v) for k, v in (("mean_m", s.mean_m), ("p95_m", s.p95_m),
                                                            ("max_m", s.max_m))}


def result_to_dict(r: DriveResult, yaw_source: str | YawSource = YawSource.STEERING) -> dict[str, Any]:
    """One row as JSON-ready data (metres, rad, dimensionless; NaN -> None)."""
    learned = None
    if r.learned is not None:
        lp = r.learned
        learned = {"speed_scale": lp.speed_scale, "sigma_speed_scale": lp.sigma_speed_scale,
                   "steering_offset_rad": lp.steering_offset_rad,
                   "sigma_steering_offset_rad": lp.sigma_steering_offset_rad,
                   "understeer_gradient_s2pm": lp.understeer_gradient_s2pm,
                   "sigma_understeer_gradient_s2pm": lp.sigma_understeer_gradient_s2pm,
                   "yaw_rate_bias_rps": lp.yaw_rate_bias_rps, "sigma_yaw_rate_bias_rps": lp.sigma_yaw_rate_bias_rps}

    def frac(v: float) -> float | None:
        return None if math.isnan(v) else v

    return {"method": r.method, "yaw_source": str(YawSource(yaw_source)) if r.method == "ours" else None,
            "spacing_m": r.spacing_m, "n_fixes": r.n_fixes, "n_samples": r.n_samples,
            "along": _stats(r.along), "cross": _stats(r.cross),
            "along_converged": _stats(r.along_converged), "cross_converged": _stats(r.cross_converged),
            "cross_within_1sigma": frac(r.cross_within_1sigma), "cross_within_2sigma": frac(r.cross_within_2sigma),
            "learned": learned}


@dataclass(frozen=True, slots=True)
class RealGoal:
    """One goal line: ``value`` compared with ``limit`` (``passed`` = value < limit)."""

    name: str
    method: str
    value: float
    limit: float

    @property
    def passed(self) -> bool:
        return math.isfinite(self.value) and self.value < self.limit


def goal_checks(rows: Sequence[DriveResult]) -> list[RealGoal]:
    """The issue's goals for every method evaluated at :data:`GOAL_SPACING_M` (empty if that spacing is absent)."""
    out = []
    for r in rows:
        if abs(r.spacing_m - GOAL_SPACING_M) > 1e-9:
            continue
        out.append(RealGoal(f"cross-track p95 < {GOAL_CROSS_P95_M} m at {GOAL_SPACING_M:.0f} m", r.method,
                            r.cross.p95_m, GOAL_CROSS_P95_M))
        out.append(RealGoal(f"along-track p95 < {GOAL_ALONG_P95_M} m at {GOAL_SPACING_M:.0f} m", r.method,
                            r.along.p95_m, GOAL_ALONG_P95_M))
    return out


@dataclass(frozen=True, slots=True)
class PlotTrace:
    """What the real-drive plot needs: truth and reckoned front bumper (m), errors, distance since the last fix."""

    truth_x_m: np.ndarray
    truth_y_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    along_m: np.ndarray
    cross_m: np.ndarray
    sigma_cross_m: np.ndarray
    s_since_fix_m: np.ndarray
    s_m: np.ndarray
    fix_xy_m: np.ndarray


def trace_for_plot(drive: Drive, spacing_m: float, method: str,
                   yaw_source: str | YawSource = YawSource.STEERING) -> PlotTrace:
    """One reckoner run at one spacing, with per-sample errors and path distance since the last loop."""
    fixes = place_virtual_loops(drive.truth, spacing_m)
    tr: Trace = run_reckoner(drive.samples, drive.profile.geometry, fixes, method, config=reckoner_config(yaw_source))
    along, cross, sig, mask = track_errors(tr, drive.truth)
    s_truth = drive.truth.arclength_m()
    tt = drive.truth.t_ns.astype(np.float64)
    s_at = np.interp(tr.t_ns.astype(np.float64), tt, s_truth)
    fix_s = np.interp(np.array([f.t_ns for f in fixes], dtype=np.float64), tt, s_truth)
    k = np.searchsorted(fix_s, s_at, side="right") - 1
    since = np.where(k >= 0, s_at - fix_s[np.clip(k, 0, None)], np.nan)
    fix_xy = np.array([[f.x_m, f.y_m] for f in fixes]).reshape(-1, 2)
    return PlotTrace(drive.truth.x_m, drive.truth.y_m, tr.x_m[mask], tr.y_m[mask], along[mask], cross[mask],
                     sig[mask], since[mask], s_at[mask], fix_xy)
