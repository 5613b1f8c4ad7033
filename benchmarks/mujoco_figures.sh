#!/usr/bin/env bash
# Figure 4 (TRPO) or figure 8 (PPO) on one machine: state, group, multi, meta and meta_head as
# five train.py processes side by side (reproduce_paper_scale.py), 3 seeds each in one program,
# with the paper's settings (appendix K: gamma 0.99, lambda 1, 128-64 ReLU policy and value
# networks, value lr 1e-3, KL bound 0.01; PPO as in OpenAI baselines: clip 0.2, Adam 3e-4,
# 10 epochs of 32 minibatches; advantages standardized, no entropy bonus), tested every 20
# iterations on 100 unseen input sequences. Stops after SECONDS; running it again resumes from
# the runs' last checkpoints. The summary compares the baselines at the last test all of them
# reached. The physics backend is train.py's default (auto): MuJoCo's C engine on a CPU, MJX
# on a GPU.
#
#     bash benchmarks/mujoco_figures.sh trpo 480                  # figure 4, walker2d_wind
#     ENV=halfcheetah_tiles bash benchmarks/mujoco_figures.sh ppo 480 runs/mujoco
#     BASELINES="state meta" ENV=walker2d_wind_pomdp bash benchmarks/mujoco_figures.sh trpo 600
#
# BASELINES picks the runs; ITERATIONS is where every run stops (default: at the time limit);
# ENV_KWARGS (JSON) and EXTRA (more train.py flags) change the setup,
# e.g. three runs sharing a 2-core CPU, one C thread each, or a quick try:
#     BASELINES="state multi meta" EXTRA="--physics-threads 1" \
#         bash benchmarks/mujoco_figures.sh trpo 10800 runs/cpu
#     ENV_KWARGS='{"episode_length": 30}' NUM_TEST=4 EVAL_EVERY=2 \
#         bash benchmarks/mujoco_figures.sh ppo 240 /tmp/mujoco_try
set -euo pipefail
# A resumed run loads its programs from JAX's persistent compilation cache instead of compiling
# them again (on the same machine; benchmarks/mjx_throughput_gpu.sh says more).
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache}
algo=${1:-trpo}
seconds=${2:-480}
root=${3:-runs/mujoco}
env=${ENV:-walker2d_wind}
case $algo in
    trpo | ppo) ;;
    *) echo "mujoco_figures.sh: algo must be trpo or ppo, got '$algo'" >&2; exit 2 ;;
esac
# The paper's hyperparameters, from the one place that holds them (reproduce_mujoco.py).
train_args=$(python benchmarks/reproduce_mujoco.py --algo "$algo" --num-inputs "${NUM_INPUTS:-8}" \
    --num-test-inputs "${NUM_TEST:-100}" --print-train-args)
exec python benchmarks/reproduce_paper_scale.py --env "$env" --env-kwargs "${ENV_KWARGS:-{\}}" \
    --baselines ${BASELINES:-state group multi meta meta_head} --seeds 3 --iterations "${ITERATIONS:-100000}" \
    --eval-every "${EVAL_EVERY:-20}" --sweep --train-args "$train_args ${EXTRA:-}" \
    --root "$root/${algo}_$env" --time-limit "$seconds" --memory-fraction "${MEM_FRACTION:-0.2}" \
    --json
