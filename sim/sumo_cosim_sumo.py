"""The SUMO side of the co-simulation (:mod:`sim.sumo_cosim`): finding SUMO, reading a ``.sumocfg``, collecting its
induction loops, running SUMO headless with FCD and instant-loop output, building the shipped example.

This is an I/O edge (files, subprocesses); the trajectory maths is :mod:`sim.sumo_cosim_motion` (pure).

* Binaries: ``sumo`` / ``netconvert`` from the ``eclipse-sumo`` wheel (``sumo.SUMO_HOME/bin``), else next to the
  Python interpreter, else on ``PATH`` (:func:`sumo_binary`); missing -> :class:`SumoCosimError` saying what to
  install.
* Config: the options cvis needs are read from the ``.sumocfg`` (every element with a ``value`` attribute, keyed by
  its tag: ``net-file``, ``additional-files``, ``begin``, ``end``, ``lanechange.duration``, ``lateral-resolution``);
  paths relative to the config file, as SUMO resolves them.
* Loops: every ``inductionLoop`` / ``e1Detector`` / ``instantInductionLoop`` of the config's additional files
  becomes a loop of the road database (:mod:`road_db.formats.sumo_detectors`). For each one an
  ``instantInductionLoop`` at the same lane and ``pos`` (id ``cvis_<id>``) is added to the run (:data:`INSTANT_PREFIX`),
  writing to our own file: its ``enter`` events are the exact times the front bumper passed the loop's upstream
  edge (the database loop's ``s_m``), its ``leave`` events the rear bumper passing it. The config's own detectors and
  outputs stay as they are.
* Run: ``sumo -c CFG`` with, on the command line (which overrides the config): our FCD output (``id x y angle speed
  pos lane``, 6 decimals), the additional files (the config's plus ours: the option replaces the list), the step
  length (``step_s``, default 0.1 s: trajectories need it fine), ``--seed``, ``--end`` when a duration is given, and
  ``--lanechange.duration`` (default 3 s) unless the config sets it or uses the sublane model: SUMO's default lane
  change is instantaneous, a 3.2 m sideways jump no car can drive. Bounded by ``timeout_s``; a non-zero exit raises
  :class:`SumoCosimError` quoting SUMO's errors.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from road_db.errors import RoadDbError
from road_db.formats.sumo_detectors import DETECTOR_TAGS
from road_db.formats.sumo_xml import read_xml_bytes

__all__ = [
    "EXAMPLE_DIR",
    "INSTANT_PREFIX",
    "SumoConfig",
    "SumoCosimError",
    "SumoOutputs",
    "build_example",
    "collect_detectors",
    "read_config",
    "run_sumo",
    "sumo_binary",
    "write_instant_loops",
]

INSTANT_PREFIX = "cvis_"
"""ID prefix of the instantInductionLoops added to the run (``cvis_<SUMO detector id>``)."""
EXAMPLE_DIR = Path(__file__).resolve().parent / "data" / "sumo_example"
"""The shipped example: plain XML nodes and edges, routes, loops and a ``corridor.sumocfg`` (net built on demand)."""
_EXAMPLE_FILES = ("corridor.nod.xml", "corridor.edg.xml", "corridor.netccfg", "corridor.rou.xml",
                  "corridor.det.add.xml", "corridor.sumocfg")


class SumoCosimError(ValueError):
    """SUMO is missing, the config is unusable, or SUMO failed: the message says which file and why. A
    ``ValueError``, so the CLI prints it as ``error: ...``."""


def sumo_binary(name: str = "sumo") -> Path:
    """The path of a SUMO tool (``sumo``, ``netconvert``, ``netgenerate``); :class:`SumoCosimError` if not found."""
    candidates: list[Path] = []
    try:
        import sumo as sumo_pkg

        candidates.append(Path(sumo_pkg.SUMO_HOME) / "bin" / name)
    except ImportError:
        pass
    candidates.append(Path(sys.executable).parent / name)
    found = shutil.which(name)
    if found:
        candidates.append(Path(found))
    for c in candidates:
        if c.is_file() and os.access(c, os.X_OK):
            return c
    raise SumoCosimError(f"SUMO's {name!r} is not installed: install the eclipse-sumo extra "
                         "(pip install 'cvis[sumo]', or pip install eclipse-sumo)")


def _sumo_env() -> dict[str, str]:
    env = dict(os.environ)
    try:
        import sumo as sumo_pkg

        env.setdefault("SUMO_HOME", str(sumo_pkg.SUMO_HOME))
    except ImportError:
        pass
    return env


@dataclass(frozen=True)
class SumoConfig:
    """What cvis reads from a ``.sumocfg`` (paths absolute; times SUMO seconds)."""

    path: Path
    net_file: Path
    additional_files: tuple[Path, ...]
    begin_s: float
    end_s: float | None
    options: dict[str, str] = field(default_factory=dict)
    """Every option of the file by name (raw values)."""


def _time_s(path: Path, name: str, value: str) -> float:
    try:
        if ":" in value:  # SUMO also accepts [[[D:]H:]M:]S
            parts = [float(p) for p in value.split(":")]
            total = 0.0
            for p, unit in zip(reversed(parts), (1.0, 60.0, 3600.0, 86400.0), strict=False):
                total += p * unit
            return total
        return float(value)
    except ValueError:
        raise SumoCosimError(f"{path}: option {name} = {value!r} is not a time") from None


def _paths(base: Path, value: str) -> tuple[Path, ...]:
    return tuple((base / p).resolve() for p in re.split(r"[,\s]+", value.strip()) if p)


def read_config(path: str | Path) -> SumoConfig:
    """Read the options cvis needs from a SUMO configuration file (module docstring)."""
    cfg = Path(path).resolve()
    if not cfg.is_file():
        raise SumoCosimError(f"{path}: no such SUMO configuration file")
    try:
        root = ET.fromstring(read_xml_bytes(cfg))
    except RoadDbError as exc:
        raise SumoCosimError(str(exc)) from None
    except ET.ParseError as exc:
        raise SumoCosimError(f"{cfg}: not well-formed XML: {exc}") from None
    if root.tag not in ("configuration", "sumoConfiguration"):
        raise SumoCosimError(f"{cfg}: not a SUMO configuration (root element <{root.tag}>, expected <configuration>)")
    options: dict[str, str] = {}
    for elem in root.iter():
        value = elem.get("value")
        if value is not None and elem is not root:
            options.setdefault(elem.tag, value)
    base = cfg.parent
    if "net-file" not in options:
        raise SumoCosimError(f"{cfg}: no net-file: cvis imports the road database from the config's network")
    nets = _paths(base, options["net-file"])
    if len(nets) != 1:
        raise SumoCosimError(f"{cfg}: net-file must name one network, got {options['net-file']!r}")
    if not nets[0].is_file():
        raise SumoCosimError(f"{cfg}: net-file {nets[0]} does not exist")
    additional = _paths(base, options.get("additional-files", ""))
    for a in additional:
        if not a.is_file():
            raise SumoCosimError(f"{cfg}: additional file {a} does not exist")
    begin = _time_s(cfg, "begin", options["begin"]) if "begin" in options else 0.0
    end = _time_s(cfg, "end", options["end"]) if "end" in options else None
    return SumoConfig(cfg, nets[0], additional, begin, end, options)


def collect_detectors(config: SumoConfig, out_path: Path) -> tuple[Path | None, list[ET.Element]]:
    """The induction loops of the config's additional files: the file to import them from (the one file holding
    them, else ``out_path`` written with all of them; None when there is none) and the elements."""
    found: list[tuple[Path, list[ET.Element]]] = []
    for add in config.additional_files:
        try:
            root = ET.fromstring(read_xml_bytes(add))
        except RoadDbError as exc:
            raise SumoCosimError(str(exc)) from None
        except ET.ParseError as exc:
            raise SumoCosimError(f"{add}: not well-formed XML: {exc}") from None
        elems = [e for e in root.iter() if e.tag in DETECTOR_TAGS]
        if elems:
            found.append((add, elems))
    if not found:
        return None, []
    elements = [e for _, es in found for e in es]
    if len(found) == 1:
        return found[0][0], elements
    merged = ET.Element("additional")
    for e in elements:
        merged.append(ET.Element(e.tag, dict(e.attrib)))
    ET.ElementTree(merged).write(out_path, encoding="utf-8", xml_declaration=True)
    return out_path, elements


def write_instant_loops(detectors: list[ET.Element], path: Path, output_path: Path) -> list[str]:
    """An additional file with one ``instantInductionLoop`` per detector (``cvis_<id>``, same lane, pos and
    friendlyPos) writing to ``output_path`` (written absolute: SUMO would take a relative one relative to the
    additional file); returns the new IDs."""
    output_path = output_path.resolve()
    root = ET.Element("additional")
    ids = []
    for det in detectors:
        sid = det.get("id", "")
        attrs = {"id": f"{INSTANT_PREFIX}{sid}", "lane": det.get("lane", ""), "pos": det.get("pos", "0"),
                 "file": str(output_path)}
        if det.get("friendlyPos") is not None:
            attrs["friendlyPos"] = str(det.get("friendlyPos"))
        ET.SubElement(root, "instantInductionLoop", attrs)
        ids.append(attrs["id"])
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return ids


@dataclass(frozen=True)
class SumoOutputs:
    """What a SUMO run wrote: FCD trace, instant-loop events, SUMO's log; the command and its wall time."""

    fcd: Path
    instant: Path
    log: Path
    command: tuple[str, ...]
    wall_s: float


def run_sumo(config: SumoConfig, work_dir: Path, instant_add: Path, instant_out: Path, *, step_s: float,
             seed: int, end_s: float | None, lane_change_s: float | None, timeout_s: float) -> SumoOutputs:
    """Run SUMO headless on ``config`` (module docstring); outputs under ``work_dir``. SUMO runs in the config's
    directory, so relative paths given here are first resolved against the current working directory."""
    sumo = sumo_binary("sumo")
    work_dir, instant_add, instant_out = work_dir.resolve(), instant_add.resolve(), instant_out.resolve()
    work_dir.mkdir(parents=True, exist_ok=True)
    fcd = work_dir / "fcd.xml"
    log = work_dir / "sumo.log"
    additional = [*config.additional_files, instant_add]
    cmd = [str(sumo), "-c", str(config.path), "--fcd-output", str(fcd),
           "--fcd-output.attributes", "id,x,y,angle,speed,pos,lane", "--precision", "6",
           "--additional-files", ",".join(str(p) for p in additional), "--step-length", f"{step_s:g}",
           "--seed", str(seed), "--no-step-log", "true", "--duration-log.disable", "true"]
    if end_s is not None:
        cmd += ["--end", f"{end_s:.3f}"]
    opts = config.options
    if lane_change_s is not None and "lanechange.duration" not in opts and "lateral-resolution" not in opts:
        cmd += ["--lanechange.duration", f"{lane_change_s:g}"]
    t0 = time.monotonic()
    try:
        with log.open("wb") as fh:
            proc = subprocess.run(cmd, cwd=config.path.parent, stdout=fh, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, env=_sumo_env(), timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        raise SumoCosimError(f"SUMO did not finish {config.path} within {timeout_s:g} s (log {log})") from None
    except OSError as exc:
        raise SumoCosimError(f"cannot run {sumo}: {exc.strerror or exc}") from None
    wall_s = time.monotonic() - t0
    if proc.returncode != 0:
        text = log.read_text(encoding="utf-8", errors="replace").splitlines()
        errors = [ln for ln in text if ln.startswith("Error")] or text[-8:]
        raise SumoCosimError(f"SUMO failed on {config.path} (exit {proc.returncode}):\n" + "\n".join(errors[:12]))
    if not fcd.is_file():
        raise SumoCosimError(f"SUMO wrote no FCD output for {config.path} (log {log})")
    return SumoOutputs(fcd, instant_out, log, tuple(cmd), wall_s)


def build_example(dest: str | Path, timeout_s: float = 60.0) -> Path:
    """Copy the shipped example (:data:`EXAMPLE_DIR`) into ``dest`` and build its network with ``netconvert``;
    returns the path of ``corridor.sumocfg`` there."""
    out = Path(dest)
    out.mkdir(parents=True, exist_ok=True)
    for name in _EXAMPLE_FILES:
        shutil.copyfile(EXAMPLE_DIR / name, out / name)
    netconvert = sumo_binary("netconvert")
    try:
        proc = subprocess.run([str(netconvert), "-c", "corridor.netccfg"], cwd=out, capture_output=True, text=True,
                              env=_sumo_env(), timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        raise SumoCosimError(f"netconvert did not finish within {timeout_s:g} s") from None
    if proc.returncode != 0 or not (out / "corridor.net.xml").is_file():
        raise SumoCosimError(f"netconvert failed on the example (exit {proc.returncode}): {proc.stderr.strip()}")
    return out / "corridor.sumocfg"
