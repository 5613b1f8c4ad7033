"""Every row of docs/RELIABILITY.md: a bad input a user can give gets an error that names the
problem and what is allowed, and it comes before any long work (no XLA compilation has
started when it is raised). Here the table's cases, the check that every row has a test, and
bad inputs to the library's functions (``evaluate``'s parameters, a trace folder's
subfolder); the other rows' tests: ``test_reliability_config`` (config fields, env parameters,
untrainable envs), ``test_reliability_runs`` (run folders, resume, checkpoints) and
``test_reliability_cli`` (train.py's error lines and help)."""

import ast
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

import envs
import envs.abr
import envs.load_balance
import idb_jax
from idb_jax import TrainConfig, Trainer, train
from tests.conftest import no_compilation, tiny_config
from tests.reliability_helpers import ROOT, write


def lb_inputs(arrival, size):
    return envs.load_balance.Inputs.create(arrival, size)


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
