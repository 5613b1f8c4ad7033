"""Figure 2c's diagnosis: what one decision is worth on ``load_balance_2``, against the entropy
bonus that A2C adds.

For a two-action softmax with logit gap ``d``, A2C's loss ``-mean[log pi * A] - beta * mean[H]``
has its fixed point, state by state, at ``d = (Q(s, 1) - Q(s, 2)) / beta``: the policy
gradient pushes ``d`` by ``p (1 - p) dQ`` and the entropy bonus pulls it back by
``beta p (1 - p) d``. So a trained policy can be no sharper than ``sigmoid(dQ / beta)``, with
``Q`` in the trainer's units (rewards divided by ``reward_scale``, discounted by ``gamma``).

This script measures ``dQ`` on states that a behaviour policy visits. It samples a state (a job
sequence and a decision ``t``), replaces the jobs after ``t`` by ``--futures`` fresh draws (the
input is i.i.d., so these are draws of the future given the state), and for each draw plays
server 1 and server 2 at ``t`` and then the behaviour policy, with the same random numbers
(paired). ``dQ(s)`` is the mean paired difference; its noise is reported too, and so is the
return's spread in total (what ``V(s)`` leaves) and at a fixed input, replayed with other random
numbers (what the best input-dependent baseline ``b(s, z)`` leaves). Then, for each
entropy weight, the share of states whose entropy-limited probability leaves [0.4, 0.6].

    python benchmarks/action_gap.py --states 512 --futures 16 --json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from envs import heuristics  # noqa: E402

BETAS = (1.0, 0.1, 0.01, 0.0082, 0.001)  # the paper's start and end; 0.0082: ours at 2,000 it


def splice(prefix, suffix, t):
    """The jobs ``<= t`` of ``prefix`` followed by those of ``suffix`` after ``t``, with the
    suffix's gaps (so its arrivals continue from the prefix's job ``t``)."""
    j = jnp.arange(prefix.arrival_time.shape[0])
    shifted = prefix.arrival_time[t] + (suffix.arrival_time - suffix.arrival_time[t])
    arrival = jnp.where(j <= t, prefix.arrival_time, shifted)
    size = jnp.where(j <= t, prefix.job_size, suffix.job_size)
    return type(prefix)(arrival, size)


def return_from(env, params, behaviour, inputs, t, action_t, key, gamma, scale):
    """The discounted return-to-go from decision ``t`` (in the trainer's units) when ``t``
    plays ``action_t`` and every other decision ``behaviour``; also the work at each server
    and the job size at ``t``."""
    obs, state = env.reset(key, params, inputs)

    def body(carry, j):
        obs, state, g, seen = carry
        k = jax.random.fold_in(key, j)
        a = jnp.where(j == t, action_t, behaviour(k, obs, state, params))
        seen = jnp.where(j == t, obs, seen)
        obs, state, r, _, _ = env.step(k, state, a, params)
        g = g + jnp.where(j >= t, gamma ** (j - t) * r / scale, 0.0)
        return (obs, state, g, seen), None

    init = (obs, state, jnp.float32(0.0), jnp.zeros_like(obs))
    (_, _, g, seen), _ = jax.lax.scan(body, init, jnp.arange(params.num_jobs))
    return g, seen


def measure(policy: str, states: int, futures: int, seed: int, gamma: float, t_range, **env_kwargs):
    env = envs.make("load_balance_2", **env_kwargs)
    params = env.default_params
    behaviour = heuristics.LOAD_BALANCE[policy]
    scale = env.reward_scale(params)

    def one_state(key):
        k_z, k_t, k_f, k_run = jax.random.split(key, 4)
        z = env.sample_inputs(k_z, params)
        t = jax.random.randint(k_t, (), *t_range)

        def one_future(k):
            k_s, k_r, k_again = jax.random.split(k, 3)
            inputs = splice(z, env.sample_inputs(k_s, params), t)
            g1, seen = return_from(env, params, behaviour, inputs, t, 0, k_r, gamma, scale)
            g2, _ = return_from(env, params, behaviour, inputs, t, 1, k_r, gamma, scale)
            # the same input and action, other random numbers after t: the policy's own noise
            again, _ = return_from(env, params, behaviour, inputs, t, 0, k_again, gamma, scale)
            return g1 - g2, g1, g1 - again, seen

        diff, g1, redo, seen = jax.vmap(one_future)(jax.random.split(k_f, futures))
        return diff, g1, redo, seen[0]

    keys = jax.random.split(jax.random.key(seed), states)
    diff, g1, redo, seen = map(np.asarray, jax.jit(jax.vmap(one_state))(keys))
    dq = diff.mean(1)
    total_std = g1.std(1, ddof=1)  # over futures and random numbers: what V(s) leaves
    within_std = np.sqrt(np.mean(redo**2, 1) / 2)  # at a fixed input: what b(s, z) leaves
    stochastic = within_std > 0
    stderr = diff.std(1, ddof=1) / np.sqrt(futures)
    abs_q = np.quantile(np.abs(dq), [0.5, 0.9, 0.99]).tolist()
    # least work left's choice, where the servers' work differs: +1 for server 1
    lwl = np.sign(seen[:, 2] - seen[:, 1])
    differs = lwl != 0
    out = {
        "behaviour": policy,
        "states": states,
        "futures": futures,
        "reward_scale": scale,
        "gamma": gamma,
        "decision_range": list(t_range),
        "abs_dq_median_p90_p99": abs_q,
        "dq_stderr_median": float(np.median(stderr)),
        "return_std_median": float(np.median(total_std)),
        # None for a deterministic behaviour: replayed, it returns the same return
        "return_std_within_input_median": _median_or_none(within_std, stochastic),
        "variance_ratio_total_over_within_median": _median_or_none(
            total_std**2 / np.where(stochastic, within_std, 1.0) ** 2, stochastic
        ),
        "abs_dq_over_within_std_median": _median_or_none(
            np.abs(dq) / np.where(stochastic, within_std, 1.0), stochastic
        ),
        "dq_agrees_with_least_work_left": float(np.mean(np.sign(dq[differs]) == lwl[differs])),
        "states_with_unequal_work": int(differs.sum()),
        "entropy_limited": {},
    }
    for beta in BETAS:
        p = 0.5 * (1.0 + np.tanh(dq / (2.0 * beta)))  # sigmoid, without overflow
        out["entropy_limited"][str(beta)] = {
            "share_outside_0.4_0.6": float(np.mean((p < 0.4) | (p > 0.6))),
            "p_server1_p1_p99": np.quantile(p, [0.01, 0.99]).round(4).tolist(),
            "median_abs_p_minus_half": float(np.median(np.abs(p - 0.5))),
        }
    return out


def _median_or_none(x, where):
    return float(np.median(x[where])) if where.any() else None


def _g(x) -> str:
    return "n/a (deterministic)" if x is None else f"{x:.4g}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--behaviour", nargs="+", default=["uniform_random", "least_work_left"])
    ap.add_argument("--states", type=int, default=512)
    ap.add_argument("--futures", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gamma", type=float, default=0.995, help="the preset's")
    ap.add_argument("--decisions", type=int, nargs=2, default=(50, 400), metavar=("LO", "HI"))
    ap.add_argument("--out", type=Path)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    for name in args.behaviour:
        if name not in heuristics.LOAD_BALANCE:
            ap.error(f"--behaviour {name!r}: one of {sorted(heuristics.LOAD_BALANCE)}")
    if args.futures < 2 or args.states < 1:
        ap.error("--futures must be >= 2 (the noise needs two) and --states >= 1")
    rows = [
        measure(b, args.states, args.futures, args.seed, args.gamma, tuple(args.decisions))
        for b in args.behaviour
    ]
    for r in rows:
        q50, q90, q99 = r["abs_dq_median_p90_p99"]
        print(
            f"{r['behaviour']}: |dQ| median {q50:.4g}, p90 {q90:.4g}, p99 {q99:.4g} (stderr "
            f"{r['dq_stderr_median']:.3g}); sign agrees with least-work-left on "
            f"{r['dq_agrees_with_least_work_left']:.0%}\n  a return's std "
            f"{r['return_std_median']:.4g}, at a fixed input "
            f"{_g(r['return_std_within_input_median'])} (variance ratio "
            f"{_g(r['variance_ratio_total_over_within_median'])}); |dQ| / that std "
            f"{_g(r['abs_dq_over_within_std_median'])}"
        )
        for beta, e in r["entropy_limited"].items():
            print(
                f"  beta {beta:>7}: P(server 1) <= sigmoid(dQ/beta): outside [0.4, 0.6] on "
                f"{e['share_outside_0.4_0.6']:.0%} of states, 1-99 % range {e['p_server1_p1_p99']}"
            )
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
