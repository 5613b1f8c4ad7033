"""Figures: no JAX, only matplotlib; readable without zooming (issue: heuristics apart, ties
labelled together, the legend off the curves)."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402

from idb_jax import figures  # noqa: E402


def test_heuristics_that_score_alike_share_one_labelled_line():
    lines = figures.heuristic_lines(
        {"least_work_left": -10.0, "earliest_finish": -10.0, "join_shortest_queue": -12.0}
    )
    assert lines == [("least_work_left = earliest_finish", -10.0), ("join_shortest_queue", -12.0)]


def test_learning_curves_draw_each_heuristic_in_its_own_style_with_the_legend_outside(
    tmp_path, monkeypatch
):
    saved = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: saved.append(fig) or path)
    x = np.arange(5.0)
    heuristics = {"a": -1.0, "b": -1.0, "c": -2.0, "d": -3.0}
    figures.learning_curves({"meta": (x, -np.ones((2, 5)))}, heuristics, tmp_path / "c.png", "t")
    (ax,) = saved[0].axes
    drawn = [(line.get_label(), line.get_color(), line.get_linestyle()) for line in ax.lines[1:]]
    assert [d[0] for d in drawn] == ["a = b", "c", "d"]
    assert len({d[1:] for d in drawn}) == 3  # each its own colour and dashes
    legend = ax.get_legend()
    box = legend.get_window_extent(saved[0].canvas.get_renderer())
    axes_box = ax.get_window_extent(saved[0].canvas.get_renderer())
    assert box.x0 >= axes_box.x1  # right of the plot, not over the curves
