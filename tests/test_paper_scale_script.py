"""``benchmarks/reproduce_paper_scale.py``: the train.py commands it starts (new runs take the
extra flags, resumed runs the new iteration count)."""

from __future__ import annotations

from types import SimpleNamespace

from benchmarks import reproduce_paper_scale as paper_scale


def _args(**changes):
    base = dict(
        env="walker2d_wind",
        env_kwargs="{}",
        seeds=3,
        iterations=8000,
        eval_every=20,
        train_args="--algo trpo --hidden-sizes 128 64",
        sweep=[],
    )
    base.update(changes)
    return SimpleNamespace(**base)


def test_new_runs_get_the_extra_flags_and_resumed_runs_the_iteration_count(tmp_path):
    run_dir = tmp_path / "state"
    cmd = paper_scale.command(_args(), "state", run_dir)
    assert cmd[cmd.index("--baseline") + 1] == "state"
    assert cmd[cmd.index("--num-iterations") + 1] == "8000"
    assert cmd[-5:] == ["--algo", "trpo", "--hidden-sizes", "128", "64"]
    assert "--sweep" not in cmd
    swept = paper_scale.command(_args(sweep=["entropy_start=0.1,0.01"]), "state", run_dir)
    assert swept[-2:] == ["--sweep", "entropy_start=0.1,0.01"]

    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "config.json").write_text("{}")
    resumed = paper_scale.command(_args(), "state", run_dir)
    assert resumed[2:6] == ["--resume", str(run_dir), "--num-iterations", "8000"]
    assert "--algo" not in resumed  # a resumed run keeps its own config
