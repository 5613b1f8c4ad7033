"""Theorem 1 on every discrete env (and on one MJX env, manual): no baseline biases the policy
gradient; a baseline that reads the rollout's own return does. The trainer's batches are the
session's (fixture ``collected``, ``tests/conftest.py``: grid_world_1d's also serve
``test_baselines``), and every env's batches run, padded to one common shape (``PAD``), through
one compiled scan per baseline (``theorem_scan``).
"""

import functools

import jax
import numpy as np
import pytest

from idb_jax.baselines import BaselineBatch, EnvSpec, make_baseline
from idb_jax.baselines.group import leave_one_out_mean
from tests.baselines_helpers import (
    BASELINES,
    MAX_Z,
    NUM_FIT,
    SLOW_MARKED_THEOREM_ENVS,
    SLOW_THEOREM_ENVS,
    THEOREM_SAMPLES,
    Collected,
    K,
    N,
    compiled_init,
    config,
)

# --- 7. Theorem 1: E[sum_t grad log pi(a_t | s_t) b_t] = 0, on every discrete env -------------
# The setting. On each discrete env (tiny sizes, n=2 inputs x k=4 rollouts) and on walker2d_wind
# (24-step episodes, Gaussian policy; slow), one fixed random policy (``fixed_random_policy``); each
# sample is one batch of the trainer (``trainer_batch``), reduced to its projections sum_t (d/de log
# pi(a_t | s_t; theta + e v)) b_t on 4 fixed directions v of the policy parameters: the policy
# gradient (estimated on pilot batches of its own) and 3 Gaussian ones. The baseline learns as in
# training: the values of batch s come from ``fit`` with the state fitted on batches < s, which are
# independent of batch s's actions given its inputs, so each term has conditional mean 0 (a
# martingale difference sequence) and the usual standard error of the mean applies. The first
# NUM_FIT batches only fit the baseline, so that it is not trivial.
# One compile per baseline. Every env's batches are zero-padded to PAD, the largest of these
# shapes (abr's 25 observations, load balancing's 2 input features, 24 steps): padded steps
# have mask 0 and padded observation and feature columns are always 0, so they change what a
# baseline computes at the real steps only by the input sizes of its networks.
# How many samples. The z-score of a fixed bias grows as sqrt(samples). Measured with these
# keys, the leaking control b_t = G_t (the rollout's own return-to-go, whose mean projection
# is the policy gradient itself) lands, on the gradient direction, 53 standard errors from 0
# on grid_world_1d at 512 batches, 15 on load_balance at 1024, 27 on abr at 512 and 12 on
# load_balance_2 at 4096 (two identical servers and Pareto job sizes of infinite variance
# make its return mostly input noise and its gradient small: it needs the most batches,
# which are cheap, compiling being the cost), and about 35 on walker2d_wind at 256; every
# count detects the control by a margin of 2 MAX_Z or more. The group baseline plus a quarter
# of G_t lands 12 away on grid_world_1d (checked), 4 to 6 on the others. An unbiased baseline
# crosses 4 standard errors on one of the 4 projections with probability about 2.5e-4 (the
# legitimate ones stay within 1.7 here, 2.3 on walker2d_wind); the keys are fixed, so the
# outcome is deterministic.
# The other MJX envs are left out for their compile cost (the walker itself is a manual test,
# outside CI): the continuous code path they would add (Gaussian policy, early ends in masks)
# is walker's.
THEOREM_ENVS = list(THEOREM_SAMPLES)


PAD = EnvSpec(obs_size=25, input_feature_size=2, episode_length=24)


CHUNK = 32  # batches per call of the compiled scan; divides NUM_FIT and every sample count


def z_scores(samples):
    samples = np.asarray(samples, np.float64)
    return samples.mean(0) / (samples.std(0, ddof=1) / np.sqrt(len(samples)))


def projections(scores, values):
    """``sum_t score_t b_t`` per batch and direction, ``[S, D]``."""
    return np.sum(np.asarray(scores) * np.asarray(values)[:, None], axis=(2, 3, 4))


def padded(batches: BaselineBatch, spec: EnvSpec) -> BaselineBatch:
    """Batches ``[C, n, k, T, ...]`` of an env zero-padded to PAD (mask 0 at padded steps)."""
    steps = PAD.episode_length - spec.episode_length

    def pad(x, time_axis, columns=0):
        widths = [(0, 0)] * x.ndim
        widths[time_axis] = (0, steps)
        if columns:
            widths[-1] = (0, columns)
        return np.pad(x, widths)

    return batches._replace(
        obs=pad(batches.obs, 3, PAD.obs_size - spec.obs_size),
        returns=pad(batches.returns, 3),
        mask=pad(batches.mask, 3),
        input_features=pad(
            batches.input_features, 2, PAD.input_feature_size - spec.input_feature_size
        ),
    )


@functools.cache
def theorem_scan(name):
    """``config(name)``'s baseline and ``fit`` scanned over CHUNK batches,
    compiled once (at PAD) for every env."""
    baseline = make_baseline(config(name))

    def run(state, batches):
        def body(state, batch):
            values, state, _ = baseline.fit(state, batch)
            return state, values

        return jax.lax.scan(body, state, batches)

    return baseline, jax.jit(run)


def trainer_values(name, data: Collected) -> np.ndarray:
    """The values the trainer's sequence of ``fit`` gives every batch of
    ``data``, ``[S, n, k, T]``."""
    baseline, run = theorem_scan(name)
    state = compiled_init(baseline, 21, PAD)
    num = len(data.scores)
    values = []
    for start in range(0, num, CHUNK):
        chunk = jax.tree.map(lambda x, s=start: x[s : s + CHUNK], data.batches)
        state, v = run(state, padded(chunk, data.spec))
        values.append(np.asarray(v))
    return np.concatenate(values)[..., : data.spec.episode_length]


@pytest.mark.parametrize(
    "env",
    [
        pytest.param(
            e,
            marks=pytest.mark.manual
            if e in SLOW_THEOREM_ENVS
            else pytest.mark.slow
            if e in SLOW_MARKED_THEOREM_ENVS
            else (),
        )
        for e in THEOREM_ENVS
    ],
)
def test_no_baseline_biases_the_policy_gradient(collected, env):
    """Theorem 1 on ``env``: for every baseline, over the batches, the mean of
    sum_t score_t b_t is within MAX_Z standard errors of 0 on every direction, for the values
    the trainer would use; while the negative control, b_t = G_t (the rollout's own
    return-to-go, which depends on its own actions from t on; its mean projection is the
    policy gradient), lands far outside, so the check has the power to fail here.

    One test per env, not per (env, baseline): under pytest-xdist each env's batches are then
    collected (and compiled) by one worker only."""
    data = collected(env)
    scores = data.scores[NUM_FIT:]
    returns, mask = data.batches.returns[NUM_FIT:], data.batches.mask[NUM_FIT:]
    z = z_scores(projections(scores, returns))
    assert abs(z[0]) > 2 * MAX_Z, z  # with a margin, on the policy-gradient direction
    if env == "grid_world_1d":
        # a legitimate baseline (group) plus a quarter of the rollout's own G_t is detected too
        partial = jax.vmap(leave_one_out_mean)(returns) + 0.25 * returns
        z_partial = z_scores(projections(scores, partial))
        assert np.any(np.abs(z_partial) > MAX_Z), z_partial

    failures = []
    for name in BASELINES:
        values = trainer_values(name, data)[NUM_FIT:]
        assert (
            values.shape == returns.shape == (THEOREM_SAMPLES[env], N, K, data.spec.episode_length)
        )
        if not np.all(np.isfinite(values)):
            failures.append(f"{name}: non-finite values")
            continue
        z = z_scores(projections(scores, values))
        if not np.all(np.abs(z) < MAX_Z):
            failures.append(f"{name}: biased, z = {z}")
        if name != "state" and env not in SLOW_THEOREM_ENVS:
            # not trivial: an input-dependent baseline explains a good part of the return (the
            # state baseline need not: on grid_world_1d, E[G_t | s_t] hardly depends on s_t;
            # nor need any on walker2d_wind, whose return 24 steps of wind hardly move)
            mean = np.sum(mask * returns) / np.sum(mask)
            explained = 1.0 - np.sum(mask * (returns - values) ** 2) / np.sum(
                mask * (returns - mean) ** 2
            )
            if explained <= 0.1:
                failures.append(f"{name}: trivial, explains {explained:.3f} of the variance")
    assert not failures, failures
