"""Environment steps per second of the MJX environments, next to a bare MJX step of the same
standard model with the same frame skip (the cost of the physics alone).

B parallel rollouts of T decisions with uniform random actions, under one ``lax.scan``;
compiled and run once, then the best of two timed runs. Several batch sizes give one table,
one column per batch size (each compiles its own program).

    python benchmarks/mjx_env_throughput.py --batch 4096 --steps 100
    python benchmarks/mjx_env_throughput.py --envs walker2d_wind --bare walker2d.xml:4 --json
    python benchmarks/mjx_env_throughput.py --envs arm7dof_tracking walker2d_wind --bare \
        --batch 1 16 256 --steps 20
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

if not __package__:  # run by path: the repository root on sys.path
    import _bootstrap  # noqa: F401

import envs
from benchmarks.timing import compile_then_time
from envs.mjx import physics


def best_time(fn, *args) -> tuple[float, float]:
    """The best of two timed calls, and the first call's time (compiling)."""
    timing = compile_then_time(fn, *args, repeats=2)
    return timing.best, timing.compile_s


def bench_env(name: str, batch: int, steps: int) -> dict:
    env = envs.make(name)
    params = env.default_params
    keys = jax.random.split(jax.random.key(0), batch)
    z = jax.jit(jax.vmap(env.sample_inputs, in_axes=(0, None)))(keys, params)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None, 0)))(keys, params, z)
    size = env.action_size(params)
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    @jax.jit
    def run(state, key):
        def body(carry, k):
            state, ret = carry
            action = jax.random.uniform(k, (batch, size), minval=-1, maxval=1)
            _, state, reward, _, _ = step(keys, state, action, params)
            return (state, ret + reward), None

        return jax.lax.scan(body, (state, jnp.zeros(batch)), jax.random.split(key, steps))[0]

    seconds, first = best_time(run, state, jax.random.key(1))
    return {"steps_per_s": batch * steps / seconds, "compile_and_first_run_s": first}


def bench_bare(xml: str, frame_skip: int, batch: int, steps: int) -> dict:
    mj, model = physics.load_model(physics.brax_asset(xml))
    qpos = jnp.tile(jnp.asarray(mj.qpos0, jnp.float32), (batch, 1))
    data = jax.vmap(lambda q: physics.init_data(model, q, jnp.zeros(mj.nv)))(qpos)

    @jax.jit
    def run(data, key):
        def body(d, k):
            a = jax.random.uniform(k, (batch, mj.nu), minval=-1, maxval=1)
            return jax.vmap(lambda d, a: physics.simulate(model, d, a, frame_skip))(d, a), None

        return jax.lax.scan(body, data, jax.random.split(key, steps))[0]

    seconds, first = best_time(run, data, jax.random.key(1))
    return {"steps_per_s": batch * steps / seconds, "compile_and_first_run_s": first}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument(
        "--envs", nargs="+", default=["walker2d_wind", "halfcheetah_tiles", "arm7dof_tracking"]
    )
    parser.add_argument(
        "--bare",
        nargs="*",
        default=["walker2d.xml:4", "half_cheetah.xml:5"],
        help="Brax model XML:frame_skip to time as a bare MJX step",
    )
    parser.add_argument(
        "--batch", type=int, nargs="+", default=[4096], help="one or more batch sizes"
    )
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = [
        (name, "env steps/s", lambda b, name=name: bench_env(name, b, args.steps))
        for name in args.envs
    ]
    for spec in args.bare:
        xml, frame_skip = spec.split(":")
        rows.append(
            (
                f"bare:{xml}",
                "steps/s",
                lambda b, xml=xml, k=int(frame_skip): bench_bare(xml, k, b, args.steps),
            )
        )
    print(f"{'':26}" + "".join(f"{f'batch {b}':>14}" for b in args.batch), flush=True)
    results = {}
    for label, unit, bench in rows:
        results[label] = {}
        print(f"{label:26}", end="", flush=True)
        for b in args.batch:
            results[label][str(b)] = bench(b)
            print(f"{results[label][str(b)]['steps_per_s']:14,.0f}", end="", flush=True)
        print(f"  {unit}", flush=True)
    out = {
        "device": jax.devices()[0].device_kind,
        "steps": args.steps,
        "batches": args.batch,
        "results": results,  # label -> batch size (a string) -> measurements
    }
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
