"""PNG plots of ``cvis loadtest`` (matplotlib, Agg), data-driven from the report (:func:`cvis.loadtest_report.
build_report`): tables of panels, each a title, a unit and the JSON paths of its series.

A JSON path is dotted keys into a report: ``"realtime.real_time_factor"``; a ``*`` step takes the max over every
child, ``+`` their sum (``"processes.*.rss_max_mb"``: the peak RSS of the biggest process); ``"a/b"`` is 100 a / b
(a percentage). A key missing (older reports, failed sizes) leaves its series out: never an error.

One run: ``accuracy_vs_distance.png``, ``calibration_latency.png`` (the latencies' percentiles; the distribution of
actuation -> OBU, one per delivery to an OBU, and of actuation -> collector, one per calibration, against the
10 ms goal), ``processes.png`` (CPU and peak RSS per process), ``summary.png`` (:data:`SUMMARY_PANELS`).
A sweep: ``sweep.png`` (:data:`SWEEP_PANELS`, the cost of N) and ``sweep_more.png`` (:data:`SWEEP_MORE_PANELS`,
what it does to the results) against N.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    from cvis.loadtest import LoadTestResult

__all__ = ["LATENCIES", "SUMMARY_PANELS", "SWEEP_MORE_PANELS", "SWEEP_PANELS", "SWEEP_ROW_KEYS", "Panel", "json_value",
           "write_plots", "write_report_plots", "write_sweep_plots"]


class Panel(NamedTuple):
    title: str
    unit: str
    series: tuple[tuple[str, str], ...]
    """(label, JSON path) of each value."""
    ref: str | None = None
    """The JSON path of a threshold (a real-time criterion), drawn dashed."""
    log: bool = False


def _pcts(path: str, keys: tuple[str, ...] = ("p50", "p95", "p99", "max")) -> tuple[tuple[str, str], ...]:
    return tuple((k, f"{path}.{k}") for k in keys)


_RT = "realtime"
_CAL = (("actuations", "calibration.actuations"), ("sent", "calibration.sent"),
        ("received (collector)", "calibration.received"), ("received (OBUs)", "calibration.obu_received"),
        ("applied", "calibration.applied"), ("lost", "calibration.lost"))
_ASSOC = (("crossings", "association.crossings"), ("correct", "association.correct"),
          ("missed", "association.missed"), ("wrong", "association.wrong"), ("ambiguous", "association.ambiguous"))
_LOSS = (("positions", "loss.positions.loss_pct"),
         ("calibrations", "loss.calibrations.lost/loss.calibrations.expected"))
_RTF = Panel("real-time factor", "sim s / wall s", (("real-time factor", f"{_RT}.real_time_factor"),),
             f"{_RT}.criteria.real_time_factor_min")
_LATE = Panel("late CAN frames", "%", (("late frames", f"{_RT}.can_late_pct"),), f"{_RT}.criteria.late_frames_max_pct")

SUMMARY_PANELS = (
    Panel("calibration messages", "messages", _CAL), Panel("association per crossing", "crossings", _ASSOC),
    Panel("message loss per stream", "% lost", _LOSS), _RTF,
    Panel("report -> collector lag p99", "ms", (("p99", f"{_RT}.report_lag_p99_ms"),),
          f"{_RT}.criteria.report_lag_p99_max_ms"), _LATE,
)
"""``summary.png``, one run: bars."""

SWEEP_PANELS = (
    _RTF, _LATE, Panel("CAN frame max late", "ms", (("max late", f"{_RT}.can_late_max_ms"),)),
    Panel("position report -> collector", "ms", (*_pcts("latency_ms.report_to_collector"),
                                                  ("p99 judged (after a late start)", f"{_RT}.report_lag_p99_ms")),
          f"{_RT}.criteria.report_lag_p99_max_ms", log=True),
    Panel("actuation -> OBU", "ms", _pcts("latency_ms.actuation_to_obu"), log=True),
    Panel("actuation -> collector", "ms", _pcts("latency_ms.actuation_to_collector"), log=True),
    Panel("CPU, all processes", "cores", (("cores used", f"{_RT}.cpu_cores_used"),)),
    Panel("CPU per hosted OBU", "ms per sim s", (("workers' CPU", f"{_RT}.obu_cpu_ms_per_sim_s"),)),
    Panel("peak memory (RSS)", "MB", (("max over processes", "processes.*.rss_max_mb"),
                                      ("sum over processes", "processes.+.rss_max_mb"))),
)
"""``sweep.png``: what N costs, against N."""

SWEEP_MORE_PANELS = (
    Panel("calibration messages", "messages", _CAL), Panel("association per crossing", "crossings", _ASSOC),
    Panel("message loss per stream", "% lost", _LOSS),
    Panel("position error along", "m", (("p50", "accuracy.all.along.p50_m"), ("p95", "accuracy.all.along.p95_m"))),
    Panel("position error across", "m", (("p50", "accuracy.all.across.p50_m"), ("p95", "accuracy.all.across.p95_m"))),
    Panel("lane correct", "%", (("all reports", "accuracy.all.lane_correct_pct"),
                                ("tracking", "accuracy.tracking.lane_correct_pct"))),
)
"""``sweep_more.png``: what N does to the results, against N."""

LATENCIES = (("actuation -> OBU", "latency_ms.actuation_to_obu"),
             ("actuation -> collector", "latency_ms.actuation_to_collector"),
             ("position report -> collector", "latency_ms.report_to_collector"),
             ("actuation -> RSU put", "latency_ms.actuation_to_rsu_put"),
             ("RSU put -> collector", "latency_ms.rsu_put_to_collector"))
"""The latencies of ``calibration_latency.png``: (label, JSON path of their n / p50 / p95 / p99 / max)."""

SWEEP_ROW_KEYS = {"realtime.real_time_factor": "real_time_factor", "realtime.can_late_pct": "can_late_pct",
             "realtime.can_late_max_ms": "can_late_max_ms", "realtime.cpu_cores_used": "cpu_cores_used",
             "realtime.obu_cpu_ms_per_sim_s": "obu_cpu_ms_per_sim_s",
             "realtime.report_lag_p99_ms": "report_lag_p99_ms",
             "latency_ms.actuation_to_obu.p99": "obu_calibration_latency_p99_ms",
             "latency_ms.actuation_to_collector.p99": "calibration_latency_p99_ms",
             "calibration.actuations": "actuations", "calibration.lost": "lost", "association.wrong": "wrong",
             "association.ambiguous": "ambiguous", "accuracy.tracking.lane_correct_pct": "lane_correct_pct"}
"""A sweep row's keys (:func:`cvis.loadtest_sweep.sweep_row`) for the paths they carry: a size without its report."""


def _number(v: Any) -> float | None:
    ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    return float(v) if ok else None


def json_value(report: Mapping[str, Any], path: str) -> float | None:
    """The number at ``path`` (module docstring) in ``report``, or None."""
    if "/" in path:
        num, den = (json_value(report, p) for p in path.split("/", 1))
        return 100.0 * num / den if num is not None and den else None
    keys, cur = path.split("."), [report]
    for key in keys:
        if key in ("*", "+"):
            cur = [v for c in cur if isinstance(c, Mapping) for v in c.values()]
        else:
            cur = [c[key] for c in cur if isinstance(c, Mapping) and key in c]
    values = [x for x in map(_number, cur) if x is not None]
    if not values:
        return None
    return sum(values) if "+" in keys else max(values)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _grid(plt: Any, n: int, cols: int, size: tuple[float, float]) -> tuple[Any, list[Any]]:
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(size[0] * cols, size[1] * rows), squeeze=False)
    flat = list(axes.flat)
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _log_y(ax: Any) -> None:
    from matplotlib.ticker import LogFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(LogFormatter())
    ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False, minor_thresholds=(2, 0.5)))


def _no_data(ax: Any) -> None:
    ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes, color="grey")


def plot_latency_distribution(ax: Any, obu_ms: Sequence[float], collector_ms: Sequence[float]) -> None:
    """The share of deliveries at least as late as each latency (log-log: the tail is what the goal is about), with the
    goal's 10 ms and the 1 % a p99 allows."""
    drawn = False
    for values, label, colour in ((obu_ms, "actuation -> OBU (per delivery)", "C3"),
                                  (collector_ms, "actuation -> collector (per calibration)", "C0")):
        xs = sorted(max(float(v), 1e-3) for v in values)
        if not xs:
            continue
        later = [1.0 - k / len(xs) for k in range(len(xs))]  # the share at or after each, so the largest is 1/n
        # "pre": between two samples the share at least so late is the later sample's
        ax.step(xs, later, where="pre", color=colour, label=f"{label}, n={len(xs)}")
        drawn = True
    if not drawn:
        _no_data(ax)
        return
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.axvline(CALIBRATION_LATENCY_GOAL_MS, color="black", linestyle="--",
               label=f"goal: p99 <= {CALIBRATION_LATENCY_GOAL_MS:g} ms")
    ax.axhline(0.01, color="grey", linestyle=":", label="1 % (p99)")
    ax.set_xlabel("latency (ms)")
    ax.set_ylabel("share of deliveries at least this late")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def _bar_panel(ax: Any, report: Mapping[str, Any], panel: Panel) -> bool:
    pts = [(label, v) for label, path in panel.series if (v := json_value(report, path)) is not None]
    ax.set_title(panel.title, fontsize=10)
    ax.set_ylabel(panel.unit)
    if not pts:
        _no_data(ax)
        return False
    bars = ax.bar([p[0] for p in pts], [p[1] for p in pts], color="C0")
    ax.bar_label(bars, fmt="%.3g", fontsize=8)
    ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    ref = json_value(report, panel.ref) if panel.ref else None
    if ref is not None:
        ax.axhline(ref, color="C3", linestyle="--", label=f"criterion {ref:g}")
        ax.legend(fontsize=8)
    return True


def write_plots(result: LoadTestResult, out_dir: Path) -> list[Path]:
    """The PNGs of one run (:func:`write_report_plots`)."""
    return write_report_plots(result.report, out_dir, result.calibration_latencies_ms,
                              result.obu_calibration_latencies_ms)


CALIBRATION_LATENCY_GOAL_MS = 10.0
"""The issue's goal for the calibration latency's p99, drawn on ``calibration_latency.png``."""


def write_report_plots(report: Mapping[str, Any], out_dir: Path, calibration_latencies_ms: Sequence[float] = (),
                       obu_calibration_latencies_ms: Sequence[float] = ()) -> list[Path]:
    """The PNGs of one run's report (module docstring; one without any data is not written).
    ``calibration_latencies_ms``: actuation -> collector of every calibration; ``obu_calibration_latencies_ms``:
    actuation -> arrival in the OBU's process of every delivery to an OBU (the report has only their percentiles)."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    rows = [r for r in report.get("by_distance") or () if isinstance(r, Mapping) and r.get("n")]
    if rows:
        mids = [(r["from_m"] + (r["to_m"] if r.get("to_m") is not None else r["from_m"] + 100.0)) / 2 for r in rows]
        fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
        for ax, (name, unit) in zip(axes, (("lane_correct_pct", "lane correct %"), ("along", "along error (m)"),
                                           ("across", "across error (m)")), strict=True):
            stats = ((None, "o-"),) if name == "lane_correct_pct" else (("p50_m", "o-"), ("p95_m", "s-"),
                                                                        ("max_m", "^:"))
            for key, style in stats:
                path = name if key is None else f"{name}.{key}"
                pts = [(x, v) for x, r in zip(mids, rows, strict=True) if (v := json_value(r, path)) is not None]
                ax.plot([p[0] for p in pts], [p[1] for p in pts], style, label=key and key[:-2])
            ax.set_ylabel(unit)
            ax.grid(True, alpha=0.3)
            if name != "lane_correct_pct":
                ax.legend(fontsize=8)
        axes[-1].set_xlabel("distance since calibration (m)")
        paths.append(_save(plt, fig, out_dir / "accuracy_vs_distance.png"))
    lats = [(label, path) for label, path in LATENCIES if json_value(report, f"{path}.n")]
    if lats or calibration_latencies_ms or obu_calibration_latencies_ms:
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 8))
        keys, width = ("p50", "p95", "p99", "max"), 0.8 / 4
        for k, key in enumerate(keys):
            ys = [json_value(report, f"{path}.{key}") for _, path in lats]
            ax1.bar([i + (k - 1.5) * width for i in range(len(lats))], [y or 0.0 for y in ys], width, label=key)
        ax1.set_xticks(range(len(lats)), [f"{label}\n(n={json_value(report, f'{p}.n'):.0f})" for label, p in lats],
                      fontsize=8)
        _log_y(ax1)
        ax1.set_ylabel("latency (ms)")
        ax1.set_title("latencies: percentiles")
        ax1.legend(fontsize=8)
        if not lats:
            _no_data(ax1)
        plot_latency_distribution(ax2, obu_calibration_latencies_ms, calibration_latencies_ms)
        paths.append(_save(plt, fig, out_dir / "calibration_latency.png"))
    procs = {str(n): p for n, p in (report.get("processes") or {}).items() if isinstance(p, Mapping)}
    if procs:
        names = sorted(procs)
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, max(3.5, 1.5 + 0.3 * len(names))), sharey=True)
        for k, (key, label) in enumerate((("cpu_pct", "whole life"), ("run_cpu_pct", "simulated run"))):
            ax1.barh([i + (k - 0.5) * 0.4 for i in range(len(names))],
                     [json_value(procs[n], key) or 0.0 for n in names], 0.4, label=label)
        ax1.set_yticks(range(len(names)), names, fontsize=8)
        ax1.set_xlabel("CPU (% of one core)")
        ax1.legend(fontsize=8)
        ax2.barh(range(len(names)), [json_value(procs[n], "rss_max_mb") or 0.0 for n in names], color="C2")
        ax2.set_xlabel("peak RSS (MB)")
        fig.suptitle("processes")
        paths.append(_save(plt, fig, out_dir / "processes.png"))
    fig, axes = _grid(plt, len(SUMMARY_PANELS), 3, (4.5, 3.8))
    drawn = [_bar_panel(ax, report, panel) for ax, panel in zip(axes, SUMMARY_PANELS, strict=True)]
    if any(drawn):
        held = report.get(_RT, {}).get("holds_real_time") if isinstance(report.get(_RT), Mapping) else None
        fig.suptitle("cvis loadtest" + ("" if held is None else f" (held real time: {'yes' if held else 'no'})"))
        paths.append(_save(plt, fig, out_dir / "summary.png"))
    else:
        plt.close(fig)
    return paths


def write_sweep_plots(rows: Sequence[Mapping[str, Any]] | Mapping[str, Any], out_dir: Path,
                      reports: Mapping[str, Mapping[str, Any]] | None = None) -> list[Path]:
    """``sweep.png`` and ``sweep_more.png``: every panel of :data:`SWEEP_PANELS` and :data:`SWEEP_MORE_PANELS`
    against N (the OBUs run); real-time runs filled, the others hollow. ``rows``: the sweep's rows, or the whole
    sweep (:func:`cvis.loadtest_sweep.run_sweep`: rows and ``reports``); ``reports``: the full report of each size
    by ``str(vehicles)``. A size without its report plots what its row carries (:data:`SWEEP_ROW_KEYS`)."""
    if isinstance(rows, Mapping):
        reports = reports if reports is not None else rows.get("reports")
        rows = rows.get("rows") or []
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    done = [r for r in rows if isinstance(r, Mapping) and _number(r.get("obus")) is not None]
    full = [(r, (reports or {}).get(str(r.get("vehicles")))) for r in done]

    def value(row: Mapping[str, Any], rep: Mapping[str, Any] | None, path: str) -> float | None:
        v = json_value(rep, path) if isinstance(rep, Mapping) else None
        return v if v is not None or path not in SWEEP_ROW_KEYS else _number(row.get(SWEEP_ROW_KEYS[path]))

    paths = []
    for name, panels in (("sweep.png", SWEEP_PANELS), ("sweep_more.png", SWEEP_MORE_PANELS)):
        fig, axes = _grid(plt, len(panels), 3, (4.5, 3.5))
        for ax, panel in zip(axes, panels, strict=True):
            for label, path in panel.series:
                pts = [(float(r["obus"]), v, bool(r.get("holds_real_time"))) for r, rep in full
                       if (v := value(r, rep, path)) is not None]
                if not pts:
                    continue
                line, = ax.plot([p[0] for p in pts], [p[1] for p in pts], "-", label=label)
                for x, y, ok in pts:
                    ax.plot([x], [y], "o", color=line.get_color(), markerfacecolor=line.get_color() if ok else "none")
            refs = [v for _, rep in full if panel.ref and isinstance(rep, Mapping)
                    and (v := json_value(rep, panel.ref)) is not None]
            if not ax.lines:
                _no_data(ax)
            elif refs:
                ax.axhline(refs[0], color="grey", linestyle="--", linewidth=1, label=f"criterion {refs[0]:g}")
            if ax.lines and panel.log and all(y > 0 for ln in ax.lines for y in ln.get_ydata()):
                _log_y(ax)
            ax.set_title(panel.title, fontsize=10)
            ax.set_ylabel(panel.unit)
            ax.set_xlabel("vehicles (OBUs run)")
            ax.grid(True, alpha=0.3)
            if len(ax.get_legend_handles_labels()[0]) > 1:
                ax.legend(fontsize=7)
        fig.suptitle(f"cvis loadtest --sweep: {'cost' if name == 'sweep.png' else 'results'} against N "
                     "(filled: held real time)")
        paths.append(_save(plt, fig, out_dir / name))
    return paths
