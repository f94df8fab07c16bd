"""The `cvis eval paper` plots (cvis.eval_plots): trial 1's trajectory, every trial's errors, field rows too."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cvis.eval_plots import paper_figures, plot_trajectory_figure
from road_db import default_db_path
from road_db.formats.json import load_road_db
from road_db.index import RoadIndex
from sim import paper_trials as pt


@pytest.fixture(scope="module")
def index() -> RoadIndex:
    return RoadIndex.build(load_road_db(default_db_path()))


def test_a_field_row_is_plotted_with_the_errors_of_every_trial(index: RoadIndex, tmp_path: Path) -> None:
    plans = pt.plan_experiments(index, seed=3, trials_scale=0.4, keys=["field1"])
    report = pt.run_experiments(index, plans, trials_scale=0.4, keep_plot_runs=True)
    (row,) = report.rows
    assert len(row.outcomes) == 2 and all(o.runs for o in row.outcomes)
    assert row.outcomes[0].truth is not None and row.outcomes[1].truth is None  # only the plotted trial's truth
    ((name, fig),) = paper_figures(index, report)
    assert name == "field1.png" and "all 2 trials" in fig.title and "trial 1" in fig.title
    for series in fig.methods:
        runs = [o.runs[series.label] for o in row.outcomes]
        per_trial = [int(np.sum(np.isfinite(r.x_m) & np.isfinite(r.since_cal_m))) for r in runs]
        assert min(per_trial) > 0 and len(series.error_a_m) == sum(per_trial) == len(series.distance_since_fix_m)
        # the trajectory is the first trial's alone
        assert len(series.x_m) == int(np.sum(np.isfinite(runs[0].x_m)))
        # the errors are the runs' own: trial 2's follow trial 1's
        second = runs[1].x_m[np.isfinite(runs[1].x_m) & np.isfinite(runs[1].since_cal_m)]
        np.testing.assert_array_equal(series.error_a_m[per_trial[0]:], second)
    assert plot_trajectory_figure(fig, tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
