"""PNG plots of ``cvis loadtest`` (matplotlib, Agg): one run's accuracy and latency, a sweep's figures against N."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cvis.loadtest import LoadTestResult

__all__ = ["SWEEP_PANELS", "write_plots", "write_sweep_plots"]

SWEEP_PANELS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("real-time factor", (("real_time_factor", "sim s / wall s"),)),
    ("lag (ms)", (("report_lag_p99_ms", "report -> collector p99"), ("can_late_max_ms", "CAN frame max late"))),
    ("CPU", (("obu_cpu_ms_per_sim_s", "ms per sim s per OBU"), ("cpu_cores_used", "cores used (all processes)"))),
    ("calibration latency p99 (ms)", (("obu_calibration_latency_p99_ms", "actuation -> OBUs"),
                                      ("calibration_latency_p99_ms", "actuation -> collector"))),
    ("lane correct %", (("lane_correct_pct", "tracking reports"),)),
    ("association", (("missed_pct", "missed %"), ("wrong", "wrongly accepted"), ("lost", "calibrations lost"))),
)
"""The sweep figure's panels: (title, ((row key of :func:`cvis.loadtest_sweep.sweep_row`, label), ...))."""


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_plots(result: LoadTestResult, out_dir: Path) -> list[Path]:
    """PNGs: lane correct % and along/across p95 vs distance since calibration; calibration latency histogram."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [r for r in result.report["by_distance"] if r["n"]]
    mids = [(r["from_m"] + (r["to_m"] if r["to_m"] is not None else r["from_m"] + 100.0)) / 2 for r in rows]
    paths = []
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    ax1.plot(mids, [r["lane_correct_pct"] for r in rows], "o-")
    ax1.set_ylabel("lane correct %")
    ax2.plot(mids, [r["along"]["p95_m"] for r in rows], "o-", label="along p95")
    ax2.plot(mids, [r["across"]["p95_m"] for r in rows], "s-", label="across p95")
    ax2.set_xlabel("distance since calibration (m)")
    ax2.set_ylabel("error (m)")
    ax2.legend()
    fig.tight_layout()
    paths.append(out_dir / "accuracy_vs_distance.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(result.calibration_latencies_ms or [0.0], bins=40)
    ax.set_xlabel("actuation -> collector latency (ms)")
    ax.set_ylabel("calibrations")
    fig.tight_layout()
    paths.append(out_dir / "calibration_latency.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    return paths


def write_sweep_plots(rows: Sequence[Mapping[str, Any]], out_dir: Path) -> list[Path]:
    """One PNG, ``sweep.png``: every figure of :data:`SWEEP_PANELS` against N (the OBUs run); real-time runs are
    drawn filled, the others hollow."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    done = [r for r in rows if r.get("obus")]
    fig, axes = plt.subplots(3, 2, figsize=(11, 10), sharex=True)
    for ax, (title, series) in zip(axes.flat, SWEEP_PANELS, strict=True):
        for key, label in series:
            pts = [(r["obus"], r[key], bool(r.get("holds_real_time"))) for r in done if r.get(key) is not None]
            if not pts:
                continue
            line, = ax.plot([p[0] for p in pts], [p[1] for p in pts], "-", label=label)
            for x, y, ok in pts:
                ax.plot([x], [y], "o", color=line.get_color(), markerfacecolor=line.get_color() if ok else "none")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        if len(series) > 1:
            ax.legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("vehicles (OBUs run)")
    fig.suptitle("cvis loadtest --sweep (filled: held real time)")
    fig.tight_layout()
    path = out_dir / "sweep.png"
    fig.savefig(path)
    plt.close(fig)
    return [path]
