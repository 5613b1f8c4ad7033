#!/usr/bin/env bash
# Issue 5's throughput numbers in one GPU call (benchmarks/mjx_throughput.py): our PPO with
# `state` and `meta` on walker2d_wind next to Brax's PPO on walker2d, then our `state` with
# early exit off (every rollout steps all 1000 steps: the rate of walkers that stay up).
#
#     source benchmarks/device_setup.sh && bash benchmarks/mjx_throughput_gpu.sh OUT [FLAGS...]
#     bash benchmarks/mjx_throughput_gpu.sh /tmp/try --quick         # the same on a CPU, tiny
#
# Compiling is the cost (minutes per side, on the host's CPUs, while the GPU waits), so each
# side first runs once in a process of its own, all at the same time, with the flags of its
# timed run: the programs land in JAX's persistent compilation cache (JAX_COMPILATION_CACHE_DIR,
# default .jax_cache). The timed runs then go one after another, alone on the GPU, and load
# their programs from the cache. The flags must match: a different --chunks, say, is another
# program (the schedules see the iteration count). FLAGS go to every run. WARM_SECONDS (default
# 300) bounds the first phase; MEM_FRACTION (default 0.18) is each warm process's share of the
# GPU's memory. OUT gets throughput.json (the ratios), no_early_exit.json and the logs;
# NO_EARLY_EXIT=0 leaves that last side out (a shorter call, when device time is short).
set -uo pipefail
out=${1:?usage: bash benchmarks/mjx_throughput_gpu.sh OUT_DIR [mjx_throughput.py flags]}
shift
mkdir -p "$out"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-1}
export PYTHONUNBUFFERED=1
run=(python benchmarks/mjx_throughput.py)
no_early_exit=(--baselines state --skip-brax --early-exit off)
sides=("--baselines state --skip-brax" "--baselines meta --skip-brax" "--skip-ours")
[ "${NO_EARLY_EXIT:-1}" = 0 ] || sides+=("${no_early_exit[*]}")

start=$(date +%s)
for i in "${!sides[@]}"; do
    # shellcheck disable=SC2086
    XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-0.18} timeout "${WARM_SECONDS:-300}" \
        "${run[@]}" ${sides[$i]} "$@" >"$out/warm_$i.log" 2>&1 &
done
wait
echo "mjx_throughput_gpu: compiled every side in $(($(date +%s) - start)) s" \
    "($(find "$JAX_COMPILATION_CACHE_DIR" -type f | wc -l) programs in the cache)"

"${run[@]}" "$@" --out "$out/throughput.json" 2>&1 | tee "$out/throughput.log"
if [ "${NO_EARLY_EXIT:-1}" != 0 ]; then
    "${run[@]}" "${no_early_exit[@]}" "$@" --out "$out/no_early_exit.json" 2>&1 |
        tee "$out/no_early_exit.log"
fi
echo "mjx_throughput_gpu: done in $(($(date +%s) - start)) s"
