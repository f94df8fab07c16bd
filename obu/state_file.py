"""The OBU's learned parameters across trips: a small JSON file, written atomically, read at start.

A real vehicle keeps what its reckoner learned (wheel speed scale, steering offset, understeer gradient, gyro
bias, each with its 1-sigma) from one trip to the next; the daemon does the same with this file::

    {"format": "cvis-obu-state", "version": 1, "vehicle_id": "car0", "profile": "cvis_sim_car",
     "saved_at_ns": 1700000000000000000,
     "learned": {"speed_scale": 1.002, "steering_offset_rad": 0.006, "understeer_gradient_s2pm": 0.0,
                 "yaw_rate_bias_rps": -0.0022, "sigma_speed_scale": 0.001, ...}}

(the ``learned`` fields are those of :class:`obu.reckoning.types.LearnedParams`, SI units in the names).

* Reading (:func:`load_state`): a missing file means "no state yet"; a file that is not such JSON, has a value that
  is not a finite number or is outside its physical bound (:data:`LEARNED_BOUNDS`), or belongs to another vehicle
  or profile gives a :class:`StateProblem` -- the daemon logs a warning, counts it and starts from the defaults. It
  never raises for a bad file.
* Keeping what is not ours: a file of another vehicle or profile, of another format or version, or one that cannot
  be read (``StateProblem.replaceable`` False) is never written over: :class:`StateKeeper` leaves it as it is,
  writes nothing for the whole run (no side file: the next start reads the configured path only) and logs a
  warning naming it (counter ``state_file_kept``). Only a damaged file -- not UTF-8, not JSON, not an object, or
  this vehicle's with a value missing, of the wrong type or out of bounds -- is replaced by the next save (so it
  heals). The daemon (:mod:`obu.daemon`) offers nothing before it processed a CAN sample: one that never ran (its
  bus did not open) writes no file.
* Writing (:func:`save_state`): to a temporary file in the same folder, flushed and fsynced, then renamed over the
  old one (``os.replace``), so a crash leaves either the old or the new file, never half of one.
* :class:`StateKeeper` bounds the rate: a change is written at most once per ``min_interval_s`` (times are passed
  in, seconds of a monotonic clock; this module reads no clock), and :meth:`StateKeeper.close` writes the last one.
  Values outside :data:`LEARNED_BOUNDS` (a diverged filter) are not written (``state_save_errors``, logged): the
  file keeps the last good ones.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from obu.reckoning.types import LearnedParams

__all__ = ["FORMAT", "LEARNED_BOUNDS", "VERSION", "LoadedState", "StateKeeper", "StateProblem", "learned_problem",
           "load_state", "save_state"]

logger = logging.getLogger(__name__)

FORMAT = "cvis-obu-state"
VERSION = 1
_LEARNED_FIELDS = tuple(f.name for f in fields(LearnedParams))

LEARNED_BOUNDS: dict[str, tuple[float, float]] = {
    # true speed = scale * wheel speed: LearnedParams' own (0.5, 2) (tyre radius, wheel-speed calibration; the
    # reckoner's prior is +-2 %)
    "speed_scale": (0.5, 2.0),
    # road-wheel angle offset: 0.1 rad is 5.7 deg at the road wheel, ~100 deg at the steering wheel of a 16.9:1 car
    # (the prior is +-0.002 rad); no car driven straight is that far off
    "steering_offset_rad": (-0.1, 0.1),
    # K_us: passenger cars 0.001-0.01 s^2/m, heavy vehicles a few times that (the profiles allow -0.005..0.05); a
    # negative K_us makes L + K_us v^2 vanish at sqrt(L / -K_us): below -0.01 that is under 60 km/h for a car
    "understeer_gradient_s2pm": (-0.01, 0.1),
    # gyro bias: ESC-grade MEMS gyros are specified within a few deg/s (0.05 rad/s); the prior is +-0.02 rad/s
    "yaw_rate_bias_rps": (-0.2, 0.2),
    # 1-sigmas (0: "use the configured prior"): never wider than the value's whole physical range
    "sigma_speed_scale": (0.0, 0.5),
    "sigma_steering_offset_rad": (0.0, 0.1),
    "sigma_understeer_gradient_s2pm": (0.0, 0.1),
    "sigma_yaw_rate_bias_rps": (0.0, 0.2),
}
"""The physical bound (inclusive; ``speed_scale``: exclusive, as :class:`LearnedParams` checks it) of each learned
field (:mod:`obu.reckoning`): a file with a value outside is ``corrupt``, and such values are never saved."""


@dataclass(frozen=True, slots=True)
class StateProblem:
    """Why a state file was not used: ``code`` (``corrupt``, ``other_vehicle``, ``unreadable``), a message naming
    the file and the field, and whether the file may be ``replaceable`` by this vehicle's next save (True only for
    this vehicle's own damaged file: module docstring)."""

    code: str
    message: str
    replaceable: bool = False


@dataclass(frozen=True, slots=True)
class LoadedState:
    """What :func:`load_state` found: ``params`` (None when the file is missing or unusable), ``problem``
    (None when the file is fine or missing), ``saved_at_ns`` from the file."""

    params: LearnedParams | None
    problem: StateProblem | None = None
    saved_at_ns: int | None = None


def _corrupt(path: Path, what: str, *, replaceable: bool = True) -> LoadedState:
    return LoadedState(None, StateProblem("corrupt", f"{path}: {what}", replaceable))


def _short(value: Any) -> str:
    """``repr`` of a value from a file, at most 60 characters (a 400-digit number stays readable)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**40:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _bound_problem(name: str, value: float) -> str | None:
    lo, hi = LEARNED_BOUNDS[name]
    inside = lo < value < hi if name == "speed_scale" else lo <= value <= hi
    if inside:
        return None
    interval = f"({lo:g}, {hi:g})" if name == "speed_scale" else f"[{lo:g}, {hi:g}]"
    return f"learned.{name}: {value!r} is outside its physical bound {interval}"


def learned_problem(params: LearnedParams) -> str | None:
    """Why ``params`` are not plausible (the first field outside :data:`LEARNED_BOUNDS`), or None."""
    for name in _LEARNED_FIELDS:
        problem = _bound_problem(name, getattr(params, name))
        if problem is not None:
            return problem
    return None


def _parse_learned(path: Path, raw: Any) -> LearnedParams | LoadedState:
    if not isinstance(raw, dict):
        return _corrupt(path, f"learned: expected an object, got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(_LEARNED_FIELDS))
    if unknown:
        return _corrupt(path, f"learned: unknown field(s) {unknown}")
    values: dict[str, float] = {}
    for name in _LEARNED_FIELDS:
        if name not in raw:
            return _corrupt(path, f"learned.{name}: missing")
        value = raw[name]
        try:  # a 400-digit integer does not fit a float: OverflowError, not an exception out of here
            number = float(value) if not isinstance(value, bool) and isinstance(value, int | float) else None
        except (OverflowError, TypeError, ValueError):
            number = None
        if number is None or not math.isfinite(number):
            return _corrupt(path, f"learned.{name}: expected a finite number, got {_short(value)}")
        problem = _bound_problem(name, number)
        if problem is not None:
            return _corrupt(path, problem)
        values[name] = number
    try:
        return LearnedParams(**values)
    except (ValueError, OverflowError, TypeError) as exc:
        return _corrupt(path, f"learned: {exc}")


def load_state(path: str | Path, *, vehicle_id: str, profile: str) -> LoadedState:
    """Read a state file written by :func:`save_state` for ``vehicle_id`` driving with ``profile`` (module rules)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return LoadedState(None)
    except OSError as exc:
        return LoadedState(None, StateProblem("unreadable", f"{path}: cannot read: {exc.strerror or exc}"))
    except UnicodeDecodeError as exc:
        return _corrupt(path, f"not UTF-8 at byte {exc.start}")
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, and a number of more than 4300 digits
        return _corrupt(path, f"not JSON: {exc}")
    if not isinstance(data, dict):
        return _corrupt(path, f"expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT:  # not a state file at all: someone else's, kept
        return _corrupt(path, f"format: expected {FORMAT!r}, got {_short(data.get('format'))}", replaceable=False)
    if data.get("version") != VERSION:  # another version's (a newer OBU's?): kept
        return _corrupt(path, f"version: expected {VERSION}, got {_short(data.get('version'))}", replaceable=False)
    for key, want in (("vehicle_id", vehicle_id), ("profile", profile)):
        if data.get(key) != want:
            return LoadedState(None, StateProblem(
                "other_vehicle", f"{path}: {key}: the file is for {_short(data.get(key))}, this OBU is {want!r}"))
    saved = data.get("saved_at_ns")
    if saved is not None and (isinstance(saved, bool) or not isinstance(saved, int) or saved < 0):
        return _corrupt(path, f"saved_at_ns: expected a non-negative integer, got {_short(saved)}")
    learned = _parse_learned(path, data.get("learned"))
    if isinstance(learned, LoadedState):
        return learned
    return LoadedState(learned, None, saved)


def save_state(path: str | Path, params: LearnedParams, *, vehicle_id: str, profile: str, saved_at_ns: int) -> None:
    """Write the state file atomically (temporary file, fsync, rename). Raises ``OSError`` when it cannot."""
    path = Path(path)
    doc = {"format": FORMAT, "version": VERSION, "vehicle_id": vehicle_id, "profile": profile,
           "saved_at_ns": saved_at_ns, "learned": asdict(params)}
    data = (json.dumps(doc, indent=1) + "\n").encode("utf-8")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename durable where the platform allows it
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


class StateKeeper:
    """Loads the state at start and writes changes at a bounded rate (module docstring).

    Counters: ``state_loaded`` (1 when a file was used), ``state_file_corrupt``, ``state_file_other_vehicle``,
    ``state_file_unreadable``, ``state_file_kept`` (1 when the file is not this vehicle's to replace -- another
    vehicle's or profile's, another format or version, unreadable -- and nothing is written this run),
    ``state_saves``, ``state_save_errors`` (a write that failed, or values outside :data:`LEARNED_BOUNDS`).
    """

    def __init__(self, path: str | Path, *, vehicle_id: str, profile: str, min_interval_s: float = 10.0) -> None:
        if not min_interval_s >= 0.0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        self.path = Path(path)
        self.vehicle_id = vehicle_id
        self.profile = profile
        self.min_interval_s = min_interval_s
        self.counters: dict[str, int] = dict.fromkeys(
            ("state_loaded", "state_file_corrupt", "state_file_other_vehicle", "state_file_unreadable",
             "state_file_kept", "state_saves", "state_save_errors"), 0)
        self._saved: LearnedParams | None = None
        self._last_write_s: float | None = None
        self._kept: StateProblem | None = None
        self._kept_logged = False

    @property
    def kept(self) -> StateProblem | None:
        """Why the file is left as it is and nothing is written (None: saves go ahead)."""
        return self._kept

    def load(self) -> LearnedParams | None:
        """The persisted parameters, or None (missing or unusable file: a warning is logged and counted; a file that
        is not this vehicle's to replace is kept, and this keeper then writes nothing)."""
        found = load_state(self.path, vehicle_id=self.vehicle_id, profile=self.profile)
        if found.problem is not None:
            self.counters[f"state_file_{found.problem.code}"] += 1
            logger.warning("state file not used, starting from the defaults: %s", found.problem.message)
            if not found.problem.replaceable:
                self._kept = found.problem
                self.counters["state_file_kept"] = 1
                logger.warning("state file %s is kept as it is: the learned parameters of this run are not saved",
                               self.path)
            return None
        if found.params is not None:
            self.counters["state_loaded"] = 1
            self._saved = found.params
            logger.info("learned parameters loaded from %s: %s", self.path, found.params)
        return found.params

    def offer(self, params: LearnedParams, now_s: float, t_ns: int) -> bool:
        """Write ``params`` if they differ from the file and the last write is ``min_interval_s`` old (``now_s``:
        a monotonic clock, seconds; ``t_ns``: the time recorded in the file). Returns True if written."""
        if params == self._saved:
            return False
        if self._last_write_s is not None and now_s - self._last_write_s < self.min_interval_s:
            return False
        return self._write(params, now_s, t_ns)

    def close(self, params: LearnedParams, now_s: float, t_ns: int) -> bool:
        """Write ``params`` now if they differ from the file (at exit). Returns True if written."""
        if params == self._saved:
            return False
        return self._write(params, now_s, t_ns)

    def _write(self, params: LearnedParams, now_s: float, t_ns: int) -> bool:
        self._last_write_s = now_s
        if self._kept is not None:
            if not self._kept_logged:
                self._kept_logged = True
                logger.warning("learned parameters not saved: the state file %s is not this vehicle's to replace "
                               "(%s)", self.path, self._kept.message)
            return False
        implausible = learned_problem(params)
        if implausible is not None:
            self.counters["state_save_errors"] += 1
            logger.error("learned parameters not saved to %s (the file keeps the last good ones): %s", self.path,
                         implausible)
            return False
        try:
            save_state(self.path, params, vehicle_id=self.vehicle_id, profile=self.profile, saved_at_ns=t_ns)
        except OSError as exc:
            self.counters["state_save_errors"] += 1
            logger.error("cannot write the state file %s: %s", self.path, exc)
            return False
        self._saved = params
        self.counters["state_saves"] += 1
        return True
