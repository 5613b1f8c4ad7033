"""idb-jax: input-dependent baselines for policy gradients in input-driven environments.

>>> from idb_jax import TrainConfig, train, evaluate
>>> cfg = TrainConfig(env="load_balance", algo="a2c", baseline="meta", seed=0)
>>> result = train(cfg)
>>> scores = evaluate(cfg, result.params, num_inputs=100)
>>> cfg = from_preset("abr", baseline="meta", num_seeds=3)  # an environment's tuned settings
"""

from idb_jax.config import TrainConfig
from idb_jax.evaluate import evaluate
from idb_jax.loop import TrainResult, train
from idb_jax.presets import from_preset
from idb_jax.trainer import Trainer

__all__ = ["TrainConfig", "TrainResult", "Trainer", "evaluate", "from_preset", "train"]
