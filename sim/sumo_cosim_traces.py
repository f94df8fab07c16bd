"""Reading SUMO's outputs for the co-simulation: FCD traces per vehicle, instantInductionLoop events (file reading
only; streamed with expat, so a large trace costs no DOM).

FCD (``<fcd-export>``, one ``<timestep time=...>`` holding one ``<vehicle>`` per vehicle in the network): ``x``/``y``
are the **front bumper centre** in the network frame (m; the road database imported from the same net uses that
frame), ``angle`` the heading in navigational degrees (0 = north, clockwise), ``speed`` m/s, ``pos`` m along
``lane`` (SUMO lane ID; internal junction lanes start with ``:``). Times are SUMO seconds.

A **teleport** (SUMO removes a stuck vehicle and reinserts it further on its route) shows in the trace either as a
gap in time (the vehicle is out of the network for some steps: a time step > 1.5 FCD steps) or, when SUMO ends the
teleport in the step it began, as a position jump with no gap. A jump is a step whose straight-line distance
``d`` between consecutive front-bumper positions exceeds what the vehicle can have driven in it (:func:`max_step_m`):

    d > JUMP_SPEED_FACTOR * max(v[k], v[k+1]) * dt + JUMP_SLACK_M

SUMO moves a vehicle by at most ``max(v[k], v[k+1]) * dt`` along its lanes in a step (Euler: ``v[k+1] * dt``,
ballistic: the mean of the two); the factor 2 covers lane shapes longer than their ``length`` (positions are
scaled onto the shape) and the slack of 5 m an instantaneous lane change (one lane width sideways, if the config
asks SUMO for instant lane changes). A teleport puts the vehicle on a later edge, far beyond that. Only the part
before the first gap or jump is kept (:attr:`Trace.truncated`), since no car can drive a teleport. In a network
built without internal links (``netconvert --no-internal-links``) SUMO reports no position inside a junction, so
a junction crossing wider than the bound is such a jump too and cuts the trace there (no car can drive that either).

instantInductionLoop output (``<instantE1>``, ``<instantOut id time state vehID .../>``): ``enter`` when the front
bumper passes the detector, ``leave`` when the rear bumper does (:class:`LoopEvent`).
"""

from __future__ import annotations

import xml.parsers.expat
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from sim.sumo_cosim_sumo import SumoCosimError

__all__ = ["JUMP_SLACK_M", "JUMP_SPEED_FACTOR", "FcdRead", "LoopEvent", "Trace", "max_step_m", "read_fcd",
           "read_instant"]

FloatArray = npt.NDArray[np.float64]

JUMP_SPEED_FACTOR = 2.0
"""How many times the distance SUMO's speed allows in a step the position may move before it is a jump."""
JUMP_SLACK_M = 5.0
"""Metres a position may move in a step beyond the speed bound (an instantaneous lane change: one lane width)."""


@dataclass(frozen=True)
class Trace:
    """One vehicle's FCD rows (one per SUMO step while it was in the network; module docstring for the fields)."""

    sumo_id: str
    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    angle_deg: FloatArray
    speed_mps: FloatArray
    pos_m: FloatArray
    lane: tuple[str, ...]
    truncated: bool = False

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass(frozen=True)
class FcdRead:
    """The traces by SUMO vehicle ID (in order of first appearance), the step and the last timestep's time."""

    traces: dict[str, Trace]
    step_s: float
    last_t_s: float
    rows: int


def _parse(path: Path, start: object) -> None:
    parser = xml.parsers.expat.ParserCreate()
    parser.StartElementHandler = start  # type: ignore[assignment]
    try:
        with path.open("rb") as fh:
            parser.ParseFile(fh)
    except OSError as exc:
        raise SumoCosimError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except xml.parsers.expat.ExpatError as exc:
        raise SumoCosimError(f"{path}:{exc.lineno}: not well-formed XML: "
                             f"{xml.parsers.expat.ErrorString(exc.code)}") from None


def read_fcd(path: str | Path) -> FcdRead:
    """Every vehicle's trace in a SUMO FCD file (module docstring). :class:`SumoCosimError` for a file that is
    not FCD output or has rows without the needed attributes."""
    path = Path(path)
    rows: dict[str, list[tuple[float, float, float, float, float, float, str]]] = {}
    times: list[float] = []
    bad: list[int] = []
    roots: list[str] = []

    def start(tag: str, attrs: dict[str, str]) -> None:
        if not roots:
            roots.append(tag)
            if tag != "fcd-export":
                raise SumoCosimError(f"{path}: not SUMO FCD output (root <{tag}>, expected <fcd-export>)")
            return
        if tag == "timestep":
            try:
                times.append(float(attrs["time"]))
            except (KeyError, ValueError):
                raise SumoCosimError(f"{path}: a <timestep> without a time") from None
        elif tag == "vehicle":
            try:
                row = (times[-1], float(attrs["x"]), float(attrs["y"]), float(attrs["angle"]),
                       float(attrs["speed"]), float(attrs["pos"]), attrs["lane"])
            except (KeyError, ValueError, IndexError):
                bad.append(1)
                return
            rows.setdefault(attrs["id"], []).append(row)

    _parse(path, start)
    if bad:
        raise SumoCosimError(f"{path}: {len(bad)} vehicle rows without x, y, angle, speed, pos and lane "
                             "(run SUMO with --fcd-output.attributes id,x,y,angle,speed,pos,lane)")
    if len(times) < 2:
        raise SumoCosimError(f"{path}: fewer than two time steps")
    step = round(float(np.median(np.diff(np.asarray(times[: min(len(times), 1000)])))), 6)
    if not step > 0.0:
        raise SumoCosimError(f"{path}: time steps are not increasing")
    traces = {vid: _trace(vid, r, step) for vid, r in rows.items()}
    return FcdRead(traces, step, times[-1], sum(len(r) for r in rows.values()))


def max_step_m(speed_mps: FloatArray, dt_s: FloatArray) -> FloatArray:
    """The largest front-bumper displacement (m) that is not a jump, per step between consecutive FCD rows
    (``speed_mps``: the rows' speeds, m/s, ``(N,)``; ``dt_s``: the steps, s, ``(N - 1,)``; module docstring)."""
    v_mps = np.maximum(np.abs(speed_mps[1:]), np.abs(speed_mps[:-1]))
    return np.asarray(JUMP_SPEED_FACTOR * v_mps * dt_s + JUMP_SLACK_M, dtype=np.float64)


def _trace(vid: str, rows: list[tuple[float, float, float, float, float, float, str]], step_s: float) -> Trace:
    t = np.array([r[0] for r in rows])
    x, y, angle, speed, pos = (np.array([r[i] for r in rows], dtype=np.float64) for i in range(1, 6))
    dt_s = np.diff(t)
    step_m = np.hypot(np.diff(x), np.diff(y))
    cuts = np.flatnonzero((dt_s > 1.5 * step_s) | (step_m > max_step_m(speed, dt_s)))
    n = int(cuts[0]) + 1 if len(cuts) else len(rows)
    return Trace(vid, t[:n], x[:n], y[:n], angle[:n], speed[:n], pos[:n], tuple(r[6] for r in rows[:n]),
                 truncated=n < len(rows))


@dataclass(frozen=True, slots=True)
class LoopEvent:
    """One instantInductionLoop event: SUMO seconds, detector ID (as in the file), ``enter``/``leave``, vehicle."""

    t_s: float
    detector: str
    state: str
    sumo_vehicle: str


def read_instant(path: str | Path) -> list[LoopEvent]:
    """The enter and leave events of an instantInductionLoop output file, in time order (an absent file: none --
    SUMO writes it only when a detector exists)."""
    path = Path(path)
    if not path.exists():
        return []
    out: list[LoopEvent] = []
    seen_root: list[str] = []

    def start(tag: str, attrs: dict[str, str]) -> None:
        if not seen_root:
            seen_root.append(tag)
            if tag != "instantE1":
                raise SumoCosimError(f"{path}: not instantInductionLoop output (root <{tag}>)")
            return
        if tag == "instantOut" and attrs.get("state") in ("enter", "leave"):
            try:
                out.append(LoopEvent(float(attrs["time"]), attrs["id"], attrs["state"], attrs["vehID"]))
            except (KeyError, ValueError):
                return

    _parse(path, start)
    out.sort(key=lambda e: (e.t_s, e.state != "leave"))
    return out
