"""Shared settings: small shapes, so that JAX compiles stay cheap on a 2-core CI machine."""

import pytest

from idb_jax import TrainConfig

TINY_ENVS = {
    "grid_world_1d": {"horizon": 12},
    "load_balance": {"num_jobs": 24},
    "load_balance_2": {"num_jobs": 24},
    "abr": {"num_chunks": 24},
}


def tiny_config(env: str = "load_balance_2", **changes) -> TrainConfig:
    base = dict(
        env=env,
        env_kwargs=TINY_ENVS.get(env, {}),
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
