"""Test reward on unseen input sequences, for a learned policy and every heuristic: the host API.

The test inputs come from ``cfg.test_seed`` through a stream that training never draws from
(``test_key``, ``idb_jax.keys``), or from the environment's held-out set where it has one;
each test input is rolled out once (``Trainer.test_trajectories``, which calls
``idb_jax.rollout.rollout_test_inputs``), with the same keys for every policy, so the scores
are paired.

- ``heuristic_test_returns(trainer, test_inputs)``: every heuristic's, ``{name: returns}``;
- ``evaluate(cfg, params)``: a trained policy's and the heuristics' scores, a ``Scores`` table;
  ``check_params(trainer, params)``, which it calls first, refuses parameters of another
  config (``expected_params`` are the trainer's own, traced from its init).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import heuristics as env_heuristics
from idb_jax.config import TrainConfig
from idb_jax.normalization import Identity, RunningStats
from idb_jax.ops import first_nonfinite
from idb_jax.rollout import episode_returns
from idb_jax.trainer import Trainer


def selected_heuristics(cfg: TrainConfig) -> dict[str, env_heuristics.HeuristicPolicy]:
    """The heuristics of ``cfg.env`` that ``cfg.heuristics`` selects, by name."""
    every = env_heuristics.for_env(cfg.env)
    if cfg.heuristics == "none":
        return {}
    if cfg.heuristics == "deployable":
        return {k: h for k, h in every.items() if not env_heuristics.is_oracle(h)}
    return every


def heuristic_test_returns(trainer: Trainer, test_inputs: Any) -> dict[str, np.ndarray]:
    """``{heuristic: its test returns}`` for the heuristics of the trainer's environment that
    its config's ``heuristics`` selects (all, the deployable ones: no oracle, or none)."""
    out = {}
    for name, h in selected_heuristics(trainer.cfg).items():
        policy = lambda z, h=h: episode_returns(
            trainer.test_trajectories(trainer.heuristic_policy(h), z)
        )
        out[name] = np.asarray(jax.jit(policy)(test_inputs))
    return out


def gap(mean: float, reference: float | None) -> str:
    """How much higher ``mean`` is than ``reference``, in percent of ``|reference|``."""
    return f"{100 * (mean - reference) / abs(reference):+.1f}%" if reference else "-"


class Scores(dict):
    """``{name: {"mean", "std", "returns", "heuristic"}}`` for the policy and each heuristic, a
    plain dict that prints as a short table: mean and std over the test inputs, and each row's
    gap to the best heuristic in percent of its magnitude (higher reward is better).

    The gap is to the best row whose ``"heuristic"`` is true, so that several policies' rows
    (``Scores({**a, "state": b["policy"]})``) are never taken for heuristics; a row without
    the flag counts as a heuristic unless it is named ``"policy"``. A row with ``"oracle"``
    true (a heuristic that reads the future inputs, ``envs.heuristics.is_oracle``) is printed
    with "(oracle)" after its name and never counts as the best heuristic: it is an upper
    reference, and its own gap says how far above the best real heuristic it is.
    ``test_set``, when set, names the test inputs in the table's first line."""

    test_set: str | None = None

    def __repr__(self) -> str:
        rows = sorted(self.items(), key=lambda item: -item[1]["mean"])
        best = max(
            (
                v["mean"]
                for k, v in self.items()
                if v.get("heuristic", k != "policy") and not v.get("oracle", False)
            ),
            default=None,
        )
        label = lambda k, v: f"{k} (oracle)" if v.get("oracle", False) else k
        width = max((len(label(k, v)) for k, v in self.items()), default=0)
        n = len(next(iter(self.values()))["returns"]) if self else 0
        where = f" ({self.test_set})" if self.test_set else ""
        lines = [f"test reward on {n} unseen inputs{where} (higher is better):"]
        lines.append(f"  {'':{width}}  {'mean':>14}  {'std':>12}  {'vs best heuristic':>17}")
        for name, v in rows:
            lines.append(
                f"  {label(name, v):{width}}  {v['mean']:14.1f}  {v['std']:12.1f}  "
                f"{gap(v['mean'], best):>17}"
            )
        return "\n".join(lines)

    __str__ = __repr__


def expected_params(trainer: Trainer) -> tuple[Any, Any]:
    """``(policy_params, obs_stats)`` as ``jax.ShapeDtypeStruct`` leaves: what the trainer's
    policy network and observation statistics are (its own init, traced, never run)."""
    size = trainer.spec.obs_size

    def init():
        params = trainer.policy_net.init(jax.random.key(0), jnp.zeros((size,)))
        stats = RunningStats.create(size) if trainer.cfg.normalize_observations else Identity()
        return params, stats

    return jax.eval_shape(init)


def _arrays(tree: Any, name: str) -> dict[str, tuple[int, ...]]:
    """``{path: shape}`` of the leaves of ``tree``, each path after ``name``."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {name + jax.tree_util.keystr(path): tuple(np.shape(x)) for path, x in leaves}


def _listed(arrays: dict[str, tuple[int, ...]], most: int = 4) -> str:
    items = [f"{path} {shape}" for path, shape in arrays.items()]
    more = f" and {len(items) - most} more" if len(items) > most else ""
    return ", ".join(items[:most]) + more if items else "no arrays"


def check_params(trainer: Trainer, params: Any) -> None:
    """Raise a ``ValueError`` saying what was expected and what was given unless ``params`` is
    ``(policy_params, obs_stats)`` with the tree structure and the shapes of the trainer's
    own (``expected_params``): the parameters of one member of a run of this config."""
    cfg = trainer.cfg
    this = (
        f"this config's policy ({cfg.env}, {trainer.spec.obs_size} observations, hidden_sizes "
        f"{cfg.hidden_sizes}, normalize_observations={cfg.normalize_observations})"
    )
    if not isinstance(params, tuple | list) or len(params) != 2:
        given = f"a {type(params).__name__}" if params is not None else "None"
        if isinstance(params, tuple) and hasattr(params, "params"):
            given += " (pass its .params)"
        raise ValueError(
            f"evaluate: params must be (policy_params, obs_stats), as TrainResult.params of a "
            f"run of one seed gives them (or idb_jax.plot.restore_policy); got {given}"
        )
    expected = expected_params(trainer)
    for name, want, got in zip(("policy_params", "obs_stats"), expected, params, strict=True):
        want_arrays, got_arrays = _arrays(want, name), _arrays(got, name)
        if jax.tree.structure(want) != jax.tree.structure(got):
            missing = {k: v for k, v in want_arrays.items() if k not in got_arrays}
            extra = {k: v for k, v in got_arrays.items() if k not in want_arrays}
            differ = [f"lack {_listed(missing)}"] if missing else []
            differ += [f"hold {_listed(extra)}, which it has not"] if extra else []
            raise ValueError(
                f"evaluate: {name} is not what {this} takes: the params given "
                f"{' and '.join(differ) or 'are another kind of tree'} (the params of another "
                f"config: another env, hidden_sizes or normalize_observations?)"
            )
        pairs = [(p, want_arrays[p], got_arrays[p]) for p in want_arrays]
        leading = {g[0] for _, w, g in pairs if len(g) == len(w) + 1 and g[1:] == w}
        if pairs and len(leading) == 1 and all(len(g) == len(w) + 1 for _, w, g in pairs):
            n = leading.pop()
            raise ValueError(
                f"evaluate: params hold {n} members, one per seed (or sweep setting): every "
                f"array has a leading axis of {n} (e.g. {pairs[0][0]} {pairs[0][2]}, where "
                f"{this} takes {pairs[0][1]}). Evaluate one member, e.g. "
                f"jax.tree.map(lambda x: x[0], params)"
            )
        for path, w, g in pairs:
            if w != g:
                raise ValueError(
                    f"evaluate: {path} has shape {g}, but {this} takes {w}: the params of "
                    f"another env (its observation or action sizes) or other hidden_sizes?"
                )


def evaluate(
    cfg: TrainConfig,
    params: Any,
    num_inputs: int | None = None,
    heuristics: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> Scores:
    """Mean and standard deviation of the test return of ``params`` and of the heuristics.

    ``params`` is ``TrainResult.params`` of a single-seed run: ``(policy_params, obs_stats)``.
    ``env_kwargs`` change the environment's parameters for the test alone (on top of
    ``cfg.env_kwargs``), e.g. ``{"test_trace_dir": "traces/fcc"}`` to test an ``abr`` policy
    on another trace set.
    Returns ``{"policy": {"mean": ..., "std": ..., "returns": [...]}, heuristic: {...}}``, a
    dict that prints as a table (``Scores``; an oracle heuristic is flagged ``"oracle"`` and
    left out of the best heuristic). The heuristics are those ``cfg.heuristics`` selects
    (``heuristics=False``: none). Parameters that are not this config's policy's (another
    env or network size, several seeds' stacked, None: ``check_params``) or that hold NaN or
    inf are refused with a ``ValueError`` saying what is wrong, before any rollout.
    """
    cfg = cfg if num_inputs is None else cfg.replace(num_test_inputs=num_inputs)
    if env_kwargs:
        cfg = cfg.replace(env_kwargs={**cfg.env_kwargs, **env_kwargs})
    trainer = Trainer(cfg)
    check_params(trainer, params)
    policy_params, obs_stats = params
    for part, tree in (("policy_params", policy_params), ("obs_stats", obs_stats)):
        bad = first_nonfinite(tree, part)
        if bad is not None:
            raise ValueError(
                f"evaluate: params ({part}) hold NaN or inf at {bad}: a policy with "
                f"non-finite parameters has no meaningful score (it diverged, or was saved "
                f"broken); evaluate the parameters of a checkpoint from before it diverged"
            )
    test_inputs = trainer.test_inputs()
    run = jax.jit(
        lambda p, s, z: episode_returns(
            trainer.test_trajectories(trainer.policy(p, s, cfg.eval_mode), z)
        )
    )
    scores = {"policy": np.asarray(run(policy_params, obs_stats, test_inputs))}
    if heuristics:
        scores.update(heuristic_test_returns(trainer, test_inputs))
    oracles = env_heuristics.oracles(cfg.env)
    table = Scores(
        (
            name,
            {
                "mean": float(r.mean()),
                "std": float(r.std()),
                "returns": r.tolist(),
                "heuristic": name != "policy",
                "oracle": name in oracles,
            },
        )
        for name, r in scores.items()
    )
    table.test_set = trainer.env.describe_test_set(trainer.env_params, len(scores["policy"]))
    return table


__all__ = [
    "Scores",
    "check_params",
    "evaluate",
    "expected_params",
    "gap",
    "selected_heuristics",
    "heuristic_test_returns",
]
