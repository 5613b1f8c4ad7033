"""Shared settings: small shapes, so that JAX compiles stay cheap on a 2-core CI machine, and one
persistent compilation cache for the whole session: many tests build the same tiny programs (in
separate Trainers, xdist workers and subprocesses), and each is compiled once per session."""

import contextlib
import importlib.util
import os
import shutil
import tempfile
from pathlib import Path

# The tests' programs are tiny: running them takes microseconds, compiling them (LLVM's
# optimization passes) is the suite's cost. Optimization level 0 compiles them about twice as
# fast. Set before JAX starts its backend, so every xdist worker and subprocess inherits it; a
# level the user set in XLA_FLAGS is kept.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

# The MJX envs' XLA flag (envs/mjx/physics.py says why) is added when that module is imported:
# here, before a test module that starts JAX at import could come first.
import jax  # noqa: E402
import pytest  # noqa: E402

import envs.mjx.physics  # noqa: E402, F401
from idb_jax import TrainConfig, train  # noqa: E402

COMPILES = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, _secs, **kw: (
        COMPILES.append(event) if event == "/jax/core/compile/backend_compile_duration" else None
    )
)


@contextlib.contextmanager
def no_compilation():
    """Asserts that XLA compiled nothing in the block: its error came before any work."""
    before = len(COMPILES)
    yield
    assert len(COMPILES) == before, "the error came only after XLA compiled something"


TINY_ENVS = {
    "grid_world_1d": {"horizon": 12},
    "load_balance": {"num_jobs": 24},
    "load_balance_2": {"num_jobs": 24},
    "abr": {"num_chunks": 24},
}


def tiny_config(env: str = "load_balance_2", preset: str | None = None, **changes) -> TrainConfig:
    """Small shapes for ``env``; with ``preset``, on top of that preset's fields (and env)."""
    from idb_jax.presets import preset_fields

    base = preset_fields(preset) | {"preset": preset} if preset else {"env": env}
    base.update(
        env_kwargs=TINY_ENVS.get(base["env"], {}),
        num_iterations=4,
        eval_every=2,
        num_inputs=2,
        rollouts_per_input=2,
        num_test_inputs=4,
        num_value_networks=3,
        hidden_sizes=(16, 8),
        lstm_size=8,
        inner_sample_steps=8,
    )
    base.update(changes)
    return TrainConfig(**base)


@pytest.fixture
def tiny():
    return tiny_config


def trainer_batch(trainer, state, key):
    """The trajectories ``Trainer.iteration`` collects from ``state`` with ``key`` as its
    collect key (the second half of ``split(state.key)``), and the batch its baseline fits
    (``test_trainer`` checks that it is the trainer's)."""
    traj, _, batch = trainer.collect_batch(state, key)
    return traj, batch


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory):
    """One tiny run written to a folder (6 iterations, evaluations every 2), trained once for
    all the ``test_runs*`` modules."""
    path = tmp_path_factory.mktemp("run") / "r"
    cfg = tiny_config(num_iterations=6, eval_every=2)
    tensorboard = importlib.util.find_spec("tensorboardX") is not None
    return path, cfg, train(cfg, run_dir=path, tensorboard=tensorboard)


@pytest.fixture(scope="session")
def steps():
    """name -> (baseline of ``baselines_helpers.config(name)``, its compiled ``both_values``):
    each baseline's step is compiled once for all the ``test_baselines*`` modules."""
    from idb_jax.baselines import make_baseline
    from tests.baselines_helpers import both_values, config

    cache = {}

    def get(name):
        if name not in cache:
            baseline = make_baseline(config(name))
            cache[name] = baseline, both_values(baseline)
        return cache[name]

    return get


@pytest.fixture(scope="session")
def collected():
    """env -> its ``baselines_helpers.Collected``, drawn on first use, once for all the
    ``test_baselines*`` modules."""
    from tests.baselines_helpers import collect

    cache = {}

    def get(env):
        if env not in cache:
            cache[env] = collect(env)
        return cache[env]

    return get


_CACHE_VAR = "JAX_COMPILATION_CACHE_DIR"
_OWN_CACHE = "IDB_JAX_TEST_CACHE_OWNER"


def pytest_configure(config):
    # The first process (the xdist controller, or the only one) makes the folder; the workers and
    # any subprocess a test starts inherit the variables and share it. A cache the user set is
    # used as it is.
    if _CACHE_VAR not in os.environ:
        os.environ[_CACHE_VAR] = tempfile.mkdtemp(prefix="idb-jax-test-xla-cache-")
        os.environ[_OWN_CACHE] = str(os.getpid())
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_VAR])
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )


def pytest_unconfigure(config):
    if os.environ.get(_OWN_CACHE) == str(os.getpid()):
        shutil.rmtree(os.environ[_CACHE_VAR], ignore_errors=True)


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` and its bytes, but the run lock's (``idb_jax.runs.LOCK``):
    taking the lock, as a refused resume does first, writes the holder's pid there."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }
