"""Figures: no JAX, only matplotlib; readable without zooming (issue: heuristics apart, ties
labelled together, the legend off the curves)."""

import json
import re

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


def captured(monkeypatch) -> list:
    """The figures the functions of ``idb_jax.figures`` draw, kept (not written)."""
    saved = []
    monkeypatch.setattr(figures, "_save", lambda fig, path, **kw: saved.append(fig) or path)
    return saved


def plotted_y(ax) -> np.ndarray:
    ys = [np.asarray(line.get_ydata(), float) for line in ax.lines]
    ys = np.concatenate([y for y in ys if y.size])
    return ys[np.isfinite(ys)]


def test_explained_variance_off_axis(tmp_path, monkeypatch):
    """The y axis was fixed to [-0.5, 1.05], so a trailing mean of -16.3 (an early, badly
    fitting baseline) left its panel looking empty. The axis keeps that range (it is where
    baselines differ) and draws what falls below it dotted along the bottom, saying how low it
    went; the panels say they show 50-iteration trailing means, and have a y label."""
    saved = captured(monkeypatch)
    x = np.arange(1, 201)
    bad = np.where(x <= 60, -16.3, 0.8)
    good = np.full(200, 0.5)
    curves = {"explained_variance": {"state": (x, bad), "meta": (x, good)}}
    figures.explained_variance_curves(curves, tmp_path / "ev.png", title="load_balance")
    (fig,) = saved
    ax = fig.axes[0]
    low, high = ax.get_ylim()
    y = plotted_y(ax)
    assert low <= y.min() and y.max() <= high  # every drawn point is inside the axis
    dotted = [line for line in ax.lines if line.get_linestyle() == ":"]
    assert len(dotted) == 1  # the state baseline's stretch below the axis
    d = np.asarray(dotted[0].get_ydata(), float)
    assert np.isfinite(d).sum() >= 60 and np.nanmax(d) == np.nanmin(d) == -0.5
    texts = [t.get_text() for t in ax.texts]
    assert any("below -0.5, down to -16.3" in t for t in texts), texts
    assert "50-iteration trailing mean" in ax.get_ylabel()
    assert "50-iteration trailing means" in fig._suptitle.get_text()


def test_figures_say_what_they_show(tmp_path, monkeypatch):
    """Reward axes had no unit, the heatmap's dashed diagonal no explanation, and
    abr_timeline.png did not say which policy, trace or iteration it showed."""
    import jax

    import envs
    from idb_jax import plot
    from idb_jax.trainer import Trainer
    from tests.conftest import tiny_config

    saved = captured(monkeypatch)
    # the unit comes from the env's reward description (train.py's table caption)
    assert "in time units" in envs.reward_description("load_balance_2")
    label = figures.reward_label(envs.reward_description("load_balance_2"))
    assert label.startswith("test reward, higher is better:\nminus the jobs' time")
    assert "in time units" in " ".join(label.split())
    write_run(tmp_path / "a", "state")
    plot.plot_run(tmp_path / "a")
    assert saved[-1].axes[0].get_ylabel() == label
    # the heatmap's diagonal is in its legend
    figures.policy_heatmaps({"state": np.zeros((3, 3))}, [0, 1, 0, 1], tmp_path / "h.png", "t")
    legend = saved[-1].axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["equal work at both servers"]
    # abr: whose session, at which checkpoint, on which trace
    trainer = Trainer(tiny_config("abr", normalize_observations=False))  # no batch to compile
    state = trainer.init(jax.random.key(0))
    monkeypatch.setattr(
        plot, "restore_policy", lambda p: (trainer, (state.policy_params, state.obs_stats))
    )
    monkeypatch.setattr(plot, "checkpoint_iteration", lambda p: 7)
    plot.abr_session(tmp_path)
    title = saved[-1].axes[0].get_title()
    names = trainer.env_params.test_names
    assert re.fullmatch(
        r"a2c \+ state, seed 0, iteration 7 \(sample actions\), on test input 0: trace "
        rf"({'|'.join(map(re.escape, names))}) from \d+ s",
        title,
    ), title


def write_run(path, baseline: str, env: str = "load_balance_2") -> None:
    """A finished run folder's logs, written by hand (no training): two evaluations, two
    iterations of metrics, one heuristic."""
    from idb_jax import TrainConfig
    from idb_jax.runs import save_config

    (path / "plots").mkdir(parents=True)
    save_config(TrainConfig(env=env, baseline=baseline), path / "config.json")
    evaluations = [
        {"iteration": i, "env_steps": 100.0 * i, "test_return_mean": -10.0 + i,
         "test_return_std": 0.0, "test_return_per_seed": [-10.0 + i]}
        for i in (0, 2)
    ]  # fmt: skip
    metrics = [{"iteration": i, "env_steps": 100.0 * i, "explained_variance": 0.5} for i in (1, 2)]
    (path / "evaluations.jsonl").write_text("".join(json.dumps(e) + "\n" for e in evaluations))
    (path / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))
    (path / "heuristics.json").write_text(json.dumps({"least_work_left": {"mean": -9.0}}))


def test_compare_figure(tmp_path, capsys):
    """``python -m idb_jax.plot A B`` wrote the comparison into A's plots/, among A's own
    figures; it goes to a folder of its own next to them, and says where."""
    from idb_jax import plot

    a, b = tmp_path / "runs" / "a", tmp_path / "runs" / "b"
    write_run(a, "state")
    write_run(b, "meta")
    written = plot.main([str(a), str(b)])
    folder = tmp_path / "runs" / "compare_a_b"
    assert folder / "load_balance_2_learning_curves.png" in written
    assert (folder / "load_balance_2_learning_curves.png").is_file()
    assert (folder / "load_balance_2_explained_variance.png").is_file()
    assert sorted(p.name for p in (a / "plots").iterdir()) == [
        "explained_variance.png", "learning_curve.png"]  # fmt: skip
    assert capsys.readouterr().out.splitlines()[-1] == (
        f"the comparison of the 2 runs is in {folder}"
    )
