"""Environment steps per second of the MuJoCo environments on each physics backend, side by
side: MuJoCo's C engine (``physics="c"``, the CPU path) and MJX (``physics="mjx"``), next to a
bare MJX step of the same standard model with the same frame skip (the cost of the physics
alone).

B parallel rollouts of T decisions with uniform random actions, under one ``lax.scan``;
compiled and run once, then the best of two timed runs. Only steps taken before an episode
ended count (the C engine does not step ended rollouts; MJX steps them all). By default the
walker's health check is off (``--termination`` keeps it): random actions fell it within about
20 steps, after which it lies on the ground, so every step is a real, contact-rich physics
step on both backends. Several batch sizes give one table, one column per batch size (each
compiles its own program); MJX rows take ``--mjx-steps`` decisions (it is slow on a CPU).

    python benchmarks/mjx_env_throughput.py --batch 16 64 256 1024            # both backends
    python benchmarks/mjx_env_throughput.py --physics mjx --batch 4096 --steps 100    # a GPU
    python benchmarks/mjx_env_throughput.py --envs arm7dof_tracking --physics c --json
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

WIDE_OPEN = (-1e3, 1e3)  # health bounds that a walker never leaves


def best_time(fn, *args) -> tuple[float, float, object]:
    """The best of two timed calls, the first call's time (compiling) and its output."""
    timing = compile_then_time(fn, *args, repeats=2)
    return timing.best, timing.compile_s, timing.first


def bench_env(
    name: str, batch: int, steps: int, backend: str = "c", termination: bool = False
) -> dict:
    kwargs = {"physics": backend}
    if name.startswith("walker2d_wind") and not termination:
        kwargs |= {"healthy_z_range": WIDE_OPEN, "healthy_angle_range": WIDE_OPEN}
    env = envs.make(name, **kwargs)
    params = env.default_params
    keys = jax.random.split(jax.random.key(0), batch)
    z = jax.jit(jax.vmap(env.sample_inputs, in_axes=(0, None)))(keys, params)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None, 0)))(keys, params, z)
    size = env.action_size(params)
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    @jax.jit
    def run(state, key):
        def body(carry, k):
            state, ret, valid = carry
            action = jax.random.uniform(k, (batch, size), minval=-1, maxval=1)
            valid = valid + jnp.sum(~state.done)
            _, state, reward, _, _ = step(keys, state, action, params)
            return (state, ret + reward, valid), None

        init = (state, jnp.zeros(batch), jnp.zeros((), jnp.int32))
        return jax.lax.scan(body, init, jax.random.split(key, steps))[0]

    seconds, first, out = best_time(run, state, jax.random.key(1))
    valid = int(out[2])
    return {
        "steps_per_s": valid / seconds,
        "valid_steps": valid,
        "compile_and_first_run_s": first,
    }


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

    seconds, first, _ = best_time(run, data, jax.random.key(1))
    return {"steps_per_s": batch * steps / seconds, "compile_and_first_run_s": first}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument(
        "--envs", nargs="+", default=["walker2d_wind", "halfcheetah_tiles", "arm7dof_tracking"]
    )
    cpu = jax.default_backend() == "cpu"
    parser.add_argument(
        "--physics",
        nargs="+",
        choices=("c", "mjx"),
        default=["c", "mjx"] if cpu else ["mjx"],
        help="backends to time (default: both on a CPU, mjx elsewhere)",
    )
    parser.add_argument(
        "--bare",
        nargs="*",
        default=[] if cpu else ["walker2d.xml:4", "half_cheetah.xml:5"],
        help="Brax model XML:frame_skip to time as a bare MJX step",
    )
    parser.add_argument(
        "--batch", type=int, nargs="+", default=[16, 64, 256, 1024], help="batch sizes"
    )
    parser.add_argument("--steps", type=int, default=100, help="decisions per run (c)")
    parser.add_argument("--mjx-steps", type=int, default=None, help="mjx: default --steps")
    parser.add_argument("--termination", action="store_true", help="keep the walker's health check")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    mjx_steps = args.steps if args.mjx_steps is None else args.mjx_steps
    rows = []
    for name in args.envs:
        for backend in args.physics:
            n = args.steps if backend == "c" else mjx_steps
            rows.append(
                (
                    f"{name} {backend}",
                    "env steps/s",
                    lambda b, name=name, be=backend, n=n: bench_env(
                        name, b, n, be, args.termination
                    ),
                )
            )
    for spec in args.bare:
        xml, frame_skip = spec.split(":")
        rows.append(
            (
                f"bare:{xml}",
                "steps/s",
                lambda b, xml=xml, k=int(frame_skip): bench_bare(xml, k, b, mjx_steps),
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
    ratios = {}
    for name in args.envs:
        c, m = results.get(f"{name} c"), results.get(f"{name} mjx")
        if c and m:
            ratios[name] = {b: c[b]["steps_per_s"] / m[b]["steps_per_s"] for b in c}
            cells = "".join(f"{ratios[name][str(b)]:13.1f}x" for b in args.batch)
            print(f"{name + ' c / mjx':26}{cells}", flush=True)
    out = {
        "device": jax.devices()[0].device_kind,
        "steps": args.steps,
        "mjx_steps": mjx_steps,
        "termination": args.termination,
        "c_over_mjx": ratios,
        "batches": args.batch,
        "results": results,  # label -> batch size (a string) -> measurements
    }
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
