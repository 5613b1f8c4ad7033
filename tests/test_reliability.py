"""Every row of docs/RELIABILITY.md: a bad input a user can give gets an error that names the
problem and what is allowed, and it comes before any long work (no XLA compilation has
started when it is raised)."""

import ast
import json
import math
import os
import re
import shlex
import typing
from pathlib import Path

import numpy as np
import pytest

import envs
import envs.abr
import envs.load_balance
import idb_jax
import train as cli
from idb_jax import TrainConfig, Trainer, train
from idb_jax.checkpoint import Checkpointer, CheckpointMismatch, NonFiniteCheckpoint
from idb_jax.config import BASELINES, field_types
from idb_jax.guards import TrainingDiverged
from idb_jax.runs import check_writable, save_config
from tests.conftest import TINY_ENVS, no_compilation, tiny_config

ROOT = Path(__file__).resolve().parents[1]


def lb_inputs(arrival, size):
    return envs.load_balance.Inputs.create(arrival, size)


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def config_file(p: Path, **fields) -> TrainConfig:
    return TrainConfig.load(write(p / "c.json", json.dumps(fields)))


def abr_with_traces(tmp_path, files: dict[str, str | bytes] | None):
    folder = tmp_path / "traces"
    if files is not None:
        for name, text in files.items():
            if isinstance(text, bytes):
                folder.mkdir(parents=True, exist_ok=True)
                (folder / name).write_bytes(text)
            else:
                write(folder / name, text)
    return lambda: envs.make("abr", trace_dir=str(folder))


PNG = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR"  # a binary file where a trace should be


# (row id, what the user did, the call, exception type, message pattern). Rows needing a
# folder are built from tmp_path in the test.
CASES = [
    ("unknown-env", lambda p: TrainConfig(env="load_balancer"), ValueError,
     r"env='load_balancer' is not registered; choose one of: .*load_balance"),
    ("unknown-algo", lambda p: TrainConfig(algo="sac"), ValueError,
     r"algo='sac' is unknown; choose one of: a2c, ppo, trpo"),
    ("unknown-baseline", lambda p: TrainConfig(baseline="maml"), ValueError,
     r"baseline='maml' is unknown; choose one of: .*meta"),
    ("meta-odd-k", lambda p: TrainConfig(baseline="meta", rollouts_per_input=3), ValueError,
     r"rollouts_per_input must be even and >= 2, got 3"),
    ("meta-k-below-2", lambda p: TrainConfig(baseline="meta", rollouts_per_input=1),
     ValueError, r"rollouts_per_input must be even and >= 2, got 1"),
    ("group-k-1", lambda p: TrainConfig(baseline="group", rollouts_per_input=1), ValueError,
     r"needs rollouts_per_input >= 2"),
    ("pensieve-on-another-env", lambda p: TrainConfig(policy_network="pensieve"), ValueError,
     r"policy_network='pensieve' is Pensieve's ABR network .* env='load_balance' takes "
     r"policy_network='mlp'"),
    ("multi-n-0", lambda p: TrainConfig(baseline="multi", num_value_networks=0), ValueError,
     r"num_value_networks >= 1, got 0"),
    ("multi-n-below-inputs",
     lambda p: TrainConfig(baseline="multi", num_value_networks=2, num_inputs=4), ValueError,
     r"need num_inputs <= num_value_networks"),
    ("gamma-out-of-range", lambda p: TrainConfig(gamma=1.5), ValueError,
     r"gamma must be in \[0, 1\], got 1.5"),
    ("zero-learning-rate", lambda p: TrainConfig(learning_rate=0.0), ValueError,
     r"learning_rate must be > 0, got 0.0"),
    ("zero-service-rate", lambda p: envs.make("load_balance_2", service_rates=[1.0, 0.0]),
     ValueError, r"service_rates must all be finite and > 0"),
    ("negative-arrival-rate", lambda p: envs.make("load_balance", mean_interarrival=-5.0),
     ValueError, r"mean_interarrival must be finite and > 0"),
    ("abr-tiny-drain-tick", lambda p: envs.make("abr", drain_quantum_s=2e-38), ValueError,
     r"drain_quantum_s must be 0 \(exact waits\) or at least 1e-06 s, got 2e-38"),
    ("unknown-env-parameter", lambda p: envs.make("load_balance", num_job=10), ValueError,
     r"load_balance has no parameter 'num_job'; its parameters are: .*num_jobs"),
    ("decreasing-arrivals", lambda p: lb_inputs([0.0, 5.0, 3.0], [1.0, 1.0, 1.0]), ValueError,
     r"arrival_time must be non-decreasing, but arrival_time\[2\] = 3.0 < arrival_time\[1\]"),
    ("nan-in-inputs", lambda p: lb_inputs([0.0, 1.0, 2.0], [1.0, float("nan"), 1.0]),
     ValueError, r"job_size\[1\] is nan; values must be finite"),
    ("nan-in-trace",
     lambda p: envs.abr.Inputs.from_trace([0.0, 1.0, 2.0], [1.0, float("nan"), 2.0]),
     ValueError, r"bandwidth_mbps\[1\] is nan; values must be finite"),
    ("malformed-trace-line",
     lambda p: abr_with_traces(p, {"a.txt": "0 1.5\n1 2.0\n2 fast\n"})(), ValueError,
     r"a.txt, line 3: expected 'time_seconds throughput_mbps'.*'2 fast'"),
    ("empty-trace", lambda p: abr_with_traces(p, {"a.txt": "\n\n"})(), ValueError,
     r"a.txt: trace: need at least one sample"),
    ("all-zero-trace", lambda p: abr_with_traces(p, {"a.txt": "0 0\n1 0\n2 0\n"})(), ValueError,
     r"a.txt: trace: bandwidth_mbps has no positive sample"),
    ("missing-trace-folder", lambda p: abr_with_traces(p, None)(), ValueError,
     r"trace_dir '.*traces' does not exist or is not a folder"),
    ("config-file-typo",
     lambda p: TrainConfig.load(write(p / "c.json", json.dumps({"entropy_strat": 0.1}))),
     ValueError, r"unknown TrainConfig field\(s\) entropy_strat; the fields are: .*entropy_start"),
    ("config-file-not-json", lambda p: TrainConfig.load(write(p / "c.json", "{env: abr")),
     ValueError, r"c.json is not valid JSON"),
    ("sweep-shape-field", lambda p: train(tiny_config(), sweep={"hidden_sizes": [8, 16]}),
     ValueError, r"cannot sweep 'hidden_sizes' inside one program; sweepable fields: "),
    ("resume-without-checkpoints",
     lambda p: train(tiny_config(), run_dir=write(p / "empty" / "notes.txt", "").parent,
                     resume=True), FileNotFoundError,
     r"cannot resume .*empty: it has no checkpoints/ folder"),
    # Types, checked against each field's annotation (issue 17, item 1).
    ("config-bool-as-string", lambda p: config_file(p, normalize_observations="false"),
     ValueError, r"c.json: normalize_observations must be true or false, got the string "
     r"'false' \(write false without quotes\)$"),
    ("config-unknown-choice", lambda p: config_file(p, eval_mode="best"), ValueError,
     r"c.json: eval_mode must be one of 'sample', 'greedy', got 'best' \(str\)$"),
    ("config-bool-for-int", lambda p: config_file(p, num_iterations=True), ValueError,
     r"c.json: num_iterations must be an integer, got True \(bool\)$"),
    ("config-number-as-string", lambda p: config_file(p, gamma="0.9"), ValueError,
     r"c.json: gamma must be a finite number that fits float32 \(\|x\| <= 3.403e\+38\), "
     r"got the string '0.9' \(write 0.9 without quotes\)$"),
    ("config-list-of-ints", lambda p: config_file(p, hidden_sizes=[16, "8"]), ValueError,
     r"hidden_sizes must be a list of integers, got \[16, '8'\] \(list\)$"),
    ("wrong-type-in-python", lambda p: TrainConfig(num_seeds=2.0), ValueError,
     r"^num_seeds must be an integer, got 2.0 \(float\)$"),
    ("optional-field-wrong-type", lambda p: TrainConfig(inner_sample_steps="all"), ValueError,
     r"^inner_sample_steps must be an integer or None \(null in JSON\), got 'all' \(str\)$"),
    ("env-kwargs-bool-for-int", lambda p: envs.make("load_balance", num_jobs=True), ValueError,
     r"^load_balance parameter num_jobs must be an integer, got True \(bool\)$"),
    # Numbers the host can refuse before compiling (items 2 and 3).
    ("infinite-learning-rate", lambda p: TrainConfig(learning_rate=math.inf), ValueError,
     r"^learning_rate must be a finite number that fits float32 .*, got inf \(float\)$"),
    ("infinite-reward-scale", lambda p: TrainConfig(reward_scale=math.inf), ValueError,
     r"^reward_scale must be a finite number that fits float32 .* or None .*, got inf"),
    ("env-parameter-overflows-float32",
     lambda p: envs.make("load_balance", job_size_scale=1e39), ValueError,
     r"^load_balance parameter job_size_scale must be a finite number that fits float32 "
     r"\(\|x\| <= 3.403e\+38\), got 1e\+39 \(float\)$"),
    ("env-list-parameter-overflows-float32",
     lambda p: envs.make("load_balance_2", service_rates=[1e39, 1.0]), ValueError,
     r"^load_balance_2 parameter service_rates must be a list of finite numbers that fit "
     r"float32 .*, got \[1e\+39, 1.0\]"),
    ("max-grad-norm-negative", lambda p: TrainConfig(max_grad_norm=-1.0), ValueError,
     r"^max_grad_norm must be > 0 or None \(no clipping\), got -1.0"),
    ("max-grad-norm-zero", lambda p: TrainConfig(max_grad_norm=0.0), ValueError,
     r"^max_grad_norm must be > 0 or None \(no clipping\), got 0.0"),
    # Issue 30: silent wrong results.
    ("preset-not-applied", lambda p: TrainConfig(preset="abr"), ValueError,
     r"^preset='abr' is the settings of env 'abr', but env='load_balance': the preset field "
     r"only records where a config's values came from and sets none of them\. Start from the "
     r"preset with idb_jax.from_preset\('abr', ...\) or train.py --preset abr"),
    ("preset-in-config-file", lambda p: config_file(p, preset="abr"), ValueError,
     r"c.json: preset='abr' is the settings of env 'abr', but env='load_balance'"),
    ("abr-tiny-bandwidth",
     lambda p: abr_with_traces(p, {"a.txt": "0 1e-10\n1 1e-10\n"})(), ValueError,
     r"a.txt: trace: bandwidth_mbps\[0\] = 1e-10 is below 1e-06 Mbps; a sample is 0 \(an "
     r"outage\) or at least 1e-06 Mbps"),
    ("abr-bandwidth-underflows-float32",
     lambda p: abr_with_traces(p, {"a.txt": "0 1e-300\n1 1e-300\n"})(), ValueError,
     r"a.txt: trace: bandwidth_mbps\[0\] = 1e-300 is below 1e-06 Mbps"),
    ("abr-trace-too-slow",
     lambda p: abr_with_traces(p, {"a.txt": "0 2e-5\n1 2e-5\n"})(), ValueError,
     r"a.txt: trace: one period of the trace \(2 s, after which it repeats\) delivers 4e-05 "
     r"Mbit; it must deliver at least 0.0001 Mbit \(a mean of 5e-05 Mbps over this period\), "
     r"or a video would take more repeats of the trace to download than the trace clock counts"),
    # Issue 30: tracebacks where a clear error belongs.
    ("iterations-past-int32", lambda p: TrainConfig(num_iterations=2**31), ValueError,
     r"^num_iterations must be at most 2147483647 \(JAX computes integers in int32, past which "
     r"they overflow\), got 2147483648$"),
    ("entropy-decay-past-int32", lambda p: TrainConfig(entropy_decay_iterations=10**12),
     ValueError, r"^entropy_decay_iterations must be at most 2147483647 .*, got 1000000000000$"),
    ("seed-past-32-bits", lambda p: TrainConfig(seed=10**20), ValueError,
     r"^seed must be at most 4294967295 \(JAX's random keys take 32-bit seeds: any other "
     r"integer gives the key of one of these, 2\*\*32 that of seed 0\), "
     r"got 100000000000000000000$"),
    ("seeds-past-32-bits", lambda p: TrainConfig(seed=2**32 - 1, num_seeds=2), ValueError,
     r"^seed=4294967295 with num_seeds=2 trains seeds up to 4294967296, but a seed is at most "
     r"4294967295 \(.*\); lower seed or num_seeds$"),
    ("binary-trace-file",
     lambda p: abr_with_traces(p, {"a.txt": "0 1.5\n1 2.0\n", "plot.png": PNG})(), ValueError,
     r"^.*/traces/plot.png: not a trace file: it is not text \(byte 0x89 at offset 0 is not "
     r"UTF-8\); a trace file holds one 'time_seconds throughput_mbps' line per sample "
     r"\(Pensieve's text format\), and every non-hidden file of a trace folder is read as one$"),
    ("env-parameter-past-int32", lambda p: envs.make("load_balance", num_jobs=2**31),
     ValueError, r"^load_balance parameter num_jobs must be at most 2147483647 \(JAX computes "
     r"integers in int32, past which they overflow\), got 2147483648$"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("call", "error", "pattern"),
    [pytest.param(c, e, m, id=i) for i, c, e, m in CASES],
)
def test_bad_input_gets_a_clear_error_before_any_work(tmp_path, call, error, pattern):
    with no_compilation(), pytest.raises(error) as raised:
        call(tmp_path)
    assert re.search(pattern, str(raised.value)), str(raised.value)


def _test_functions() -> set[str]:
    """The names of the test functions defined in tests/*.py (read, not imported)."""
    names = set()
    for file in (ROOT / "tests").glob("test_*.py"):
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_"):
                names.add(node.name)
    return names


def test_every_row_of_the_reliability_table_has_a_test():
    """A row counts as tested when it is a case of the parametrized test above, or when some
    tests/*.py defines ``test_<row id with _ for ->``; no name is listed by hand."""
    doc = (ROOT / "docs" / "RELIABILITY.md").read_text()
    rows = re.findall(r"^\| `([a-z0-9-]+)` \|", doc, re.M)
    assert len(rows) == len(set(rows)), "a row id is used twice"
    functions = _test_functions()
    cases = {c[0] for c in CASES}
    untested = [
        r for r in rows if r not in cases and f"test_{r.replace('-', '_')}" not in functions
    ]
    assert not untested, f"rows without a test: {untested}"
    assert not cases - set(rows), f"cases without a row: {sorted(cases - set(rows))}"
    assert len(rows) >= 30


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_unwritable_run_folder(tmp_path, capsys):
    """Also as root (CI): a run folder under a regular file cannot be created."""
    write(tmp_path / "file", "x")
    run_dir = tmp_path / "file" / "run"
    with no_compilation():
        assert cli.main(["--env", "grid_world_1d", "--run-dir", str(run_dir)]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot write the run folder .*file/run: Not a directory; choose a "
        r"writable folder with --run-dir \(or --runs-root\)",
        one_line(capsys.readouterr().err),
    )
    with no_compilation(), pytest.raises(PermissionError, match=r"cannot write the run folder"):
        check_writable(run_dir)


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write into a read-only folder")
def test_unwritable_run_folder_read_only(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    with no_compilation(), pytest.raises(PermissionError, match=r"cannot write the run folder"):
        check_writable(locked / "run")


def test_unwritable_checkpoints_folder(tmp_path, capsys):
    """A run folder whose checkpoints/ cannot be written (here a file, so that it holds as
    root too; a read-only folder takes the same path) fails in one line before any work, from
    train.py and from train()."""
    run_dir = tmp_path / "r"
    write(run_dir / "checkpoints", "not a folder")
    with no_compilation():
        assert cli.main(["--env", "grid_world_1d", "--run-dir", str(run_dir)]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot write the run folder's checkpoints/ folder .*r/checkpoints: "
        r".*; choose a writable folder with --run-dir \(or --runs-root\)",
        one_line(capsys.readouterr().err),
    )
    cfg = tiny_config("grid_world_1d")
    trainer = Trainer(cfg)
    with pytest.raises(PermissionError, match=r"cannot write the run folder's checkpoints/"):
        train(cfg, trainer=trainer, run_dir=run_dir)
    assert trainer.traces == 0  # the training program was never even traced


def test_config_seed_not_a_number(tmp_path, capsys):
    """A config file's bad value fails in one line, before the run folder is created."""
    file = write(tmp_path / "c.json", json.dumps({"env": "grid_world_1d", "seed": "abc"}))
    with no_compilation():
        assert cli.main(["--config", str(file), "--runs-root", str(tmp_path / "runs")]) == 2
    assert re.fullmatch(
        r"train.py: error: config file .*c.json: seed must be an integer, got 'abc' \(str\)",
        one_line(capsys.readouterr().err),
    )
    assert not (tmp_path / "runs").exists()


def _wrong_values(hint) -> list:
    """Values of the wrong type for an annotation: always an object(); True where an integer
    is allowed (bool is an int in Python), the string "1" for a number, and inf, nan and
    1e39 (float32's inf) where a float is."""
    options = typing.get_args(hint) or (hint,)
    wrong = [object()]
    if int in options or float in options:
        wrong += [True, "1"]
    if float in options:
        wrong += [math.inf, math.nan, 1e39]
    return wrong


def test_every_field_type_checked():
    """Every TrainConfig field, read from the dataclass (a field added later is covered),
    refuses values of another type, in one line naming it, before any work."""
    assert len(field_types()) >= 40
    for name, hint in field_types().items():
        for value in _wrong_values(hint):
            with no_compilation(), pytest.raises(ValueError) as raised:
                TrainConfig(**{name: value})
            assert re.fullmatch(rf"{name} must be .*, got .*", str(raised.value)), str(raised.value)
    defaults = TrainConfig()
    assert TrainConfig.from_dict(json.loads(json.dumps(defaults.to_dict()))) == defaults


def test_every_int_field_range_checked(tmp_path, capsys):
    """Every integer field of TrainConfig (read from the dataclass: a field added later is
    covered) refuses a value past int32, the seeds one past 2**32 - 1 or below 0, naming the
    field, the bound and the value; in a config file or a flag, train.py exits 2 before it
    creates a run folder (before, num_iterations=2**31 overflowed after config.json,
    heuristics.json and checkpoint 0 were written)."""
    ints = [n for n, h in field_types().items() if int in (typing.get_args(h) or (h,))]
    ints += [n for n, h in field_types().items() if typing.get_args(h) == (int, ...)]
    assert len(ints) >= 20 and "hidden_sizes" in ints
    seeds = {"seed", "test_seed"}
    tuples = {n for n, h in field_types().items() if typing.get_args(h) == (int, ...)}
    for name in ints:
        too_big = 2**32 if name in seeds else 2**31
        value = (16, too_big) if name == "hidden_sizes" else too_big
        value = (too_big,) if name in tuples and name != "hidden_sizes" else value
        with no_compilation(), pytest.raises(ValueError) as raised:
            TrainConfig(**{name: value})
        bound = 2**32 - 1 if name in seeds else 2**31 - 1
        assert re.fullmatch(
            rf"{name} must be (integers of )?at most {bound} \(.*\), got {re.escape(repr(value))}",
            str(raised.value),
        ), str(raised.value)
        try:  # the bound itself is allowed (another check may still refuse it)
            TrainConfig(
                **{
                    name: (16, bound)
                    if name == "hidden_sizes"
                    else (bound,)
                    if name in tuples
                    else bound
                }
            )
        except ValueError as e:
            assert "at most" not in str(e), str(e)
    for name in seeds:
        with pytest.raises(ValueError, match=rf"^{name} must be at least 0 \(JAX's random keys"):
            TrainConfig(**{name: -1})
    runs = tmp_path / "runs"
    file = write(tmp_path / "c.json", json.dumps({"env": "grid_world_1d", "seed": 10**20}))
    with no_compilation():
        assert cli.main(["--config", str(file), "--runs-root", str(runs)]) == 2
    assert re.fullmatch(
        r"train.py: error: config file .*c.json: seed must be at most 4294967295 .*",
        one_line(capsys.readouterr().err),
    )
    flags = ["--env", "grid_world_1d", "--num-iterations", str(2**31), "--runs-root", str(runs)]
    with no_compilation():
        assert cli.main(flags) == 2  # one train.py: error line, as every error of the parser
    assert "num_iterations must be at most 2147483647" in " ".join(capsys.readouterr().err.split())
    assert not runs.exists()


def test_a_config_file_from_before_meta_head_loads_as_what_it_ran():
    """Before 2026-12-18 ``meta`` had a ``meta_step_head`` switch, on by default: such a file
    is today's ``meta_head``; with the switch off it is ``meta``, Algorithm 1."""
    old = TrainConfig(baseline="meta").to_dict()
    assert TrainConfig.from_dict({**old, "meta_step_head": True}).baseline == "meta_head"
    assert TrainConfig.from_dict({**old, "meta_step_head": False}).baseline == "meta"
    state = TrainConfig(baseline="state").to_dict()
    assert TrainConfig.from_dict({**state, "meta_step_head": True}).baseline == "state"


def test_config_choices_are_the_registries():
    """TrainConfig's ``Literal`` choices of algo and baseline (which the command line offers and
    the messages list) are the registries' keys, in their order, so the two cannot drift; and
    the config (config.py and its checks, config_checks.py), like every env module, imports no
    other module of idb_jax."""
    from idb_jax.algos import REGISTRY as ALGOS
    from idb_jax.baselines import REGISTRY as BASELINES

    assert typing.get_args(field_types()["algo"]) == tuple(ALGOS)
    assert typing.get_args(field_types()["baseline"]) == tuple(BASELINES)
    config = [ROOT / "idb_jax" / "config.py", ROOT / "idb_jax" / "config_checks.py"]
    for file in [*config, *sorted((ROOT / "envs").rglob("*.py"))]:
        for node in ast.walk(ast.parse(file.read_text())):
            modules = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                modules = [node.module or ""]
            others = [m for m in modules if m != "idb_jax.config_checks"]
            assert not any(m.split(".")[0] == "idb_jax" for m in others), (file, modules)


def test_cli_offers_the_config_choices(capsys):
    """train.py lists the choices of --algo and --baseline and refuses another (exit 2)."""
    with pytest.raises(SystemExit) as exit:
        cli.main(["--help"])
    assert exit.value.code == 0
    out = capsys.readouterr().out
    assert "{a2c,ppo,trpo}" in out and "{" + ",".join(BASELINES) + "}" in out
    with no_compilation():
        assert cli.main(["--baseline", "bogus"]) == 2
    assert "'bogus'" in capsys.readouterr().err


def test_every_env_parameter_type_checked():
    """Every parameter of every registered environment's ``make_params`` (read from its
    annotations) refuses values of another type, before the environment is built."""
    checked = 0
    for name in envs.registered():
        env_cls = envs.make(name).__class__
        hints = typing.get_type_hints(env_cls.make_params)
        hints.pop("return", None)
        for param, hint in hints.items():
            for value in _wrong_values(hint):
                with no_compilation(), pytest.raises(ValueError) as raised:
                    envs.make(name, **{param: value})
                assert re.fullmatch(rf"{name} parameter {param} must be .*", str(raised.value))
                checked += 1
    assert checked >= 100


def tiny_checkpoint(run_dir: Path, cfg: TrainConfig, iteration: int) -> None:
    """A run folder with config.json and a checkpoint at ``iteration`` (numpy only)."""
    save_config(cfg, run_dir / "config.json")
    checkpoints = Checkpointer(run_dir / "checkpoints")
    checkpoints.save(iteration, {"x": np.zeros(2)}, {"eval_iteration": np.arange(2)})
    checkpoints.close()


def test_resume_fewer_iterations(tmp_path, capsys):
    """A run that has done 6 iterations refuses --num-iterations 2 (config.json would say 2
    while the logs hold 6), before any work, and leaves config.json as it was."""
    run_dir = tmp_path / "r"
    tiny_checkpoint(run_dir, tiny_config(num_iterations=6), 6)
    before = (run_dir / "config.json").read_text()
    # The env's parameters (make_params) are built before the check, with a few scalar
    # conversions that XLA compiles the first time in a process: not the work this test means.
    tiny_config().make_env()
    with no_compilation():
        assert cli.main(["--resume", str(run_dir), "--num-iterations", "2"]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot resume .*r with num_iterations=2: it has done 6 iterations "
        r"\(its latest checkpoint\); give --num-iterations 6 or more \(more extends the run\), "
        r"or start a new run",
        one_line(capsys.readouterr().err),
    )
    with no_compilation(), pytest.raises(ValueError, match=r"it has done 6 iterations"):
        train(tiny_config(num_iterations=5), run_dir=run_dir, resume=True)
    assert (run_dir / "config.json").read_text() == before


def test_resume_hint_with_a_space(tmp_path, capsys, monkeypatch):
    """Ctrl-C prints a --resume command that pastes back into a shell as it is."""

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(idb_jax, "train", interrupted)
    run_dir = tmp_path / "my runs" / "it's here"
    args = ["--env", "grid_world_1d", "--run-dir", str(run_dir), "--progress", "none"]
    assert cli.main(args) == 130
    hint = capsys.readouterr().err.strip().splitlines()[-1]
    command = hint.removeprefix("interrupted; continue with: ")
    assert shlex.split(command) == ["python", "train.py", "--resume", str(run_dir)]


def test_nan_checkpoint_refused(tmp_path):
    """A state holding NaN or inf is never written as a checkpoint, and one on disk (from an
    older version) is never restored."""
    checkpoints = Checkpointer(tmp_path / "checkpoints")
    history = {"eval_iteration": np.arange(2)}
    with no_compilation(), pytest.raises(NonFiniteCheckpoint, match=r"refusing to checkpoint"):
        checkpoints.save(2, {"w": np.array([1.0, np.nan])}, history)
    with pytest.raises(NonFiniteCheckpoint, match=r"history.* NaN or inf|NaN or inf"):
        checkpoints.save(2, {"w": np.ones(2)}, {"test_return": np.array([np.inf])})
    assert checkpoints.latest() is None
    item = {"state": {"00000": np.array([np.inf])}, "history": history}
    import orbax.checkpoint as ocp

    checkpoints.manager.save(4, args=ocp.args.StandardSave(item), force=True)
    checkpoints.manager.wait_until_finished()
    with pytest.raises(NonFiniteCheckpoint, match=r"iteration 4 .* holds NaN or inf"):
        checkpoints.restore({"w": np.ones(1)})
    checkpoints.close()


def test_nan_at_iteration_0(tmp_path):
    """Job sizes that overflow float32 in the very first batch (the scale itself fits): the
    run stops at iteration 0, before writing heuristics, evaluations or a checkpoint. (With a
    reward_scale given: by the env's hint, the load of 9e35 is refused first, load-out-of-range.)"""
    kwargs = {**TINY_ENVS["load_balance_2"], "job_size_scale": 1e38}
    cfg = tiny_config(env_kwargs=kwargs, reward_scale=1.0)
    with pytest.raises(TrainingDiverged, match=r"iteration 0 \(seed 0\), before any update"):
        train(cfg, run_dir=tmp_path / "r")
    assert not (tmp_path / "r" / "heuristics.json").exists()
    assert not (tmp_path / "r" / "evaluations.jsonl").exists()
    assert not list((tmp_path / "r" / "checkpoints").iterdir())


def test_checkpoint_of_another_config(tmp_path):
    """With --allow-config-change (without it, the change itself is refused first)."""
    cfg = tiny_config(num_iterations=2, eval_every=2)
    train(cfg, run_dir=tmp_path / "r")
    resume = {"run_dir": tmp_path / "r", "resume": True, "allow_config_change": True}
    with pytest.raises(CheckpointMismatch, match=r"does not match this config: array \d+"):
        train(cfg.replace(hidden_sizes=(8, 8)), **resume)
    with pytest.raises(CheckpointMismatch, match=r"holds \d+ arrays but this config"):
        train(cfg.replace(baseline="multi"), **resume)


def test_resume_changed_config(tmp_path, capsys):
    write(tmp_path / "r" / "config.json", json.dumps(tiny_config().to_dict()))
    (tmp_path / "r" / "checkpoints").mkdir()
    with no_compilation():
        assert cli.main(["--resume", str(tmp_path / "r"), "--gamma", "0.9"]) == 2
    assert re.search(
        r"only --num-iterations, --physics-threads, --unroll, --early-exit, --trpo-chunk-steps "
        r"may change, but these "
        r"differ: gamma \(0.995 -> 0.9\) \(pass --allow-config-change to continue with them "
        r"anyway, recorded in the run folder\)",
        capsys.readouterr().err,
    )


def test_env_kwargs_not_json(capsys):
    with no_compilation():
        assert cli.main(["--env-kwargs", "{num_jobs: 3}"]) == 2
    assert one_line(capsys.readouterr().err).startswith(
        "train.py: error: --env-kwargs must be a JSON object, e.g. '{\"num_jobs\": 100}': "
    )


def test_preset_env_overridden(tmp_path, capsys):
    """--preset abr --env load_balance recorded preset abr for a load_balance run."""
    file = tmp_path / "c.json"
    with no_compilation():
        assert (
            cli.main(["--preset", "abr", "--env", "load_balance", "--save-config", str(file)]) == 2
        )
    assert one_line(capsys.readouterr().err).startswith(
        "train.py: error: preset='abr' is the settings of env 'abr', but env='load_balance'"
    )
    assert not file.exists()


def test_evaluate_nan_params():
    """evaluate() of parameters holding NaN or inf (before: a score, -101.5, without a word) is
    an error naming the first such array, before any rollout."""
    import jax

    from idb_jax.normalization import RunningStats

    cfg = tiny_config()
    trainer = Trainer(cfg)
    size = trainer.spec.obs_size
    policy_params = trainer.policy_net.init(jax.random.key(0), np.zeros(size, np.float32))
    obs_stats = RunningStats.create(size)
    for bad in (np.nan, np.inf):
        broken = jax.tree.map(lambda x, bad=bad: np.full_like(x, bad), policy_params)
        with no_compilation(), pytest.raises(ValueError) as raised:
            idb_jax.evaluate(cfg, (broken, obs_stats))
        assert re.fullmatch(
            r"evaluate: params \(policy_params\) hold NaN or inf at policy_params\['params'\]"
            r"\['MLP_0'\]\['Dense_0'\]\['bias'\]: a policy with non-finite parameters has no "
            r"meaningful score .*",
            str(raised.value),
        ), str(raised.value)
    stats = obs_stats.replace(mean=np.full(size, np.nan, np.float32))
    with no_compilation(), pytest.raises(ValueError, match=r"NaN or inf at obs_stats.mean: "):
        idb_jax.evaluate(cfg, (policy_params, stats))


def test_evaluate_params_of_another_config():
    """evaluate() of parameters that are not this config's policy's (before: a raw TypeError,
    ScopeParamShapeError or AttributeError from inside the rollout) is one ValueError saying
    what this config's networks take and what was given, before any rollout."""
    import jax

    from idb_jax.normalization import Identity, RunningStats

    def zeros(cfg):  # a config's (policy_params, obs_stats), as arrays, without running init
        trainer, size = Trainer(cfg), Trainer(cfg).spec.obs_size
        init = lambda: trainer.policy_net.init(jax.random.key(0), np.zeros(size, np.float32))
        params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), jax.eval_shape(init))
        return params, RunningStats.create(size) if cfg.normalize_observations else Identity()

    cfg = tiny_config()
    this = (
        r"this config's policy \(load_balance_2, 3 observations, hidden_sizes \(16, 8\), "
        r"normalize_observations=True\)"
    )
    dense = r"policy_params\['params'\]\['MLP_0'\]\['Dense_0'\]"
    cases = {
        "none": (None, r"evaluate: params must be \(policy_params, obs_stats\), as "
                 r"TrainResult.params of a run of one seed gives them .*; got None"),
        "another env": (zeros(tiny_config("grid_world_1d")),
                        rf"evaluate: {dense}\['kernel'\] has shape \(2, 16\), but {this} takes "
                        rf"\(3, 16\): the params of another env .*"),
        "another hidden size": (zeros(tiny_config(hidden_sizes=(8, 8))),
                                rf"evaluate: {dense}\['bias'\] has shape \(8,\), but {this} "
                                rf"takes \(16,\): .*other hidden_sizes\?"),
        "two seeds": (jax.tree.map(lambda x: np.stack([x, x]), zeros(cfg)),
                      r"evaluate: params hold 2 members, one per seed \(or sweep setting\): "
                      r"every array has a leading axis of 2 .* Evaluate one member, e\.g\. "
                      r"jax\.tree\.map\(lambda x: x\[0\], params\)"),
        "without normalization": (zeros(tiny_config(normalize_observations=False)),
                                  rf"evaluate: obs_stats is not what {this} takes: the params "
                                  rf"given lack obs_stats.mean \(3,\), .*"),
    }  # fmt: skip
    for name, (params, pattern) in cases.items():
        with no_compilation(), pytest.raises(ValueError) as raised:
            idb_jax.evaluate(cfg, params)
        assert re.fullmatch(pattern, str(raised.value)), (name, str(raised.value))
    from idb_jax.evaluate import check_params

    check_params(Trainer(cfg), zeros(cfg))  # this config's own pass


def test_trace_subfolder(tmp_path):
    """A subfolder next to trace files (before: skipped without a word) is named in a warning,
    once per envs.make, and the folder's own traces load."""
    make = abr_with_traces(tmp_path, {"a.txt": "0 1.5\n1 2.0\n", "fcc/b.txt": "0 1\n"})
    with pytest.warns(UserWarning) as caught:
        env = make()
    assert [str(w.message) for w in caught] == [
        f"trace_dir {str(tmp_path / 'traces')!r}: skipping the subfolder 'fcc'; a trace "
        f"folder's traces are its own files, and a subfolder's are not read (give it as "
        f"trace_dir or test_trace_dir to use them)"
    ]
    assert env.default_params.train_traces.length.tolist() == [2]


TINY_FLAGS = [  # a run that is short if it starts at all
    "--num-iterations", "2", "--eval-every", "2", "--num-inputs", "2",
    "--rollouts-per-input", "2", "--num-test-inputs", "4", "--hidden-sizes", "16", "8",
    "--progress", "none",
]  # fmt: skip


def test_one_action_env(tmp_path, capsys):
    """load_balance with num_servers=1 has one action (before: it trained, and after 5
    iterations warned "policy collapsed ..., lower the learning rate"): refused before any
    work, from train.py (exit 2, no run folder) and from train() (the training chunk never
    traced); the env itself still runs."""
    kwargs = {"num_jobs": 24, "num_servers": 1}
    envs.make("load_balance", **kwargs)  # (its first jnp.asarray compiles a conversion)
    runs = tmp_path / "runs"
    flags = ["--env", "load_balance", "--env-kwargs", json.dumps(kwargs), "--runs-root", str(runs)]
    with no_compilation():
        assert cli.main([*flags, *TINY_FLAGS]) == 2
    assert re.fullmatch(
        r"train.py: error: load_balance with env_kwargs \{'num_jobs': 24, 'num_servers': 1\} "
        r"has a single action, so every policy is the same policy and there is nothing to learn "
        r"\(its policy gradient is exactly 0\); give it at least 2 actions in env_kwargs "
        r"\(load_balance: num_servers >= 2\)\. The env itself runs with one \(envs.make, its "
        r"heuristics\)",
        one_line(capsys.readouterr().err),
    )
    assert not runs.exists()
    cfg = tiny_config("load_balance", env_kwargs=kwargs)
    trainer = Trainer(cfg)
    with pytest.raises(ValueError, match=r"has a single action"):
        train(cfg, trainer=trainer, run_dir=tmp_path / "r")
    assert trainer.traces == 0 and not (tmp_path / "r").exists()


def test_load_out_of_range(tmp_path, capsys):
    """mean_interarrival=1e-30 (an offered load of 1.5e32: before, training diverged at
    iteration 1 with a hint to lower the learning rates) is refused before any work, naming
    the load, the parameters it comes from and the allowed range; so is an absurdly low load;
    a reward_scale given is used as given."""
    runs = tmp_path / "runs"
    for interarrival, load in ((1e-30, "1.5e\\+32"), (1e30, "1.5e-28")):
        kwargs = {"num_jobs": 24, "mean_interarrival": interarrival}
        envs.make("load_balance_2", **kwargs)  # (its first jnp.asarray compiles a conversion)
        flags = ["--env", "load_balance_2", "--env-kwargs", json.dumps(kwargs)]
        with no_compilation():
            assert cli.main([*flags, "--runs-root", str(runs), *TINY_FLAGS]) == 2
        assert re.fullmatch(
            rf"train.py: error: load_balance_2: reward_scale=None divides the rewards by the "
            rf"env's hint of a step's reward \(2e[-+]30\), but the offered load is {load} \(mean "
            rf"job size 300 / mean_interarrival 1e[-+]30 / sum\(service_rates\) 2\), where a "
            rf"step's reward is about {load} times the hint; the load must be from 1e-06 to "
            rf"1e\+06 \(mean_interarrival from 0.00015 to 1.5e\+08 here, 150 for a load of 1\)\. "
            rf"Change env_kwargs, or set reward_scale \(the size of a step's reward times the "
            rf"horizon 1 / \(1 - gamma\)\), which is used as given",
            one_line(capsys.readouterr().err),
        )
    assert not runs.exists()
    kwargs = {**TINY_ENVS["load_balance_2"], "mean_interarrival": 1e-30}
    cfg = tiny_config(env_kwargs=kwargs)
    trainer = Trainer(cfg)
    with pytest.raises(ValueError, match=r"the offered load is 1.5e\+32"):
        train(cfg, trainer=trainer)
    assert trainer.traces == 0
    from idb_jax.trainer import check_trainable

    check_trainable(cfg.replace(reward_scale=1e3), trainer.env, trainer.env_params)


def test_resume_missing_folder(tmp_path, capsys):
    """``--resume runs/does-not-exist`` said "it has no config.json"; it says the folder does
    not exist, from train.py and from train()."""
    missing = tmp_path / "runs" / "does-not-exist"
    with no_compilation():
        assert cli.main(["--resume", str(missing)]) == 2
    assert re.fullmatch(
        r"train.py: error: cannot resume .*runs/does-not-exist: that folder does not exist "
        r"\(--resume takes a run folder, which train.py prints when it starts one\)",
        one_line(capsys.readouterr().err),
    )
    with no_compilation(), pytest.raises(FileNotFoundError, match=r"that folder does not exist"):
        train(tiny_config(), run_dir=missing, resume=True)
    write(tmp_path / "file", "x")
    with no_compilation():
        assert cli.main(["--resume", str(tmp_path / "file")]) == 2
    assert re.match(
        r"train.py: error: cannot resume .*file: it is not a folder \(",
        one_line(capsys.readouterr().err),
    )


def test_two_error_styles(tmp_path, capsys):
    """train.py had two styles of error: tyro's box ("Error parsing cfg: ..." over several
    lines) for a flag it could not read or a config it could not build, and one line
    ``train.py: error: ...`` for the rest. Every one is now that line, with exit code 2."""
    cases = {
        ("--baseline", "bogus"): r"invalid choice 'bogus' for argument '--baseline'\. Expected "
        r"one of \('state', 'group', .*\)\.",
        ("--env", "load_balancer"): r"invalid choice 'load_balancer' for argument '--env'\. "
        r"Expected one of \('grid_world_1d', 'load_balance', .*\)\.",
        ("--seed", "abc"): r"--seed: invalid literal for int\(\) with base 10: 'abc' \(usage: "
        r"--seed INT\)",
        ("--learning-rat", "0.1"): r"unrecognized options: --learning-rat, 0\.1; perhaps you "
        r"meant .*--learning-rate.*",
        ("--env-kwargs", "{x"): r"--env-kwargs must be a JSON object, e.g. .*",
        ("--baseline", "meta", "--rollouts-per-input", "3"): r"baseline='meta' adapts on one "
        r"half .*rollouts_per_input must be even and >= 2, got 3",
        ("--gamma", "2"): r"gamma must be in \[0, 1\], got 2\.0",
    }
    for argv, message in cases.items():
        with no_compilation():
            assert cli.main([*argv, "--runs-root", str(tmp_path / "runs")]) == 2, argv
        assert re.fullmatch("train.py: error: " + message, one_line(capsys.readouterr().err))
    assert not (tmp_path / "runs").exists()
    # tyro draws its box in ASCII when stdout is not UTF-8 (as under pytest), else in UTF-8
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "train.py", "--seed", "abc"], cwd=ROOT, capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT), "PYTHONIOENCODING": "utf-8"}, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr == (
        "train.py: error: --seed: invalid literal for int() with base 10: 'abc' (usage: --seed "
        "INT)\n"
    )


def test_help_at_80_columns(capsys, monkeypatch):
    """``--help`` was 243 lines at 80 columns, one box of 52 options, ``--env STR`` with no
    names, and descriptions broken wherever their docstring's line broke. Now: the options in
    groups, one line each with its choices (``-H``, ``--help-verbose``, adds the
    descriptions, each wrapped as a paragraph), in half the lines."""
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit) as exit:
        cli.main(["--help"])
    assert exit.value.code == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert len(lines) < 140, len(lines)
    assert all(len(line) <= 80 for line in lines)
    # the choices, wrapped over two lines of the box: its borders off, the lines joined
    unboxed = "".join(re.sub(r"^[│ ] ?|[│ ]*$", "", line) for line in lines)
    assert "--env {" + ",".join(envs.registered()) + "}" in unboxed
    boxes = re.findall(r"^[╭ ]─? ?(\w[\w ]*?) options", out, re.M)
    assert boxes == ["what to train", "how much", "the policy update", "ppo and trpo",
                         "baselines", "evaluation", "speed", "run"]  # fmt: skip
    for flag in ("--learning-rate FLOAT (default: 0.001)", "--compare [{state,group,",
                 "--physics {auto,c,mjx}", "--algo {a2c,ppo,trpo}"):  # fmt: skip
        assert flag in out, flag
    # -H: every option's description, wrapped as one paragraph (it broke where its docstring
    # did: "... (sets --env too, which", "must then stay", "the preset's; ..."): a help line
    # ends only where the next word would not fit in the box's 76 columns
    with pytest.raises(SystemExit):
        cli.main(["-H"])
    verbose = [
        re.sub(r"^(│ |  )|\s*│?$", "", line) for line in capsys.readouterr().out.splitlines()
    ]
    helps = [line if line.startswith("      ") else None for line in verbose]
    pairs = [(a, b) for a, b in zip(helps, helps[1:], strict=False) if a and b]
    assert len(pairs) > 30
    for a, b in pairs:
        assert len(a) + 1 + len(b.split()[0]) > 76, (a, b)
    flat = " ".join(" ".join(verbose).split())
    for text in [*cli.help_texts(TrainConfig).values(), *cli.help_texts(cli.RunOptions).values()]:
        assert text in flat, text
