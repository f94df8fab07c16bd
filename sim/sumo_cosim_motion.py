"""From a SUMO trajectory to a car's motion, its ground truth and its CAN frames (pure: arrays in, arrays out).

SUMO moves each vehicle's **front bumper** along its lanes (the FCD ``x``/``y``, every step); it has no wheels, no
steering and, by default, lane changes in which the bumper slides sideways at a constant rate. cvis needs the motion
of the simulated car behind that bumper: rear-axle speed, yaw rate and road-wheel angle, at the CAN rate, so that
:class:`sim.ecu.Ecu` can measure it (with its sensor errors) and the OBU's reckoning can integrate it.

The inverse kinematic model (:func:`reconstruct`), in the network frame (x east, y north, m; headings CCW from +x):

1. **Geometry, smoothed**: the bumper's path (the polyline through the FCD points) is resampled every 0.1 m of arc
   length and smoothed by a Gaussian of ``smooth_m`` (default 2 m) in arc length (the ends padded by point
   reflection, which keeps a straight end straight). This rounds the corners of SUMO's lane changes (a sideways
   slide at a constant rate, switched on and off) and of its junction polylines into curves a car can drive; the
   smoothed path stays within :attr:`Motion.max_deviation_m` of SUMO's points (reported per vehicle: centimetres,
   a few decimetres in tight turns, up to about a metre where SUMO changes lanes at walking pace in a queue, a
   sideways slide no car can drive). On straight road it is SUMO's path.
2. **Timing, SUMO's own**: the distance travelled along the path at each SUMO step is kept and interpolated onto a
   grid of ``rate_hz`` by a monotone cubic (C1, never backwards), so the car's speed is SUMO's speed (its steps
   rounded off) and the bumper is where SUMO put it along the road at every step.
3. **Rear axle** (the kinematic bicycle model: the rear axle never slides sideways): the axle follows the bumper at
   the fixed distance ``d`` = wheelbase + front overhang (a discrete tractrix). Each grid step the axle moves
   along the chord of its arc, i.e. in the direction of the mean of the old and the new body heading, to the
   point ``d`` behind the new bumper position; the new heading is the direction from that point to the bumper
   (solved by two fixed-point iterations). So the car's front bumper is exactly on the smoothed SUMO path and
   speed and yaw rate integrate back to the axle's path (centimetres over kilometres). The start heading is SUMO's
   angle at insertion.
4. **Signals** per grid interval: rear-axle speed ``v = ds / dt`` (signed), yaw rate ``r = dpsi / dt``, path
   curvature ``kappa = dpsi / ds`` (held while standing), averaged onto the grid points; the road-wheel angle from
   the OBU's own steering model ``kappa = tan(delta) / (L + K v^2)`` (understeer gradient ``K`` of the profile) and
   clipped to ``max_steer_rad``. At the CoG (``b`` ahead of the rear axle) ``vx = v`` and ``vy = b r``.

:func:`truth_series` turns a :class:`Motion` into the sim's :class:`sim.truth.TruthSeries` (front bumper on the
database's sections, geometric lane as the sim defines it); :func:`ecu_frames` has an :class:`sim.ecu.Ecu` measure the
motion at its own message schedule (state linearly interpolated between grid points, as the world does between
physics steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt

from road_db.index import RoadIndex
from sim.ecu import CanFrame, Ecu, SensorTruth
from sim.truth import TruthSeries

__all__ = ["CarGeometry", "Motion", "ecu_frames", "gaussian_smooth", "monotone_cubic", "reconstruct", "smooth_path",
           "truth_series"]

FloatArray = npt.NDArray[np.float64]
_SCALARS = ("max_deviation_m", "steer_clipped")


@dataclass(frozen=True, slots=True)
class CarGeometry:
    """What the inverse model needs of the car (m; ``understeer_s2pm`` s^2/m; ``max_steer_rad`` road wheels)."""

    wheelbase_m: float
    b_m: float
    front_overhang_m: float
    understeer_s2pm: float = 0.0
    max_steer_rad: float = 0.6

    @property
    def axle_to_bumper_m(self) -> float:
        return self.wheelbase_m + self.front_overhang_m


@dataclass(frozen=True)
class Motion:
    """A car's motion on the grid ``t_ns`` (UTC ns, sim clock): front bumper and rear axle (m), body heading (rad,
    unwrapped), rear-axle speed (m/s), yaw rate (rad/s), curvature (1/m), road-wheel angle and its rate (rad,
    rad/s), acceleration (m/s^2). ``steer_clipped``: grid points whose steering hit ``max_steer_rad``, and
    ``max_deviation_m`` the smoothing's largest shift of a SUMO point, both over the whole trace."""

    t_ns: npt.NDArray[np.int64]
    front_x_m: FloatArray
    front_y_m: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray
    speed_mps: FloatArray
    yaw_rate_rps: FloatArray
    curvature_1pm: FloatArray
    steer_rad: FloatArray
    steer_rate_rps: FloatArray
    accel_mps2: FloatArray
    max_deviation_m: float
    steer_clipped: int

    def since(self, t_ns: int) -> Motion:
        """The motion from the first grid point at or after ``t_ns`` on (the same object when that is the start)."""
        k = int(np.searchsorted(self.t_ns, t_ns))
        if k == 0:
            return self
        arrays = {f.name: getattr(self, f.name)[k:] for f in fields(self) if f.name not in _SCALARS}
        return Motion(**arrays, max_deviation_m=self.max_deviation_m, steer_clipped=self.steer_clipped)


def gaussian_smooth(values: FloatArray, sigma_samples: float) -> FloatArray:
    """Gaussian smoothing (``sigma`` in samples), the ends padded by point reflection (linear trends kept)."""
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    if sigma_samples <= 0.0 or n < 3:
        return v.copy()
    m = min(math.ceil(3.0 * sigma_samples), n - 1)
    k = np.arange(-m, m + 1, dtype=np.float64)
    w = np.exp(-0.5 * (k / sigma_samples) ** 2)
    w /= w.sum()
    padded = np.concatenate((2.0 * v[0] - v[m:0:-1], v, 2.0 * v[-1] - v[-2:-m - 2:-1]))
    return np.convolve(padded, w, mode="valid")


def monotone_cubic(values: FloatArray, u: FloatArray) -> FloatArray:
    """Monotone cubic Hermite interpolation (Fritsch-Butland slopes: harmonic mean of the neighbouring secants,
    0 at a local extremum) of ``values`` at knots 0, 1, ..., n-1, at positions ``u`` in [0, n-1]: C1, and
    non-decreasing wherever the values are (a distance never runs backwards)."""
    y = np.asarray(values, dtype=np.float64)
    n = len(y)
    if n == 1:
        return np.full(len(u), y[0])
    d = np.diff(y)
    slope = np.empty(n)
    slope[0], slope[-1] = d[0], d[-1]
    if n > 2:
        a, b = d[:-1], d[1:]
        same = a * b > 0.0
        slope[1:-1] = np.where(same, 2.0 * a * b / np.where(same, a + b, 1.0), 0.0)
    k = np.clip(np.floor(u).astype(np.int64), 0, n - 2)
    t = np.asarray(u, dtype=np.float64) - k
    t2, t3 = t * t, t * t * t
    return ((2.0 * t3 - 3.0 * t2 + 1.0) * y[k] + (t3 - 2.0 * t2 + t) * slope[k] + (-2.0 * t3 + 3.0 * t2) * y[k + 1]
            + (t3 - t2) * slope[k + 1])


def smooth_path(x_m: FloatArray, y_m: FloatArray, sigma_m: float, spacing_m: float = 0.1
                ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """A polyline's geometry smoothed by a Gaussian of ``sigma_m`` in arc length (resampled every ``spacing_m``;
    the ends padded by point reflection, so a straight end stays straight). Returns ``(s_m, xs, ys, s_knots)``:
    the arc-length grid and the smoothed points on it, and each input point's arc length along the input."""
    seg = np.hypot(np.diff(x_m), np.diff(y_m))
    s_knots = np.concatenate(([0.0], np.cumsum(seg)))
    total = float(s_knots[-1])
    if total < 2.0 * spacing_m:
        return s_knots, np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64), s_knots
    keep = np.concatenate(([True], seg > 1e-9))
    grid = np.linspace(0.0, total, max(math.ceil(total / spacing_m), 2) + 1)
    gx = np.interp(grid, s_knots[keep], np.asarray(x_m)[keep])
    gy = np.interp(grid, s_knots[keep], np.asarray(y_m)[keep])
    step = grid[1] - grid[0]
    return grid, gaussian_smooth(gx, sigma_m / step), gaussian_smooth(gy, sigma_m / step), s_knots


def _to_grid(mid: FloatArray) -> FloatArray:
    """Values of the ``n - 1`` intervals (``mid[0]`` unused: interval ``k`` ends at point ``k``) onto the ``n``
    points: the mean of the two intervals around each point (one interval at the ends)."""
    n = len(mid)
    out = np.empty(n)
    if n == 1:
        out[0] = 0.0
        return out
    out[0] = mid[1]
    out[-1] = mid[-1]
    if n > 2:
        out[1:-1] = 0.5 * (mid[1:-1] + mid[2:])
    return out


def reconstruct(t_s: FloatArray, front_x_m: FloatArray, front_y_m: FloatArray, angle0_deg: float, *,
                t0_ns: int, begin_s: float, step_s: float, rate_hz: float, smooth_m: float,
                car: CarGeometry) -> Motion:
    """The car's motion behind a SUMO front-bumper trace (module docstring). ``t_s``: SUMO times of the rows
    (uniform ``step_s`` apart); SUMO time ``begin_s`` is sim time ``t0_ns``."""
    n = len(t_s)
    if n < 2:
        raise ValueError("a trace needs at least two rows")
    grid_s, xs, ys, s_knots = smooth_path(front_x_m, front_y_m, smooth_m)
    dev = float(np.max(np.hypot(np.interp(s_knots, grid_s, xs) - front_x_m,
                                np.interp(s_knots, grid_s, ys) - front_y_m)))
    period_ns = round(1e9 / rate_hz)
    start_ns = t0_ns + round((float(t_s[0]) - begin_s) * 1e9)
    span_ns = round((float(t_s[-1]) - float(t_s[0])) * 1e9)
    m = span_ns // period_ns + 1
    t_ns = start_ns + np.arange(m, dtype=np.int64) * period_ns
    s_t = monotone_cubic(s_knots, (t_ns - start_ns).astype(np.float64) / (step_s * 1e9))
    fx = np.interp(s_t, grid_s, xs)
    fy = np.interp(s_t, grid_s, ys)
    d = car.axle_to_bumper_m
    psi0 = math.radians(90.0 - angle0_deg)
    rx = np.empty(m)
    ry = np.empty(m)
    th = np.empty(m)
    ds = np.zeros(m)
    x_r, y_r = float(fx[0]) - d * math.cos(psi0), float(fy[0]) - d * math.sin(psi0)
    rx[0], ry[0], th[0] = x_r, y_r, psi0
    fxl, fyl = fx.tolist(), fy.tolist()
    heading = psi0
    for k in range(1, m):
        dx, dy = fxl[k] - x_r, fyl[k] - y_r
        dist = math.hypot(dx, dy)
        step = 0.0
        if dist > 1e-9:
            new = heading + (math.atan2(dy, dx) - heading + math.pi) % (2.0 * math.pi) - math.pi
            for _ in range(2):  # move the axle along the chord of the arc: the mean of the old and new heading
                mid = 0.5 * (heading + new)
                ux, uy = math.cos(mid), math.sin(mid)
                along, side = dx * ux + dy * uy, dx * uy - dy * ux
                step = along - math.sqrt(max(d * d - side * side, 0.0))
                nx, ny = x_r + step * ux, y_r + step * uy
                new = heading + (math.atan2(fyl[k] - ny, fxl[k] - nx) - heading + math.pi) % (2.0 * math.pi) - math.pi
            heading = new
            x_r, y_r = fxl[k] - d * math.cos(heading), fyl[k] - d * math.sin(heading)
        ds[k] = step
        rx[k], ry[k], th[k] = x_r, y_r, heading
    dt_s = period_ns / 1e9
    dth = np.zeros(m)
    dth[1:] = np.diff(th)
    v = _to_grid(ds / dt_s)
    r = _to_grid(dth / dt_s)
    kappa_mid = np.full(m, np.nan)
    moving = np.abs(ds) > 1e-3
    kappa_mid[moving] = dth[moving] / ds[moving]
    kappa_mid[0] = np.nan
    valid = np.flatnonzero(np.isfinite(kappa_mid))
    if len(valid):
        idx = np.maximum.accumulate(np.where(np.isfinite(kappa_mid), np.arange(m), -1))
        kappa_mid = np.where(idx >= 0, kappa_mid[np.maximum(idx, 0)], kappa_mid[valid[0]])
    else:
        kappa_mid = np.zeros(m)
    kappa = _to_grid(kappa_mid)
    delta = np.arctan(kappa * (car.wheelbase_m + car.understeer_s2pm * v * v))
    clipped = int(np.count_nonzero(np.abs(delta) > car.max_steer_rad))
    delta = np.clip(delta, -car.max_steer_rad, car.max_steer_rad)
    drate = np.gradient(delta, dt_s) if m > 1 else np.zeros(m)
    accel = np.gradient(v, dt_s) if m > 1 else np.zeros(m)
    return Motion(t_ns, fx, fy, rx, ry, th, v, r, kappa, delta, drate, accel, dev, clipped)


def _edge_of(lane: str) -> str | None:
    """The SUMO edge of a lane ID; None for an internal (junction) lane."""
    if lane.startswith(":"):
        return None
    return lane.rsplit("_", 1)[0]


def truth_series(index: RoadIndex, vehicle_id: str, motion: Motion, lanes: tuple[str, ...], *, row0_ns: int,
                 step_s: float, car: CarGeometry, section_of: dict[str, str]) -> TruthSeries:
    """The sim's truth columns for ``motion``. ``lanes``: the SUMO lane of each FCD row, the first at ``row0_ns``
    (sim clock), ``step_s`` apart; ``section_of`` maps SUMO
    edge IDs to the database's section IDs (edges that are not sections are left out). Each grid point is placed
    on the section of the row before it, else of the row after it (when the bumper is within that section's length),
    else it is inside an intersection (section and lane '', ``s_m``/``offset_m`` NaN)."""
    m = len(motion.t_ns)
    n = len(lanes)
    u = (motion.t_ns - row0_ns).astype(np.float64) / (step_s * 1e9)
    k = np.clip(np.floor(u + 1e-9).astype(np.int64), 0, n - 1)
    k_next = np.minimum(k + 1, n - 1)
    row_sec = np.array([section_of.get(_edge_of(ln) or "", "") for ln in lanes], dtype="<U64")
    pts = np.column_stack((motion.front_x_m, motion.front_y_m))
    sec = np.full(m, "", dtype="<U64")
    s_m = np.full(m, np.nan)
    off = np.full(m, np.nan)
    for cand in (row_sec[k], row_sec[k_next]):
        pending = (sec == "") & (cand != "")
        for sid in np.unique(cand[pending]).tolist():
            sel = np.flatnonzero(pending & (cand == sid))
            ss, oo = index.project_many(pts[sel], sid)
            inside = (ss >= -0.05) & (ss <= index.section_length_m(sid) + 0.05)
            hit = sel[inside]
            sec[hit], s_m[hit], off[hit] = sid, ss[inside], oo[inside]
    lane = np.full(m, "", dtype="<U64")
    lane_off = np.full(m, np.nan)
    for j in np.flatnonzero(sec != "").tolist():
        la = index.lane_at(str(sec[j]), float(s_m[j]), float(off[j]))
        if la is not None:
            lane[j] = la.id
            lane_off[j] = float(off[j]) - la.centre_offset_m
    heading = (motion.heading_rad + np.pi) % (2.0 * np.pi) - np.pi
    step = np.hypot(np.diff(motion.front_x_m), np.diff(motion.front_y_m))
    return TruthSeries(
        vehicle_id=vehicle_id, t_ns=motion.t_ns, x_m=motion.x_m, y_m=motion.y_m, heading_rad=heading,
        speed_mps=motion.speed_mps, yaw_rate_rps=motion.yaw_rate_rps, vx_mps=motion.speed_mps,
        vy_mps=car.b_m * motion.yaw_rate_rps, steer_rad=motion.steer_rad, accel_mps2=motion.accel_mps2,
        front_x_m=motion.front_x_m, front_y_m=motion.front_y_m, section_id=sec, lane_id=lane, s_m=s_m,
        offset_m=off, lane_offset_m=lane_off, in_intersection=sec == "",
        route_s_m=np.concatenate(([0.0], np.cumsum(step))),
    )


def ecu_frames(ecu: Ecu, motion: Motion, b_m: float) -> list[CanFrame]:
    """The frames ``ecu`` sends while ``motion`` lasts, in bus-time order (each message measured on its own
    schedule; the motion linearly interpolated between grid points)."""
    t = motion.t_ns
    m = len(t)
    if m < 2:
        return []
    t_first, t_last = int(t[0]), int(t[-1])
    period = int(t[1] - t[0])
    v, r = motion.speed_mps.tolist(), motion.yaw_rate_rps.tolist()
    d, dr = motion.steer_rad.tolist(), motion.steer_rate_rps.tolist()
    frames: list[CanFrame] = []
    bound = 4 * len(ecu.model.plans) * ((t_last - t_first) // 1_000_000 + 10)  # >= one call per message per ms
    for _ in range(bound):
        tm = ecu.next_due_ns
        if tm > t_last:
            break
        i = min(max((tm - t_first) // period, 0), m - 2)
        f = min(max((tm - t_first - i * period) / period, 0.0), 1.0)
        ri = r[i] + f * (r[i + 1] - r[i])
        truth = SensorTruth(v[i] + f * (v[i + 1] - v[i]), b_m * ri, ri, d[i] + f * (d[i + 1] - d[i]),
                            dr[i] + f * (dr[i + 1] - dr[i]))
        frames.extend(ecu.measure(tm, truth))
    frames.sort(key=lambda fr: fr.t_ns)
    return frames
