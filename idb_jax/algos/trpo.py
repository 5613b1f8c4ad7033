"""TRPO (Schulman et al. 2015) as in OpenAI baselines' ``trpo_mpi``: one trust-region step a batch.

The paper's algorithm for the MuJoCo environments (max KL ``delta = 0.01``, GAE off): a
natural-gradient step by conjugate gradient, scaled to the trust region's edge, then a
backtracking line search that keeps the KL within ``delta`` itself (``trpo_mpi`` accepts 1.5
``delta``). docs/CONFIG.md ("TRPO") gives the objective, the step and the two speed settings,
``trpo_fisher_every`` and ``trpo_chunk_steps``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from idb_jax.algos.base import Algorithm, PolicyBatch
from idb_jax.ops import masked_mean


class ValidChunks(NamedTuple):
    """A batch's steps, valid ones first, as ``[chunks, chunk_steps, ...]`` (``batch``);
    ``used``: how many chunks hold a valid step; ``total``: the mask's sum (at least 1), the
    denominator of ``masked_mean``."""

    batch: PolicyBatch
    used: jax.Array
    total: jax.Array


def valid_chunks(batch: PolicyBatch, chunk_steps: int) -> ValidChunks:
    """Gather ``batch``'s valid steps (``mask > 0``) to the front, in order, and cut the flat
    batch into chunks of ``chunk_steps``, padded at the end with masked steps."""
    lead = batch.mask.ndim
    slots = batch.mask.size
    chunks = -(-slots // chunk_steps)
    flat = jax.tree.map(lambda x: x.reshape(slots, *x.shape[lead:]), batch)
    valid = flat.mask > 0
    order = jnp.argsort(~valid, stable=True)

    def cut(x):
        x = jnp.pad(x[order], [(0, chunks * chunk_steps - slots)] + [(0, 0)] * (x.ndim - 1))
        return x.reshape(chunks, chunk_steps, *x.shape[1:])

    used = (jnp.sum(valid) + chunk_steps - 1) // chunk_steps
    return ValidChunks(jax.tree.map(cut, flat), used, jnp.maximum(jnp.sum(flat.mask), 1.0))


def chunk_sum(fn: Callable[[int], Any], used: jax.Array, like: Any) -> Any:
    """``sum_i fn(i)`` over the chunks ``0 <= i < used`` (a loop that runs ``used`` times;
    ``like``: a pytree shaped as ``fn``'s result)."""
    zero = jax.tree.map(jnp.zeros_like, like)
    return jax.lax.fori_loop(0, used, lambda i, acc: jax.tree.map(jnp.add, acc, fn(i)), zero)


def conjugate_gradient(
    matvec: Callable[[jax.Array], jax.Array],
    b: jax.Array,
    iterations: int,
    residual_tol: float = 1e-10,
) -> jax.Array:
    """Solve ``A x = b`` for a symmetric positive-definite ``A`` known only by ``x -> A x``.

    Hestenes-Stiefel conjugate gradient from ``x = 0``, at most ``iterations`` steps, stopping
    once the squared residual ``r^T r`` falls below ``residual_tol`` (as in ``trpo_mpi``).
    """

    def step(carry):
        i, x, r, p, rr = carry
        z = matvec(p)
        alpha = rr / (p @ z)
        x, r = x + alpha * p, r - alpha * z
        rr_new = r @ r
        return i + 1, x, r, r + (rr_new / rr) * p, rr_new

    def running(carry):
        i, *_, rr = carry
        return (i < iterations) & (rr >= residual_tol)

    init = (jnp.int32(0), jnp.zeros_like(b), b, b, b @ b)
    return jax.lax.while_loop(running, step, init)[1]


class TRPO(Algorithm):
    name = "trpo"

    def __init__(self, policy_net: Any, dist: Any, cfg: Any):
        self.policy_net, self.dist = policy_net, dist
        self.max_kl = cfg.trpo_max_kl
        self.cg_iterations = cfg.trpo_cg_iterations
        self.cg_damping = cfg.trpo_cg_damping
        self.backtrack_steps = cfg.trpo_backtrack_steps
        self.backtrack_ratio = cfg.trpo_backtrack_ratio
        self.fisher_every = cfg.trpo_fisher_every
        self.chunk_steps = cfg.trpo_chunk_steps

    def init(self, policy_params: Any) -> None:
        return None

    def surrogate_and_kl(
        self, params: Any, old_out: jax.Array, batch: PolicyBatch
    ) -> tuple[jax.Array, jax.Array]:
        """``L(theta)`` and the mean ``KL(pi_old || pi_theta)`` over the valid steps."""
        out = self.policy_net.apply(params, batch.obs)
        ratio = jnp.exp(self.dist.log_prob(out, batch.action) - batch.log_prob)
        surrogate = masked_mean(ratio * batch.advantage, batch.mask)
        return surrogate, masked_mean(self.dist.kl(old_out, out), batch.mask)

    def fisher_steps(self, batch: PolicyBatch) -> PolicyBatch:
        """The steps the Fisher-vector products average over, ``[ceil(slots / every)]``: the
        valid steps first, in order (all of them if they fit, else evenly spaced ones), then
        masked padding."""
        lead = batch.mask.ndim
        slots = batch.mask.size
        size = -(-slots // self.fisher_every)
        flat = jax.tree.map(lambda x: x.reshape(slots, *x.shape[lead:]), batch)
        valid = flat.mask > 0
        count = jnp.sum(valid)
        # the valid slots in order, then the rest (a stable sort on "not valid")
        order = jnp.argsort(~valid, stable=True)
        position = jnp.arange(size)
        spaced = jnp.floor(position * (count / size)).astype(jnp.int32)
        index = order[jnp.where(count > size, spaced, position)]
        subset = jax.tree.map(lambda x: x[index], flat)
        return subset._replace(mask=jnp.where(position < count, subset.mask, 0.0))

    def fisher_vector_product(
        self, policy_params: Any, batch: PolicyBatch
    ) -> Callable[[jax.Array], jax.Array]:
        """``v -> (F + damping I) v`` on flat parameter vectors, ``F`` the Hessian of the mean KL
        at ``policy_params`` (forward-over-reverse, linearized once for all CG iterations)."""
        flat, unravel = ravel_pytree(policy_params)
        old_out = jax.lax.stop_gradient(self.policy_net.apply(policy_params, batch.obs))
        kl_grad = jax.grad(lambda f: self.surrogate_and_kl(unravel(f), old_out, batch)[1])
        _, hessian_vector_product = jax.linearize(kl_grad, flat)
        return lambda v: hessian_vector_product(v) + self.cg_damping * v

    def chunked_passes(self, policy_params: Any, batch: PolicyBatch):
        """The update's passes over ``batch`` through its valid steps only, in chunks of
        ``chunk_steps``: ``(losses, value_and_grad, fvp, entropy)`` as ``update`` uses them."""
        flat, unravel = ravel_pytree(policy_params)
        apply = self.policy_net.apply
        steps = valid_chunks(batch, self.chunk_steps)
        fisher = valid_chunks(self.fisher_steps(batch), self.chunk_steps)
        part = lambda chunks, i: jax.tree.map(lambda x: x[i], chunks.batch)
        old = lambda b: jax.lax.stop_gradient(apply(policy_params, b.obs))

        def sums(f, i):
            b = part(steps, i)
            old_out, out = old(b), apply(unravel(f), b.obs)
            ratio = jnp.exp(self.dist.log_prob(out, b.action) - b.log_prob)
            return jnp.sum(ratio * b.advantage * b.mask), jnp.sum(
                self.dist.kl(old_out, out) * b.mask
            )

        zeros = (jnp.zeros(()), jnp.zeros(()))
        losses = lambda f: tuple(
            x / steps.total for x in chunk_sum(lambda i: sums(f, i), steps.used, zeros)
        )

        def value_and_grad(f):
            total = chunk_sum(
                lambda i: jax.value_and_grad(lambda g: sums(g, i)[0])(f), steps.used, (zeros[0], f)
            )
            return jax.tree.map(lambda x: x / steps.total, total)

        def fvp(v):
            def hvp(i):
                b = part(fisher, i)
                old_out = old(b)
                kl = lambda g: jnp.sum(self.dist.kl(old_out, apply(unravel(g), b.obs)) * b.mask)
                return jax.jvp(jax.grad(kl), (flat,), (v,))[1]

            return chunk_sum(hvp, fisher.used, v) / fisher.total + self.cg_damping * v

        def entropy():
            def chunk(i):
                b = part(steps, i)
                return jnp.sum(self.dist.entropy(old(b)) * b.mask)

            return chunk_sum(chunk, steps.used, zeros[0]) / steps.total

        return losses, value_and_grad, fvp, entropy

    def update(self, policy_params, algo_state, batch: PolicyBatch, iteration):
        flat, unravel = ravel_pytree(policy_params)
        if self.chunk_steps is None:
            old_out = jax.lax.stop_gradient(self.policy_net.apply(policy_params, batch.obs))
            losses = lambda f: self.surrogate_and_kl(unravel(f), old_out, batch)
            value_and_grad = jax.value_and_grad(lambda f: losses(f)[0])
            fvp = self.fisher_vector_product(policy_params, self.fisher_steps(batch))
            entropy = lambda: masked_mean(self.dist.entropy(old_out), batch.mask)
        else:
            losses, value_and_grad, fvp, entropy = self.chunked_passes(policy_params, batch)
        surrogate_old, grad = value_and_grad(flat)
        direction = conjugate_gradient(fvp, grad, self.cg_iterations)
        shs = direction @ fvp(direction)
        # s = 0 (a zero gradient) gives shs = 0: a zero step, which the line search rejects.
        full_step = direction * jnp.sqrt(2 * self.max_kl / jnp.maximum(shs, jnp.finfo(shs).tiny))

        def try_step(carry):
            i, _, _, _ = carry
            surrogate, kl = losses(flat + self.backtrack_ratio**i * full_step)
            improvement = surrogate - surrogate_old
            ok = jnp.isfinite(surrogate) & jnp.isfinite(kl) & (kl <= self.max_kl)
            return i + 1, ok & (improvement > 0), improvement, kl

        def searching(carry):
            i, accepted, _, _ = carry
            return (i < self.backtrack_steps) & ~accepted

        zero = jnp.zeros((), flat.dtype)
        tries, accepted, improvement, kl = jax.lax.while_loop(
            searching, try_step, (jnp.int32(0), jnp.bool_(False), zero, zero)
        )
        fraction = jnp.where(accepted, self.backtrack_ratio ** (tries - 1), 0.0)
        new_flat = jnp.where(accepted, flat + fraction * full_step, flat)
        improvement = jnp.where(accepted, improvement, 0.0)
        metrics = {
            "policy_loss": -(surrogate_old + improvement),
            "entropy": entropy(),
            "kl": jnp.where(accepted, kl, 0.0),
            "surrogate_improvement": improvement,
            "expected_improvement": grad @ full_step,
            "step_accepted": accepted.astype(flat.dtype),
            "step_fraction": fraction,
            "line_search_tries": tries.astype(flat.dtype),
            "grad_norm": jnp.linalg.norm(grad),
        }
        return unravel(new_flat), algo_state, metrics
